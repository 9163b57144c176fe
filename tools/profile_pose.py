"""CPU time of the tracker's two pose estimators per tracked frame, per feature type.

Runs ``ride-vo run``'s tracker sequentially (``prefetch_frames=0``, no recording) on a
sequence and times every call of ``geometry.essential_pose`` (MAGSAC++ essential matrix,
the pose check) and ``geometry.pnp_pose`` (USAC PnP) with ``time.thread_time``, i.e. the
CPU of the calling thread, which the load of other jobs does not inflate much. Prints a
Markdown table and writes JSON.

    python tools/profile_pose.py ../shared/data/scared_d9_640 --frames 100:140 \\
        --features orb sift ride-p ride-t --json runs/profile_pose.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def profile(sequence: str, features: str, frames: str) -> dict:
    import ride_vo.tracking.frontend as frontend
    from ride_vo.datasets import open_sequence
    from ride_vo.tracker import track
    from ride_vo.tracking.config import TrackerConfig, parse_frames

    geo = frontend.geo
    calls: dict[str, list[float]] = {"essential": [], "pnp": []}
    matches: list[int] = []
    real_e, real_p = geo.essential_pose, geo.pnp_pose

    def timed(fn, times: list[float], sizes: list[int] | None = None):
        def call(*a, **k):
            t = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                times.append((time.thread_time() - t) * 1e3)
                if sizes is not None:
                    sizes.append(len(a[0]))

        return call

    geo.essential_pose = timed(real_e, calls["essential"], matches)
    geo.pnp_pose = timed(real_p, calls["pnp"])
    try:
        seq = open_sequence(sequence)
        cfg = TrackerConfig(features=features, record=False, prefetch_frames=0)
        with tempfile.TemporaryDirectory() as out:
            track(seq, cfg, out, frames=parse_frames(frames, len(seq)))
    finally:
        geo.essential_pose, geo.pnp_pose = real_e, real_p
    row = {"features": features, "calls": len(calls["essential"])}
    if matches:
        row["matches_median"] = float(np.median(matches))
    for k, v in calls.items():
        row[f"{k}_cpu_ms_median"] = float(np.median(v)) if v else None
        row[f"{k}_cpu_ms_mean"] = float(np.mean(v)) if v else None
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", help="stereo sequence (a folder ride-vo run reads)")
    p.add_argument(
        "--frames", default="100:140", help="START:END[:STEP], 0-based (default 100:140)"
    )
    p.add_argument("--features", nargs="+", default=["orb", "sift"], help="feature types")
    p.add_argument("--json", type=Path, default=None, help="JSON output")
    args = p.parse_args(argv)
    if not Path(args.sequence).exists():
        print(f"profile_pose: {args.sequence}: no such sequence", file=sys.stderr)
        return 2
    rows = [profile(args.sequence, f, args.frames) for f in args.features]
    print(f"{args.sequence}, frames {args.frames}, sequential, CPU ms per call (thread time)\n")
    print(
        "| features | calls | matches (median) | essential matrix median / mean | PnP median / mean |"
    )
    print("|---|---:|---:|---|---|")
    for r in rows:
        e = f"{r['essential_cpu_ms_median']:.1f} / {r['essential_cpu_ms_mean']:.1f}"
        q = f"{r['pnp_cpu_ms_median']:.1f} / {r['pnp_cpu_ms_mean']:.1f}"
        print(f"| {r['features']} | {r['calls']} | {r.get('matches_median', 0):.0f} | {e} | {q} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": "python tools/profile_pose.py " + " ".join(argv or sys.argv[1:])}
        meta["machine"] = f"{platform.machine()} {platform.processor()}".strip()
        args.json.write_text(json.dumps({**meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
