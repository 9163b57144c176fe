"""The tracker's back-end time per frame, split by frame kind, with the recording on and off.

Runs ``ride-vo run``'s tracker sequentially (``prefetch_frames=0``) on a sequence, in
rounds, each round once with the recording and once without, all in this one Python
process: the first round pays the process's one-time imports (rerun, pyarrow, pandas),
later rounds do not. Per run and frame the back-end is the sum of the frame's ``times_ms``
without ``features`` and ``overlap`` (what ``summary.json``'s ``backend_ms`` sums). Prints
one line per run and writes JSON.

    python tools/backend_split.py ../shared/data/scared_d9_640 --frames 100:140 \\
        --features orb --rounds 2 --json runs/backend_split.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def split(frames: list) -> dict:
    """Medians and means of per-frame back-end ms of a run's frame records."""
    be = np.array(
        [sum(v for k, v in r.times_ms.items() if k not in ("features", "overlap")) for r in frames]
    )
    kf = np.array([r.status == "keyframe" for r in frames])
    head = np.arange(len(be)) < 8
    return {
        "frames": len(be),
        "keyframes": int(kf.sum()),
        "median_all": float(np.median(be)),
        "mean_first8": float(be[head].mean()),
        "median_after_first8": float(np.median(be[~head])) if (~head).any() else None,
        "median_tracked": float(np.median(be[~kf])) if (~kf).any() else None,
        "median_keyframes": float(np.median(be[kf])) if kf.any() else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence")
    ap.add_argument("--frames", default="100:140", help="START:END, 0-based (default 100:140)")
    ap.add_argument("--features", default="orb")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from ride_vo.datasets import open_sequence
    from ride_vo.errors import InputError
    from ride_vo.tracking import TrackerConfig, parse_frames, track

    try:
        seq = open_sequence(args.sequence)
        frames = parse_frames(args.frames, len(seq))
    except InputError as exc:
        print(f"backend_split: {exc}", file=sys.stderr)
        return 2
    if args.rounds < 1:
        print("backend_split: --rounds must be >= 1", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.rounds):
            for record in (True, False):
                cfg = TrackerConfig(features=args.features, prefetch_frames=0, record=record)
                t0 = time.perf_counter()
                res = track(seq, cfg, Path(tmp) / f"r{rnd}_{record}", frames=frames)
                row = {"round": rnd + 1, "record": record, "wall_s": time.perf_counter() - t0}
                row.update(split(res.frames))
                rows.append(row)
                print(
                    " ".join(
                        f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in row.items()
                    ),
                    flush=True,
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        out = {
            "sequence": args.sequence,
            "frames": args.frames,
            "features": args.features,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "load_average": os.getloadavg(),
            "rows": rows,
        }
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
