"""``ride-vo bench run``: end-to-end tracker speed per feature method and input size.

Runs :func:`ride_vo.tracker.track` (the same code as ``ride-vo run``, recording off) on the
first frames of a sequence once per (features, input size) and reports frames per second
end to end (wall time of the whole run: reading, rectification, features, depth, matching,
pose, refinement, outputs) with the mean milliseconds per frame of each stage, as a
Markdown table and JSON. The extraction-only benchmark is ``ride-vo bench extract``.

Input size is the longest image side given to the extractor (``native``: the sequence's own
size); keypoints are still returned in full-resolution pixels. The tracker's own default for
learned features is 320 px (see ``ride_vo.tracker.resolve_features``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

HELP = "end-to-end tracker frames per second per feature method and input size"

STAGES = ("read", "rectify", "features", "depth", "matching", "pose", "refine")


def _sizes(text: str) -> list[int | None]:
    out: list[int | None] = []
    for part in text.split(","):
        part = part.strip().lower()
        if part in ("native", "full", "none"):
            out.append(None)
            continue
        try:
            v = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--sizes: {part!r} is not a longest side in px or 'native'"
            ) from None
        if v < 64:
            raise argparse.ArgumentTypeError(f"--sizes: {v} px is too small (>= 64)")
        out.append(v)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sequence",
        nargs="?",
        default="sequences/synth_gentle",
        help="stereo sequence (default sequences/synth_gentle)",
    )
    p.add_argument(
        "--features",
        nargs="+",
        default=["sift", "orb"],
        help="feature methods (sift orb akaze ride-t ride silk-t ...; default sift orb)",
    )
    p.add_argument(
        "--sizes",
        type=_sizes,
        default=[None],
        help="extractor input sizes, comma list of longest sides in px or 'native' "
        "(default native; learned features at native size are slow on CPU)",
    )
    p.add_argument("--frames", type=int, default=20, help="frames from the start (default 20)")
    p.add_argument("--preset", default="default", help="tracker preset (default, fast, ...)")
    p.add_argument("-o", "--output", default=None, help="JSON output")
    p.add_argument("--markdown", default=None, help="also write the table as Markdown here")


def bench_one(seq, features: str, size: int | None, frames: int, preset: str) -> dict:
    """One tracker run; returns fps, per-stage ms and what the tracker reported."""
    from ride_vo.tracker import preset as get_preset
    from ride_vo.tracker import track

    cfg = get_preset(preset)
    cfg.features = features
    cfg.record = False
    cfg.input_size = 0 if size is None else size  # 0: native (None would be the auto size)
    with tempfile.TemporaryDirectory(prefix="ride-vo-bench-") as tmp:
        t0 = time.perf_counter()
        res = track(seq, cfg, tmp, frames=range(min(frames, len(seq))))
        wall = time.perf_counter() - t0
    s = res.summary
    ms = {k: float(v) for k, v in s["ms_per_frame"].items()}
    total = sum(ms.values())
    n = int(s["frames_processed"])
    return {
        "features": s["features"]["name"],
        "input_size": s["features"].get("input_size"),
        "frames": n,
        "posed": int(s["frames_posed"]),
        "keyframes": int(s["keyframes"]),
        "wall_s": wall,
        "fps": n / wall if wall > 0 else None,
        "ms_per_frame": ms,
        "non_feature_share": (total - ms.get("features", 0.0)) / total if total > 0 else None,
        "load_average": list(os.getloadavg()),
    }


def markdown_table(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"Sequence {result['sequence']}, first {result['frames']} frames, preset "
        f"{result['preset']}; {m['cpus']} CPUs, load average {m['loadavg_start'][0]:.1f} at "
        f"start, {m['loadavg_end'][0]:.1f} at end.",
        "",
        "| features | input size | frames posed | fps (end to end) | ms/frame: "
        + " / ".join(STAGES)
        + " | non-feature share |",
        "|---|---|---|---:|---|---:|",
    ]
    for r in result["rows"]:
        ms = r["ms_per_frame"]
        stages = " / ".join(f"{ms[k]:.0f}" if k in ms else "-" for k in STAGES)
        size = "native" if r["input_size"] is None else f"{r['input_size']} px"
        share = "-" if r["non_feature_share"] is None else f"{r['non_feature_share']:.0%}"
        lines.append(
            f"| {r['features']} | {size} | {r['posed']}/{r['frames']} | {r['fps']:.2f} | "
            f"{stages} | {share} |"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from ride_vo.datasets import open_sequence
    from ride_vo.errors import InputError

    if args.frames < 2:
        raise InputError("bench run: --frames must be at least 2")
    seq = open_sequence(args.sequence)
    result = {
        "sequence": str(args.sequence),
        "frames": args.frames,
        "preset": args.preset,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "loadavg_start": list(os.getloadavg()),
        },
        "rows": [],
    }
    for features in args.features:
        for size in args.sizes:
            row = bench_one(seq, features, size, args.frames, args.preset)
            result["rows"].append(row)
            print(
                f"{row['features']} @ {row['input_size'] or 'native'}: {row['fps']:.2f} fps "
                f"({row['posed']}/{row['frames']} posed)",
                flush=True,
            )
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    table = markdown_table(result)
    print(table)
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(json.dumps(result, indent=2))
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table + "\n")
    return 0
