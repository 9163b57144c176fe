"""``ride-vo run``: track a stereo sequence into a metric trajectory (thin layer over
:func:`ride_vo.tracker.track`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ride_vo.errors import InputError, NothingTracked

HELP = "track a stereo sequence into a metric trajectory (trajectory, map, summary, run.rrd)"

REPO = Path(__file__).resolve().parents[2]
SAMPLE_DIR = REPO / "sequences"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sequence",
        nargs="?",
        help="stereo sequence: a stereo folder or a SCARED keyframe folder (monocular video is "
        "refused); default: the bundled sample in sequences/",
    )
    p.add_argument("-o", "--out", help="output folder (default: runs/<sequence-name>/)")
    p.add_argument(
        "--features",
        help="extractor: ride-p, ride-t, ride, ride-l, silk, silk-t, sift, orb, akaze (default: "
        "auto = ride-p at 320 px on the CPU, ride-t at other sizes, ride on a GPU)",
    )
    p.add_argument(
        "--frames",
        help="START:END[:STEP], 0-based, END exclusive; STEP keeps every STEP-th frame (default: all)",
    )
    p.add_argument("--config", help="JSON/YAML file of tracker settings (may name a 'preset')")
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="tracker settings over the config or preset, VALUE as JSON or else a string, e.g. "
        "--set matcher=ratio ba_iterations=20 (names: ride_vo.tracking.TrackerConfig)",
    )
    p.add_argument(
        "--preset",
        help="named preset: default, fast, accurate, native (learned features at full size)",
    )
    p.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="where learned features run: auto (CUDA when onnxruntime has it, the default), "
        "cpu, or cuda (an error when CUDA is absent; install the gpu extra)",
    )
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "int8"],
        help="learned features: fp32, int8 (<name>.int8.onnx from `ride-vo export --int8`), "
        "or auto (the default: int8 on the CPU where that file exists, else fp32)",
    )
    p.add_argument("--ground-truth", help="TUM file of ground truth overriding the sequence's own")
    p.add_argument("--no-record", action="store_true", help="do not write run.rrd")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or report")
    p.epilog = (
        "exit codes: 0 done; 2 bad input (one line on stderr); 3 features "
        "not available; 4 no frame could be posed (summary.json status 'failed'); 130 "
        "Ctrl-C (SIGINT) and 143 SIGTERM: stopped where it was, summary.json status "
        "'interrupted', outputs and run.rrd complete for the frames processed"
    )


MONO_REFUSED = (
    "a monocular video or image folder: `ride-vo run` tracks stereo sequences only (a "
    "folder with left/ and right/ images and a calibration, or a SCARED keyframe folder, "
    "whose data/rgb.mp4 holds both views stacked); monocular video is read by "
    "`ride-vo train` (training images) and by the Python API "
    "ride_vo.datasets.open_sequence(path, focal_px=... or calibration=...)"
)


def _not_inside_the_input(out: Path, seq_root: Path) -> None:
    """The outputs never mix with the input data: -o is not the sequence folder itself nor
    inside one of its data folders."""
    o, root = out.resolve(), seq_root.resolve()
    if not root.is_dir():
        return
    data = [root / d for d in ("left", "right", "depth", "data")]
    if o == root or any(o == d or d in o.parents for d in data):
        raise InputError(
            f"-o {out}: that is the input sequence's own folder ({seq_root}); write the "
            "outputs elsewhere (default: runs/<sequence>)"
        )


def output_dir(path: Path) -> Path:
    """Create the output folder; a path that is a file (or lies under one) is an InputError."""
    if path.exists() and not path.is_dir():
        raise InputError(f"-o {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"-o {path}: cannot create the output folder: {e.strerror or e}") from None
    return path


def nothing_tracked(summary: dict) -> str | None:
    """The one-line reason when the run posed no frame (None when it posed any)."""
    if summary.get("frames_posed", 0) > 0:
        return None
    n = summary.get("frames_processed", 0)
    skipped, lost = summary.get("skipped_frames", []), summary.get("lost_frames", [])
    first = (skipped + lost)[:1]
    why = f"; first: frame {first[0]['frame']}: {first[0]['reason']}" if first else ""
    return (
        f"nothing could be tracked: 0 of {n} frames posed ({len(skipped)} skipped, "
        f"{len(lost)} lost){why}"
    )


def default_sample() -> Path:
    """The bundled sample: the first sequence folder under sequences/."""
    if SAMPLE_DIR.is_dir():
        cands = sorted(d for d in SAMPLE_DIR.iterdir() if d.is_dir() and (d / "left").is_dir())
        if cands:
            return cands[0]
    raise InputError(f"no SEQUENCE given and no bundled sample found in {SAMPLE_DIR}")


def report(summary: dict, out: Path) -> str:
    """The one-screen final report."""
    f = summary["features"]
    ms = summary.get("ms_per_frame", {})
    lines = [
        f"ride-vo run: {summary['sequence']['name']}  ({summary['status']})",
        f"  features      {f['name']}"
        + (f" @ {f['input_size']} px" if f.get("input_size") else "")
        + f", matcher {f['matcher']}",
    ]
    if f.get("note"):
        lines.append(f"                {f['note']}")
    inl = summary["inliers"]
    lines += [
        f"  frames        {summary['frames_posed']} posed of {summary['frames_processed']} processed"
        f" ({len(summary['lost_frames'])} lost, {len(summary['skipped_frames'])} skipped)",
        f"  keyframes     {summary['keyframes']}, segments {summary['n_segments']}"
        + (
            f" (tracking lost {summary['tracking_losses']} times: each segment restarts from "
            "the last known pose)"
            if summary["tracking_losses"]
            else ""
        )
        + f", map points {summary['map_points']}",
        f"  inliers       mean {inl['mean']:.0f}, median {inl['median']:.0f}, min {inl['min']}",
        f"  depth         keypoints with depth {100 * summary['depth']['keypoints_with_depth_mean']:.0f}%"
        f", dense coverage {100 * summary['depth']['dense_coverage_mean']:.0f}%",
        f"  speed         {summary['fps']:.2f} frames/s end to end; ms/frame: "
        + ", ".join(f"{k} {v:.0f}" for k, v in ms.items()),
    ]
    listed = (summary["lost_frames"] + summary["skipped_frames"])[:5]
    for lf in listed:
        lines.append(f"  frame {lf['frame']:>5}   {lf['reason']}")
    shown = {lf["frame"] for lf in listed}  # a lost frame's reason names its right image
    for e in [e for e in summary.get("right_image_errors", []) if e["frame"] not in shown][:5]:
        lines.append(
            f"  frame {e['frame']:>5}   right image not usable, no stereo depth: {e['reason']}"
        )
    if summary.get("recording_error"):
        lines.append(
            f"  recording     stopped early ({summary['recording_error']}); the rest is complete"
        )
    acc = summary.get("accuracy")
    if acc and "error" not in acc:
        lines.append(
            f"  ATE           SE(3) {acc['ate_se3_rmse_mm']:.2f} mm RMSE"
            + (
                f" ({acc['ate_se3_pct_of_path']:.2f}% of {acc['path_length_mm']:.1f} mm path)"
                if acc.get("ate_se3_pct_of_path") is not None
                else ""
            )
            + f", Sim(3) {acc['ate_sim3_rmse_mm']:.2f} mm (scale {acc['sim3_scale']:.3f})"
        )
        if acc.get("rpe_trans_mm_mean") is not None:
            pct = acc.get("rpe_trans_pct")
            lines.append(
                f"  RPE           {acc['rpe_trans_mm_mean']:.3f} mm/frame"
                + (f" ({pct:.1f}% of distance)" if pct is not None else "")
                + f", {acc['rpe_rot_deg_per_frame']:.3f} deg/frame"
            )
    elif acc:
        lines.append(f"  accuracy      {acc['error']}")
    lines.append(
        f"  outputs       {out}/ trajectory.txt keyframes.txt points.ply summary.json"
        + (" run.rrd" if (out / "run.rrd").exists() else "")
    )
    if (out / "run.rrd").exists():
        lines.append(f"  view with     rerun {out / 'run.rrd'}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    import logging

    from ride_vo import outputs
    from ride_vo.datasets import detect_format, open_sequence
    from ride_vo.tracker import TrackerConfig, load_config, parse_frames, preset, track
    from ride_vo.tracking.config import parse_settings

    if args.quiet:
        logging.getLogger().setLevel(logging.WARNING)
        logging.getLogger("ride_vo").setLevel(logging.WARNING)
    path = Path(args.sequence) if args.sequence else default_sample()
    if detect_format(path) == "mono":
        raise InputError(f"{path}: {MONO_REFUSED}")
    if args.out:
        out = Path(args.out)
        if out.exists() and not out.is_dir():  # before the (possibly slow) sequence opens
            raise InputError(f"-o {out}: exists and is not a folder")
    seq = open_sequence(path, ground_truth=args.ground_truth)
    cfg = (
        load_config(args.config)
        if args.config
        else (preset(args.preset) if args.preset is not None else TrackerConfig())
    )
    if getattr(args, "set", None):
        cfg = TrackerConfig.from_dict(parse_settings(args.set), base=cfg)
    if args.features is not None and not args.features.strip():
        raise InputError("--features '': name an extractor, or leave --features out for auto")
    if args.features:
        cfg.features = args.features
    if args.no_record:
        cfg.record = False
    if getattr(args, "device", None):
        cfg.device = args.device
    if getattr(args, "precision", None):
        cfg.precision = args.precision
    frames = parse_frames(args.frames, len(seq))
    out = Path(args.out) if args.out else Path("runs") / seq.name
    _not_inside_the_input(out, Path(getattr(seq, "path", path)))
    out = output_dir(out)
    stale = out / outputs.RECORDING
    if not cfg.record and stale.is_file():  # it would sit beside outputs it does not show
        stale.unlink()
        logging.getLogger("ride_vo").info(
            "removed %s of an earlier run (this run records none)", stale
        )
    res = track(seq, cfg, out, frames=frames, progress=not args.quiet)
    failed = nothing_tracked(res.summary)
    if failed:  # the summary says so too, then a one-line error and exit code 4
        res.summary["status"] = "failed"
        res.summary["error"] = failed
        outputs.write_summary(out / outputs.SUMMARY, res.summary)
    if not args.quiet:
        print(report(res.summary, out))
    if failed:
        raise NothingTracked(failed)
    return 0
