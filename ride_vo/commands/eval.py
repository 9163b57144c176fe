"""``ride-vo eval``: the paper's experiments and trajectory accuracy (thin layer over
:mod:`ride_vo.eval`). Each action writes ``results.md``, ``results.json`` and PNG plots into
its output folder (default ``runs/eval/<action>/``).

- ``eval rotation IMAGES...``: MMA under in-plane rotation (images, or a sequence folder
  with ``--frames``/``--count``).
- ``eval pose DATA``: relative-pose AUC on stereo pairs (truth = calibration), temporal
  pairs with ground-truth poses (frame gaps) and rolled second images.
- ``eval tracking DATA``: SuPeR's tissue-tracking protocol (``--synthetic`` writes and
  evaluates a generated deforming sequence).
- ``eval traj EST GT``: ATE / RPE with evo, plots of both trajectories.

``eval rotation`` and ``eval pose`` run the methods one after the other; Ctrl-C or SIGTERM
writes the methods finished so far (results ``status: interrupted``, a method stopped part
way marked partial) before the exit 130 / 143. A frame that cannot be read is left out and
listed in the results (``skipped_frames``); only a run with nothing usable left fails.
"""

from __future__ import annotations

import argparse
import logging
import platform
import sys
import time
from pathlib import Path

HELP = "the paper's experiments (rotation MMA, relative pose AUC, tissue tracking) and trajectory ATE/RPE"

log = logging.getLogger("ride_vo.eval")


def _methods_args(p: argparse.ArgumentParser, features: list[str], matchers: list[str]) -> None:
    p.add_argument(
        "--features",
        nargs="+",
        default=features,
        metavar="NAME",
        help="extractors (sift orb akaze ride ride-l ride-t silk silk-t), or NAME:MATCHER; "
        f"default: {' '.join(features)}",
    )
    p.add_argument(
        "--matchers",
        nargs="+",
        default=matchers,
        metavar="M",
        help=f"matchers for every extractor: mnn, ratio, dual_softmax (default: {' '.join(matchers)}); "
        "dual_softmax is skipped for binary descriptors (orb, akaze)",
    )
    p.add_argument(
        "--sift-ratio", action="store_true", help="also evaluate SIFT with the ratio test"
    )
    p.add_argument(
        "--max-keypoints", type=int, default=10000, help="top-k keypoints (default 10000)"
    )
    p.add_argument(
        "--alignment",
        nargs="+",
        choices=["argmax", "continuous", "peak"],
        default=["argmax"],
        help="group alignment of the learned extractors: argmax (roll by the histogram's "
        "argmax, default), continuous (fractional shift by its first circular harmonic) "
        "and/or peak (the argmax bin refined by a parabola through its neighbours, then "
        "the same fractional shift); with several, every learned method is run in each "
        "mode (labelled NAME[continuous], NAME[peak])",
    )
    p.add_argument(
        "--input-size",
        type=int,
        help="learned extractors: resize the longest side to this many px before the "
        "network (default: the image's own size; the tracker's CPU default is 320)",
    )
    p.add_argument(
        "--input-scale",
        type=float,
        help="learned extractors: resize every image by this factor instead (e.g. 0.5 = 320 px "
        "for 640x512 frames): rolled or rotated copies, whose canvas grows, then keep the "
        "source's scale, which a fixed --input-size does not",
    )
    p.add_argument(
        "--nms-radius",
        type=int,
        help="learned extractors: max-pool NMS radius in network-input px before the top-k "
        "(default 0, none, as in SiLK and the paper; the tracker uses 2)",
    )
    p.add_argument(
        "--subpixel",
        action="store_true",
        help="learned extractors: refine each keypoint to sub-pixel precision on the score map "
        "(a parabola through each axis' neighbours, the tracker's subpixel setting)",
    )
    p.add_argument(
        "--threads",
        type=int,
        help="learned extractors: onnxruntime intra-op threads (default: $RIDE_VO_THREADS, "
        "else one per core)",
    )
    p.add_argument("--ratio", type=float, help="ratio-test threshold (default 0.8)")
    p.add_argument(
        "--ds-temperature",
        type=float,
        help="dual-softmax temperature on 1.41^2 x cosine, SiLK's scale (default 0.1)",
    )
    p.add_argument("--ds-threshold", type=float, help="dual-softmax probability threshold (0.9)")
    p.add_argument("-o", "--out", help="output folder (default runs/eval/<action>/)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="eval_action", metavar="ACTION")
    sub.required = True

    p = sub.add_parser("rotation", help="matching accuracy under in-plane rotation (MMA)")
    p.add_argument("inputs", nargs="+", help="image files, or one sequence folder")
    p.add_argument("--frames", help="frame numbers of a sequence folder, e.g. 101-191")
    p.add_argument("--count", type=int, default=10, help="frames spread over --frames (default 10)")
    p.add_argument(
        "--angle-step",
        type=float,
        default=10.0,
        help="degrees between targets 0, step, 2 step, ... below 360 (default 10; in (0, 360))",
    )
    p.add_argument(
        "--eps", type=float, nargs="+", default=[3.0, 5.0, 10.0], help="MMA thresholds, px"
    )
    _methods_args(p, ["sift", "orb", "akaze"], ["mnn"])

    p = sub.add_parser("pose", help="relative pose AUC (stereo, temporal and rolled pairs)")
    p.add_argument(
        "data", nargs="+", help="sequence folder(s) (stereo folder, SCARED keyframe, generated)"
    )
    p.add_argument(
        "--pairs",
        choices=["stereo", "temporal", "keyframe"],
        default="stereo",
        help="stereo: left/right of each frame (truth = calibration); temporal: left frames "
        "--gaps apart (truth = ground-truth poses); keyframe: the paper's SCARED sampling "
        "(needs per-frame depth and poses)",
    )
    p.add_argument("--every", type=int, default=40, help="keyframe: every N-th labelled frame")
    p.add_argument("--size", default="640x512", help="keyframe: image size WxH (default 640x512)")
    p.add_argument("--frames", help="frame numbers, e.g. 101-191 (default all)")
    p.add_argument("--gt", help="TUM ground-truth file (default: the sequence's own)")
    p.add_argument("--gaps", type=int, nargs="+", default=[1, 3, 6], help="temporal frame gaps")
    p.add_argument("--step", type=int, default=1, help="use every STEP-th start frame")
    p.add_argument(
        "--rolls",
        type=float,
        nargs="+",
        default=[0.0],
        help="roll the second image by these degrees (e.g. 0 45 90 135 180)",
    )
    p.add_argument(
        "--thresholds", type=float, nargs="+", default=[5.0, 10.0, 20.0], help="AUC thresholds, deg"
    )
    p.add_argument(
        "--ransac-px", type=float, default=1.0, help="MAGSAC++ threshold, px (default 1)"
    )
    _methods_args(p, ["sift", "orb", "akaze"], ["mnn"])

    p = sub.add_parser("tracking", help="SuPeR tissue tracking (error / image height)")
    p.add_argument("data", nargs="?", help="SuPeR folder (rgb/{:06d}-left.png + labels pickle)")
    p.add_argument("--labels", help="labels pickle (default: the *.pkl in DATA)")
    p.add_argument("--no-gms", action="store_true", help="no GMS filter after matching")
    p.add_argument(
        "--synthetic",
        metavar="DIR",
        help="write a generated deforming sequence in SuPeR's layout to DIR and evaluate it "
        "(DIR new, empty, or an earlier --synthetic sequence, which is replaced)",
    )
    p.add_argument(
        "--synthetic-frames", type=int, default=521, help="frames of --synthetic (default 521)"
    )
    p.add_argument(
        "--synthetic-size", default="640x480", help="WxH of --synthetic (default 640x480)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of --synthetic")
    p.add_argument(
        "--synthetic-kind",
        choices=["render", "warp"],
        default="render",
        help="render: breathing tissue from ride_vo.synth (3D, slowly drifting camera, "
        "labelled frames only); warp: a textured image under a smooth 2D deformation",
    )
    _methods_args(p, ["sift", "orb"], ["mnn"])

    p = sub.add_parser("traj", help="ATE / RPE of a trajectory against ground truth")
    p.add_argument("est", help="estimate: TUM file (metres) or a `ride-vo run` output folder")
    p.add_argument("gt", help="ground truth: TUM file or a sequence folder with ground truth")
    p.add_argument(
        "--align",
        choices=["se3", "sim3", "none"],
        default="se3",
        help="se3 (stereo/metric, default), sim3 (monocular), none",
    )
    p.add_argument(
        "--max-diff", type=float, default=0.01, help="timestamp association tolerance, s"
    )
    p.add_argument("--rpe-delta", type=int, default=1, help="RPE step, frames (default 1)")
    p.add_argument("-o", "--out", help="output folder (default runs/eval/traj/)")


def main(args: argparse.Namespace) -> int:
    _check_args(args)  # before anything is read or written
    out = Path(args.out) if getattr(args, "out", None) else Path("runs") / "eval" / args.eval_action
    out.mkdir(parents=True, exist_ok=True)
    action = {"rotation": _rotation, "pose": _pose, "tracking": _tracking, "traj": _traj}
    t0 = time.time()
    text = action[args.eval_action](args, out)
    print(text)
    print(
        f"ride-vo eval {args.eval_action}: wrote {out}/results.md, results.json and plots "
        f"in {time.time() - t0:.0f} s"
    )
    return 0


# ---- argument checks --------------------------------------------------------------------

SIZE_MIN = 16  # px per side of --synthetic-size and --size (ride_vo.synth renders 16x16 up)


def _positive(option: str, values, unit: str = "") -> None:
    """Each of ``values`` (one float or a list) must be a finite number > 0."""
    import math

    from ride_vo.errors import InputError

    for v in values if isinstance(values, list) else [values]:
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"{option} {v}: must be positive and finite{unit}")


def _at_least(option: str, values, minimum: int, unit: str = "") -> None:
    """Each of ``values`` (one int or a list) must be >= ``minimum``."""
    from ride_vo.errors import InputError

    for v in values if isinstance(values, list) else [values]:
        if v < minimum:
            raise InputError(f"{option} {v}: must be >= {minimum}{unit}")


def parse_size(
    text: str, option: str, minimum: int = SIZE_MIN, maximum: int | None = None
) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480); an InputError naming ``option`` unless both sides are
    integers >= ``minimum`` (and <= ``maximum``)."""
    from ride_vo.errors import InputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{option} {text!r}: want WxH, e.g. 640x480") from None
    if w < minimum or h < minimum:
        raise InputError(f"{option} {text}: must be at least {minimum}x{minimum} (WxH, px)")
    if maximum is not None and (w > maximum or h > maximum):
        raise InputError(f"{option} {text}: must be at most {maximum}x{maximum} (WxH, px)")
    return w, h


def _check_args(args) -> None:
    """Refuse bad option values up front: one line naming the option and what is allowed."""
    import math

    from ride_vo.errors import InputError

    action = args.eval_action
    if action == "traj":
        from ride_vo.eval.traj import check_association

        check_association(args.max_diff, args.rpe_delta)
        return
    # the options of the matching experiments (rotation, pose, tracking)
    if args.max_keypoints < 1:
        raise InputError(f"--max-keypoints {args.max_keypoints}: must be >= 1")
    if args.ratio is not None and not 0 < args.ratio <= 1:
        raise InputError(f"--ratio {args.ratio}: must be in (0, 1]")
    if args.ds_temperature is not None:
        _positive("--ds-temperature", args.ds_temperature)
    if args.ds_threshold is not None and not 0 <= args.ds_threshold < 1:
        raise InputError(
            f"--ds-threshold {args.ds_threshold}: must be in [0, 1) (a match is kept when "
            "its dual-softmax probability exceeds it)"
        )
    _learned_options([], args)  # --input-size, --input-scale, --nms-radius, --threads
    if action == "rotation":
        if args.count < 1:
            raise InputError(f"--count {args.count}: need at least 1 frame")
        _positive("--angle-step", args.angle_step, " (degrees)")
        if args.angle_step >= 360:  # the targets are 0, step, 2 step, ... below 360
            raise InputError(
                f"--angle-step {args.angle_step}: must be below 360 (degrees); a larger step "
                "leaves only the unrotated 0-degree target"
            )
        _positive("--eps", args.eps, " (px)")
    elif action == "pose":
        _at_least("--every", args.every, 1)
        parse_size(args.size, "--size")
        _at_least("--gaps", args.gaps, 1, " (frames)")
        _at_least("--step", args.step, 1)
        for r in args.rolls:
            if not math.isfinite(r):
                raise InputError(f"--rolls {r}: must be a finite angle (degrees)")
        _positive("--thresholds", args.thresholds, " (degrees)")
        _positive("--ransac-px", args.ransac_px, " (px)")
    elif action == "tracking":
        if args.synthetic_frames < 21:
            raise InputError(
                f"--synthetic-frames {args.synthetic_frames}: need at least 21 "
                "(two labelled frames)"
            )
        from ride_vo.commands.synth import SIZE_MAX  # the same renderer's memory

        parse_size(args.synthetic_size, "--synthetic-size", maximum=SIZE_MAX)
        _at_least("--seed", args.seed, 0)
        if args.synthetic:
            from ride_vo.eval.tracking import check_synthetic_folder

            check_synthetic_folder(args.synthetic)  # never writes over a user's folder
        else:
            if not args.data:
                raise InputError("eval tracking: give a SuPeR folder DATA or --synthetic DIR")
            if not Path(args.data).is_dir():
                what = "not a folder" if Path(args.data).exists() else "no such folder"
                raise InputError(
                    f"{args.data}: {what} (DATA is a SuPeR folder: rgb/{{:06d}}-left.png "
                    "and a labels pickle)"
                )


# ---- helpers ----------------------------------------------------------------------------


def _command_line() -> str:
    prog = Path(sys.argv[0]).name if sys.argv else ""
    if prog in ("ride-vo", "__main__.py") and sys.argv[1:2] == ["eval"]:
        return "ride-vo " + " ".join(sys.argv[1:])
    return "ride-vo eval (called from Python)"


def _machine() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.system()} (CPU only)"


def _methods(args):
    from ride_vo.eval.methods import expand_methods

    ms = expand_methods(
        args.features, args.matchers, args.sift_ratio, max_keypoints=args.max_keypoints
    )
    ms = _learned_options(ms, args)
    mo: dict = {"ratio": {}, "dual_softmax": {}}
    if args.ratio is not None:
        mo["ratio"]["ratio"] = args.ratio
    if args.ds_temperature is not None:
        mo["dual_softmax"]["temperature"] = args.ds_temperature
    if args.ds_threshold is not None:
        mo["dual_softmax"]["threshold"] = args.ds_threshold
    for m in ms:
        m.match_options = mo
    for m in ms:  # fail early and clearly (missing model file, unknown name)
        m.extractor()
    return ms


def _learned_options(ms: list, args) -> list:
    """--alignment, --input-size or --input-scale, --nms-radius and --subpixel on the learned methods (classical
    ones pass as they are);
    one copy of each learned method per alignment mode, the copies sharing a NetworkCache
    (one network pass per image for all the modes)."""
    import dataclasses

    from ride_vo.errors import InputError
    from ride_vo.features import LEARNED
    from ride_vo.features.ride import check_input_scale

    modes = list(dict.fromkeys(getattr(args, "alignment", None) or ["argmax"]))
    size = getattr(args, "input_size", None)
    if size is not None and size < 40:
        raise InputError(f"--input-size {size}: must be at least 40 px")
    scale = check_input_scale(
        getattr(args, "input_scale", None), size, ("--input-size", "--input-scale")
    )
    nms = getattr(args, "nms_radius", None)
    if nms is not None and nms < 0:
        raise InputError(f"--nms-radius {nms}: must be >= 0")
    from ride_vo.features.ride import default_threads

    threads = getattr(args, "threads", None)
    threads = default_threads() if threads is None else threads
    if threads is not None and threads < 1:
        raise InputError(f"--threads {threads}: must be >= 1")
    from ride_vo.features.ride import NetworkCache

    out = []
    for m in ms:
        if m.name not in LEARNED:
            out.append(m)
            continue
        cache = NetworkCache() if len(modes) > 1 else None  # the modes share one network pass
        for mode in modes:
            opts = dict(m.options)
            if cache is not None:
                opts["network_cache"] = cache
            if size is not None:
                opts["input_size"] = size
            if scale is not None:
                opts["input_scale"] = scale
            if nms:
                opts["nms_radius"] = nms
            if getattr(args, "subpixel", False):
                opts["subpixel"] = True
            if threads is not None:
                opts["threads"] = threads
            tag = ""
            if mode != "argmax":
                opts["alignment"] = mode
                tag = f"[{mode}]"
            out.append(dataclasses.replace(m, options=opts, tag=tag, _extractor=None))
    return out


def _match_desc(args) -> str:
    """The matcher settings in force, for the report header."""
    r = args.ratio if args.ratio is not None else 0.8
    t = args.ds_temperature if args.ds_temperature is not None else 0.1
    th = args.ds_threshold if args.ds_threshold is not None else 0.9
    size = getattr(args, "input_size", None)
    scale = getattr(args, "input_scale", None)
    nms = getattr(args, "nms_radius", None) or 0
    if size:
        learned_input = f"input {size} px (longest side)"
    elif scale:
        learned_input = f"input scaled by {scale:g}"
    else:
        learned_input = "full-size input"
    return (
        f"keypoints: top {args.max_keypoints}"
        f"{f' after NMS radius {nms} (learned)' if nms else ''}; matching: MNN, ratio test {r:g}, "
        f"dual-softmax temperature {t:g} threshold {th:g}; learned: "
        f"{learned_input}, "
        f"{'sub-pixel keypoints, ' if getattr(args, 'subpixel', False) else ''}"
        f"alignment {' and '.join(getattr(args, 'alignment', None) or ['argmax'])}"
    )


def _bar(total: int, quiet: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=quiet, unit="pair", file=sys.stderr)


def _header(title: str, extra: list[str] | None = None) -> str:
    lines = [
        f"# {title}",
        "",
        f"- command: `{_command_line()}`",
        f"- machine: {_machine()}",
        f"- date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
    ]
    lines += [f"- {e}" for e in extra or []]
    return "\n".join(lines) + "\n\n"


def _finish(out: Path, md: str, payload: dict) -> str:
    from ride_vo.eval.report import write_json

    (out / "results.md").write_text(md)
    write_json(out / "results.json", payload)
    return md


# ---- rotation ---------------------------------------------------------------------------


def _rotation(args, out: Path) -> str:
    import numpy as np

    from ride_vo.eval.rotation import rotation_benchmark

    images, skipped = _rotation_images(args)
    angles = list(np.arange(0.0, 360.0 - 1e-9, args.angle_step))
    methods = _methods(args)
    res: dict = {}
    try:
        with _bar(len(methods) * len(images) * len(angles), args.quiet, "rotation") as bar:
            rotation_benchmark(images, methods, angles, args.eps, progress=bar.update, results=res)
    except KeyboardInterrupt as exc:
        stop = _stopped(exc, res, methods, len(images) * len(angles))
        _rotation_report(args, out, res, images, angles, skipped, stop)
        _say_kept(args, out, stop)
        raise
    return _rotation_report(args, out, res, images, angles, skipped)


def _rotation_report(args, out: Path, res, images, angles, skipped, stop=None) -> str:
    """results.md, results.json and the plot of ``eval rotation``; ``stop``: the
    :func:`_stopped` record of an interrupted run."""
    from ride_vo.eval.report import md_table, plot_rotation_curve, write_json

    eps = [float(e) for e in args.eps]
    payload = {
        "experiment": "rotation",
        **_status(stop),
        "angles": angles,
        "eps": eps,
        "images": [n for n, _ in images],
        "skipped_frames": skipped,
        "results": res,
    }
    write_json(out / "results.json", payload)  # first: it survives a stop while plotting
    rows = [
        [_row_label(k, v)]
        + [v["mma"][e] for e in eps]
        + [f"{v['mean_keypoints']:.0f}", f"{v['mean_matches']:.0f}"]
        for k, v in res.items()
    ]
    md = _header(
        "Matching under in-plane rotation (MMA)",
        (stop["lines"] if stop else [])
        + [
            _match_desc(args),
            f"{len(images)} source images x {len(angles)} angles (0..{angles[-1]:g} deg)",
            "images: " + ", ".join(n for n, _ in images),
        ]
        + _skipped_lines(skipped),
    )
    md += md_table(["method"] + [f"MMA@{e:g}px" for e in eps] + ["keypoints", "matches"], rows)
    first = next(iter(res.values()))["by_offset"] if res else {}
    if first:
        md += (
            f"\n## MMA@{eps[0]:g} by distance to the nearest multiple of 45 deg\n\n"
            "Columns: quarter turns (multiples of 90), 0 (the other multiples of 45), the "
            "distance in degrees, off-grid (15 deg or more off), all; in brackets the number "
            f"of pairs. Last rows: correct matches at {eps[0]:g} px per pair.\n\n"
        )
        heads = ["method"] + [f"{g} ({first[g]['pairs']})" for g in first]

        def mma(v, g):  # a method stopped part way may lack some groups
            o = v["by_offset"].get(g)
            return o["mma"][eps[0]] if o else float("nan")

        def correct(v, g):
            o = v["by_offset"].get(g)
            return f"{o['correct']:.0f}" if o else "-"

        md += md_table(
            heads,
            [[_row_label(k, v)] + [mma(v, g) for g in first] for k, v in res.items()]
            + [
                [f"{_row_label(k, v)} correct/pair"] + [correct(v, g) for g in first]
                for k, v in res.items()
            ],
        )
    if res:
        plot_rotation_curve(res, out / "mma_per_angle.png", eps=eps[0])
        md += f"\n![MMA@{eps[0]:g} per angle](mma_per_angle.png)\n"
    (out / "results.md").write_text(md)
    return md


def _rotation_images(args) -> tuple[list, list[dict]]:
    """(name, image) of each source image, and the sequence frames left out as unreadable
    (``{"frame", "reason"}``): a single bad frame is skipped, not fatal."""
    import cv2

    from ride_vo.datasets.images import read_image
    from ride_vo.errors import InputError

    ins = [Path(p) for p in args.inputs]
    if len(ins) == 1 and ins[0].is_dir():
        from ride_vo.eval.data import open_eval_sequence, parse_range, spread

        seq = open_eval_sequence(ins[0])
        nums = spread(parse_range(args.frames, seq.numbers), args.count)
        frames = [(n, seq.read(n)) for n in nums]
        images = [(f"{ins[0].name}#{n}", _gray(f.left)) for n, f in frames if f is not None]
        skipped = _skipped_frames(seq, nums)
        if not images:
            raise InputError(
                f"{ins[0]}: none of the {len(nums)} frames {nums[0]}..{nums[-1]} could be "
                f"read (frame {skipped[0]['frame']}: {skipped[0]['reason']})"
            )
        return images, skipped
    images = []
    for p in ins:
        img, err = read_image(p, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(err)
        images.append((p.name, img))
    return images, []


# ---- pose -------------------------------------------------------------------------------


def _pose(args, out: Path) -> str:
    from ride_vo.errors import InputError
    from ride_vo.eval.pose import pose_benchmark, rolled_pair

    pairs, nums, truth, why, skipped, lost = [], [], "", [], [], []
    for data in args.data:
        got, n_used, truth, reason, bad, gone = _pose_pairs(args, data)
        pairs += got
        nums += n_used
        skipped += bad
        lost += gone
        if not got and reason:
            why.append(reason if len(args.data) == 1 else f"{data}: {reason}")
    if not pairs:
        raise InputError(
            f"{' '.join(args.data)}: no {args.pairs} pairs in frames {args.frames or 'all'}"
            + (f": {'; '.join(why)}" if why else "")
        )
    rolls = [float(r) for r in args.rolls]
    if rolls != [0.0]:
        pairs = [rolled_pair(p, r) for p in pairs for r in rolls]
    methods = _methods(args)

    def group(p):
        parts = []
        if "gap" in p.meta:
            parts.append(f"gap {p.meta['gap']}")
        if "roll" in p.meta:
            parts.append(f"roll {p.meta['roll']:g}")
        return ", ".join(parts) or "all"

    res: dict = {}
    used = (nums, truth, skipped, lost)
    try:
        with _bar(len(methods) * len(pairs), args.quiet, "pose") as bar:
            pose_benchmark(
                pairs,
                methods,
                args.thresholds,
                group=group,
                progress=bar.update,
                threshold_px=args.ransac_px,
                results=res,
            )
    except KeyboardInterrupt as exc:
        stop = _stopped(exc, res, methods, len(pairs))
        _pose_report(args, out, res, used, stop)
        _say_kept(args, out, stop)
        raise
    return _pose_report(args, out, res, used)


def _pose_report(args, out: Path, res: dict, used: tuple, stop=None) -> str:
    """results.md, results.json and the plots of ``eval pose``; ``used``: (frame numbers,
    description of the truth, frames skipped as unreadable, names of the pairs they cost);
    ``stop``: the :func:`_stopped` record of an interrupted run."""
    from ride_vo.eval.report import (
        md_table,
        plot_pose_by,
        plot_pose_cdf,
        plot_pose_groups,
        pose_by,
        pose_pivot,
        write_json,
    )

    nums, truth, skipped, lost = used
    th = [float(t) for t in args.thresholds]
    payload = {
        "experiment": "pose",
        **_status(stop),
        "pairs": args.pairs,
        "data": list(args.data),
        "frames": nums,
        "thresholds": th,
        "skipped_frames": skipped,
        "skipped_pairs": lost,
        "results": res,
    }
    write_json(out / "results.json", payload)  # first: it survives a stop while plotting
    heads = ["method"] + [f"AUC@{t:g}" for t in th] + ["detected", "matched", "failures", "pairs"]

    def row(name, r):
        return (
            [name]
            + [r["auc"][t] for t in th]
            + [f"{r['mean_detected']:.0f}", f"{r['mean_matched']:.0f}", r["failures"], r["n_pairs"]]
        )

    md = _header(
        f"Relative pose ({args.pairs} pairs)",
        (stop["lines"] if stop else [])
        + [
            _match_desc(args),
            f"data: {', '.join(args.data)}, {len(nums)} frames"
            + (f" ({nums[0]}..{nums[-1]})" if nums else ""),
            f"truth: {truth}",
            "pose: essential matrix, OpenCV MAGSAC++ "
            f"({args.ransac_px:g} px), error = max(rotation, translation direction)",
            "AUC as a fraction of 1 (the paper's Table I prints percent)",
        ]
        + _skipped_lines(skipped, lost),
    )
    md += md_table(heads, [row(_row_label(k, v), v) for k, v in res.items()])
    groups = list(dict.fromkeys(g for v in res.values() for g in v["groups"]))
    if len(groups) > 1:
        for key in ("roll", "gap"):
            for t in th:
                piv = pose_pivot(res, key, t)
                if piv:
                    md += f"\n## AUC@{t:g} by {key} (over all other groups)\n\n" + piv
        md += "\n## Per group\n\n"
        md += md_table(
            ["method", "group"] + heads[1:],
            [
                [_row_label(k, v), g] + row(k, v["groups"][g])[1:]
                for k, v in res.items()
                for g in groups
                if g in v["groups"]  # a method stopped part way may lack some groups
            ],
        )
        mid = th[min(1, len(th) - 1)]
        plotted = False
        for key in ("roll", "gap"):
            if len(pose_by(res, key, mid)[0]) > 1:
                plot_pose_by(res, key, out / f"auc_by_{key}.png", thr=mid)
                md += f"\n![AUC@{mid:g} by {key}](auc_by_{key}.png)\n"
                plotted = True
        if not plotted:
            plot_pose_groups(res, out / "auc_per_group.png", "pair group", thr=mid)
            md += "\n![AUC per group](auc_per_group.png)\n"
    if res:
        plot_pose_cdf(res, out / "pose_error_cdf.png", max_deg=max(th))
        md += "\n![pose error CDF](pose_error_cdf.png)\n"
    (out / "results.md").write_text(md)
    return md


def _pose_pairs(args, data: str):
    """(pairs, frame numbers used, description of the truth, why there is no pair or None,
    frames skipped as unreadable, names of the pairs they cost) of one data folder."""
    from ride_vo.datasets.base import Frame
    from ride_vo.errors import InputError
    from ride_vo.eval.data import open_eval_sequence, parse_range
    from ride_vo.eval.pose import keyframe_pairs, stereo_pairs, temporal_pairs

    seq = open_eval_sequence(data, args.gt)
    nums = parse_range(args.frames, seq.numbers)
    calib = seq.calibration
    if args.pairs == "stereo":
        if not calib.is_stereo:
            raise InputError(f"{data}: stereo pairs need a stereo calibration")
        frames = (Frame(n, 0.0, f.left, f.right) for n in nums if (f := seq.read(n)))
        pairs = stereo_pairs(frames, calib)
        skipped = _skipped_frames(seq, nums)
        lost = [f"stereo-{s['frame']}" for s in skipped]
        reason = None
        if not pairs:
            reason = _unreadable(skipped, nums) or "no frame has a right image"
        return pairs, nums, "stereo calibration (left -> right)", reason, skipped, lost
    if args.pairs == "keyframe":
        w, h = parse_size(args.size, "--size")
        with_depth, with_pose = set(), set()

        def load(i):
            f = seq.read(nums[i])  # None (unreadable): no depth, no pose, left out
            if getattr(f, "depth_mm", None) is not None:
                with_depth.add(i)
            if getattr(f, "T_wc", None) is not None:
                with_pose.add(i)
            return f

        pairs = keyframe_pairs(
            load,
            len(nums),
            calib.K_left,
            calib.D_left,
            every=args.every,
            size=(w, h),
            name=f"{Path(data).name}:",
        )
        skipped = _skipped_frames(seq, nums)
        both = len(with_depth & with_pose)
        if both < 2:
            reason = _unreadable(skipped, nums) or (
                f"keyframe pairs need per-frame depth and poses: {len(with_depth)} of "
                f"{len(nums)} frames have depth, {len(with_pose)} a pose"
            )
        else:
            reason = (
                f"no two of the {both} frames with depth and pose overlap by 40-95% "
                f"(every {args.every}-th frame as the first)"
            )
        truth = "frame poses; pairs by point-cloud overlap 40-95% (paper)"
        return pairs, nums, truth, None if pairs else reason, skipped, []
    if not seq.poses:
        raise InputError(f"{data}: temporal pairs need ground-truth poses (--gt FILE)")
    imgs = [_gray(f.left) if (f := seq.read(n)) else None for n in nums]
    lost: list[str] = []
    pairs = temporal_pairs(
        imgs,
        [seq.poses.get(n) for n in nums],
        calib.K_left,
        calib.D_left,
        gaps=args.gaps,
        names=[str(n) for n in nums],
        step=args.step,
        unreadable=lost,
    )
    skipped = _skipped_frames(seq, nums)
    reason = None
    if not pairs:
        posed = sum(seq.poses.get(n) is not None for n in nums)
        reason = _unreadable(skipped, nums) or (
            f"{posed} of {len(nums)} frames have a ground-truth pose; a pair needs two posed "
            f"frames --gaps {' '.join(str(g) for g in args.gaps)} apart"
        )
        if lost:
            reason += f" ({len(lost)} such pairs left out: {len(skipped)} frames unreadable)"
    truth = f"ground-truth poses ({args.gt or 'the sequence'})"
    return pairs, nums, truth, reason, skipped, lost


# ---- frames left out, interruptions -----------------------------------------------------


def _gray(img):
    import cv2

    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _skipped_frames(seq, nums: list[int]) -> list[dict]:
    """The frames of ``nums`` that ``seq`` could not read: ``{"frame", "reason"}``."""
    return [{"frame": n, "reason": seq.skipped[n]} for n in nums if n in seq.skipped]


def _unreadable(skipped: list[dict], nums: list[int]) -> str | None:
    """Why nothing is left when every frame of ``nums`` is unreadable, else None."""
    if not skipped or len(skipped) < len(nums):
        return None
    first = skipped[0]
    return f"all {len(nums)} frames unreadable (frame {first['frame']}: {first['reason']})"


def _skipped_lines(skipped: list[dict], lost: list[str] | None = None) -> list[str]:
    """The report's header line on the frames left out as unreadable."""
    if not skipped:
        return []
    shown = "; ".join(f"frame {s['frame']}: {s['reason']}" for s in skipped[:5])
    more = f"; {len(skipped) - 5} more" if len(skipped) > 5 else ""
    cost = f", pairs left out with them: {len(lost)}" if lost else ""
    return [f"unreadable frames skipped: {len(skipped)}{cost} ({shown}{more})"]


def _stopped(exc: KeyboardInterrupt, res: dict, methods: list, total: int) -> dict:
    """What a benchmark stopped by Ctrl-C or SIGTERM (``exc``) keeps in ``res``: its
    status fields for results.json and its lines for the header of results.md."""
    from ride_vo.cli import Terminated

    by = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C (SIGINT)"
    done = [k for k, v in res.items() if v["complete"]]
    partial = {k: len(v["pairs"]) for k, v in res.items() if not v["complete"]}
    not_run = [m.label for m in methods if m.label not in res]
    lines = [
        f"**status: interrupted** by {by}: {len(done)} of {len(methods)} methods finished"
        + (f" ({', '.join(done)})" if done else "")
    ]
    if partial:
        lines.append(
            "stopped part way, rows marked (partial): "
            + ", ".join(f"{k} after {n} of {total} pairs" for k, n in partial.items())
        )
    if not_run:
        lines.append(f"not run: {', '.join(not_run)}")
    fields = {"status": "interrupted", "stopped_by": by, "finished": done}
    fields.update({"partial": partial, "not_run": not_run})
    return {"fields": fields, "lines": lines}


def _status(stop: dict | None) -> dict:
    """The status fields of results.json: complete, or those of an interruption."""
    return stop["fields"] if stop else {"status": "complete"}


def _row_label(label: str, result: dict) -> str:
    return label if result.get("complete", True) else f"{label} (partial)"


def _say_kept(args, out: Path, stop: dict) -> None:
    f = stop["fields"]
    kept = ", ".join(f["finished"]) or "no method"
    partial = ", ".join(f"{k} ({n} pairs)" for k, n in f["partial"].items())
    print(
        f"ride-vo eval {args.eval_action}: stopped by {f['stopped_by']}; {out}/results.md and "
        f"results.json keep what was done: finished {kept}"
        + (f"; partial {partial}" if partial else ""),
        file=sys.stderr,
    )


# ---- tracking ---------------------------------------------------------------------------


def _tracking(args, out: Path) -> str:
    import cv2
    import numpy as np

    from ride_vo.datasets.images import read_image
    from ride_vo.errors import InputError
    from ride_vo.eval import tracking as T
    from ride_vo.eval.report import md_table, plot_tracking

    if args.synthetic:
        w, h = parse_size(args.synthetic_size, "--synthetic-size")
        if args.synthetic_kind == "render":
            T.write_synth_super(
                args.synthetic, n_frames=args.synthetic_frames, size=(w, h), seed=args.seed
            )
        else:
            T.write_deforming_sequence(
                args.synthetic, size=(w, h), n_frames=args.synthetic_frames, seed=args.seed
            )
        data = Path(args.synthetic)
    else:
        data = Path(args.data)
    labels_path = Path(args.labels) if args.labels else T.find_labels(data)
    labels = T.read_labels(labels_path)
    T.check_labels(
        labels,
        labels_path,
        hint="; try a larger --synthetic-size" if args.synthetic else "",
    )

    def frames(key):
        img, err = read_image(T.frame_path(data, key), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(err)
        return img

    methods = _methods(args)
    with _bar(len(methods) * (len(labels) - 1), args.quiet, "tracking") as bar:
        res = T.tracking_benchmark(
            frames, labels, methods, gms=not args.no_gms, progress=bar.update
        )
    still = T.no_motion_error(labels, frames(next(iter(labels))).shape[0])
    md = _header(
        "Tissue tracking (SuPeR protocol)",
        [
            _match_desc(args),
            f"data: {data}" + (" (generated deforming sequence)" if args.synthetic else ""),
            f"{len(labels)} labelled frames, reference {next(iter(labels))}, "
            f"{len(next(iter(labels.values())))} points",
            f"matches {'GMS-filtered' if not args.no_gms else 'unfiltered'}; error = "
            "distance / image height",
        ],
    )
    md += md_table(
        ["method", "mean error / height", "worst point", "matches"],
        [
            [
                k,
                v["mean_error"] if v["mean_error"] is not None else float("nan"),
                float(np.nanmax(v["per_point"])),
                f"{v['mean_matches']:.0f}",
            ]
            for k, v in res.items()
        ]
        + [["(no motion: points left in place)", still, float("nan"), "-"]],
        digits=4,
    )
    plot_tracking(res, out / "tracking_per_point.png")
    md += "\n![per-point error](tracking_per_point.png)\n"
    payload = {
        "experiment": "tracking",
        "data": str(data),
        "no_motion_error": still,
        "results": res,
    }
    return _finish(out, md, payload)


# ---- trajectories -----------------------------------------------------------------------


def _traj(args, out: Path) -> str:
    from ride_vo.eval.report import md_table
    from ride_vo.eval.traj import evaluate_trajectory, load_trajectory, plot_trajectories

    est = load_trajectory(args.est, role="estimate")
    gt = load_trajectory(args.gt, role="ground truth")
    r = evaluate_trajectory(est, gt, args.align, args.max_diff, args.rpe_delta)
    plot_trajectories(r, out / "trajectory.png", title=Path(args.est).name)
    md = _header(
        "Trajectory accuracy",
        [
            f"estimate: {est.source}",
            f"ground truth: {gt.source}",
            f"alignment: {r['align']} (scale {r['scale']:.4f})",
            f"{r['n_poses']} associated poses (within {args.max_diff} s)",
        ],
    )
    rows = [["ATE (mm)"] + [r["ate_mm"][k] for k in ("rmse", "mean", "median", "max")]]
    if "rpe_trans_mm" in r:
        rows.append(
            [f"RPE trans (mm / {r['rpe_delta_frames']} frames)"]
            + [r["rpe_trans_mm"][k] for k in ("rmse", "mean", "median", "max")]
        )
        rows.append(
            [f"RPE rot (deg / {r['rpe_delta_frames']} frames)"]
            + [r["rpe_rot_deg"][k] for k in ("rmse", "mean", "median", "max")]
        )
    md += md_table(["metric", "rmse", "mean", "median", "max"], rows)
    md += "\n![trajectories](trajectory.png)\n"
    payload = {k: v for k, v in r.items() if k not in ("gt_mm", "aligned_est_mm", "stamps")}
    payload.update({"experiment": "traj", "est": est.source, "gt": gt.source})
    return _finish(out, md, payload)
