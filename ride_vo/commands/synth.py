"""``ride-vo synth``: render a synthetic endoscopic stereo sequence with exact ground truth
(thin layer over :mod:`ride_vo.synth`)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "render a synthetic endoscopic stereo sequence with exact poses and depth"

SIZE_MIN = 16  # px a side (ride_vo.synth renders 16x16 up)
SIZE_MAX = 4096  # px a side: rendering holds about 0.5 KB a pixel (4096x4096: about 9 GB)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out_dir", help="output folder (created; must be new or empty)")
    p.add_argument("--frames", type=int, default=100, help="number of stereo frames (100)")
    p.add_argument(
        "--size",
        default="640x512",
        help=f"image size WxH, {SIZE_MIN}x{SIZE_MIN} to {SIZE_MAX}x{SIZE_MAX} (640x512)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same sequence (0)")
    p.add_argument("--motion", choices=("gentle", "roll"), default="gentle", help="camera path")
    p.add_argument(
        "--deform", choices=("none", "breathing"), default="none", help="tissue deformation"
    )
    p.add_argument(
        "--format",
        choices=("folder", "scared"),
        default="folder",
        help="stereo folder (default) or SCARED dataset_synth/keyframe_1/",
    )
    p.add_argument("--jpeg", action="store_true", help="JPEG images instead of PNG (folder)")
    p.add_argument("--jpeg-quality", type=int, default=92, help="JPEG quality, 0-100 (92)")
    p.add_argument("--no-depth", action="store_true", help="do not write depth / scene points")
    p.add_argument("--fps", type=float, default=5.0, help="frame rate of the timestamps (5)")
    p.add_argument("--distortion", action="store_true", help="add radial lens distortion")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the sequence an earlier `ride-vo synth` wrote into OUT_DIR (marked by "
        "its synth.json; a folder holding anything else is never removed)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _size(text: str) -> tuple[int, int]:
    from ride_vo.errors import InputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size {text!r}: want WxH, e.g. 640x512") from None
    if w < SIZE_MIN or h < SIZE_MIN:
        raise InputError(f"--size {text!r}: at least {SIZE_MIN}x{SIZE_MIN}")
    if w > SIZE_MAX or h > SIZE_MAX:
        raise InputError(
            f"--size {text!r}: at most {SIZE_MAX}x{SIZE_MAX} (rendering holds about 0.5 KB of "
            "memory a pixel)"
        )
    return w, h


# what `ride-vo synth` writes under OUT_DIR, per format, as paths relative to it (files and
# folders); synth.json, written first, marks a folder that synth wrote
WRITTEN = {
    "folder": r"synth\.json|endoscope_calibration\.yaml|groundtruth\.txt|times\.txt"
              r"|left|right|depth|(left|right)/frame_\d{6,}\.(png|jpg)|depth/frame_\d{6,}\.tiff",
    "scared": r"synth\.json|dataset_synth(/keyframe_1(/data)?)?|dataset_synth/keyframe_1/"
              r"(Left_Image\.png|Right_Image\.png|endoscope_calibration\.yaml"
              r"|left_depth_map\.tiff|data/(rgb\.mp4|frame_data\.tar\.gz|scene_points\.tar\.gz))",
}  # fmt: skip


def _not_written(out: Path) -> list[str]:
    """The paths under ``out`` that synth does not write (links included: synth writes none)."""
    import os
    import re

    ours = re.compile("|".join(f"(?:{rx})" for rx in WRITTEN.values()))
    other = []
    for root, dirs, files in os.walk(out):
        for name in dirs + files:
            p = Path(root, name)
            rel = p.relative_to(out).as_posix()
            if p.is_symlink() or not ours.fullmatch(rel):
                other.append(rel)
    return sorted(other)


def _clear_output(out: Path, overwrite: bool) -> None:
    """A new sequence never mixes with old files: OUT_DIR must be new or empty, or, with
    ``overwrite``, hold only what an earlier synth wrote, its synth.json included (then that
    is removed). File names alone do not tell: a user's stereo folder has left/, right/ and
    endoscope_calibration.yaml too."""
    import shutil

    from ride_vo.errors import InputError

    if not out.is_dir() or not any(out.iterdir()):
        return
    marked = (out / "synth.json").is_file()
    other = _not_written(out)
    earlier = marked and not other
    if not overwrite:
        hint = " or add --overwrite to replace the earlier synth sequence there" if earlier else ""
        raise InputError(f"{out}: the folder is not empty; choose a new folder{hint}")
    if not earlier:
        why = [] if marked else ["has no synth.json"]
        if other:
            why.append(f"holds {', '.join(other[:5])}{' ...' if len(other) > 5 else ''}")
        raise InputError(
            f"{out}: --overwrite replaces only a sequence that synth wrote (marked by its "
            f"synth.json), and the folder {' and '.join(why)}: not removing it"
        )
    for p in out.iterdir():
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def main(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from ride_vo.errors import InputError
    from ride_vo.synth import Scene, SynthConfig
    from ride_vo.synth.write import write_sequence

    if args.frames < 1:
        raise InputError(f"--frames {args.frames}: need at least 1")
    if not args.fps > 0:
        raise InputError(f"--fps {args.fps}: must be positive")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: must be at least 0")
    if not 0 <= args.jpeg_quality <= 100:
        raise InputError(f"--jpeg-quality {args.jpeg_quality}: must be 0-100 (OpenCV's range)")
    size = _size(args.size)  # every check before an earlier sequence is removed
    _clear_output(Path(args.out_dir), args.overwrite)
    cfg = SynthConfig(
        frames=args.frames,
        size=size,
        seed=args.seed,
        motion=args.motion,
        deform=args.deform,
        distortion=args.distortion,
        fps=args.fps,
    )
    t0 = time.perf_counter()
    scene = Scene(cfg)
    t1 = time.perf_counter()

    def progress(frames):
        return tqdm(frames, total=cfg.frames, desc="synth", unit="frame", disable=args.quiet)

    root = write_sequence(
        cfg,
        args.out_dir,
        args.format,
        jpeg=args.jpeg,
        depth=not args.no_depth,
        jpeg_quality=args.jpeg_quality,
        scene=scene,
        progress=progress,
    )
    t2 = time.perf_counter()
    if not args.quiet:
        w, h = cfg.size
        print(
            f"ride-vo synth: {cfg.frames} stereo frames {w}x{h} ({cfg.motion}, deform {cfg.deform},"
            f" seed {cfg.seed}) -> {root}\n  scene {t1 - t0:.1f} s, frames {t2 - t1:.1f} s"
            f" ({(t2 - t1) / cfg.frames:.2f} s/frame incl. writing)"
        )
    return 0
