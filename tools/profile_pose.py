"""CPU time of the tracker's two pose estimators per tracked frame, per feature type.

Runs ``ride-vo run``'s tracker sequentially (``prefetch_frames=0``, no recording) on a
sequence and times every call of ``geometry.essential_pose`` (MAGSAC++ essential matrix,
the pose check) and ``geometry.pnp_pose`` (USAC PnP) with ``time.thread_time``, i.e. the
CPU of the calling thread, which the load of other jobs does not inflate much. Prints a
Markdown table and writes JSON.

    python tools/profile_pose.py ../shared/data/scared_d9_640 --frames 100:140 \\
        --features orb sift ride-p ride-t --json runs/profile_pose.json

``--lo METHOD:ITERATIONS ...`` also replays every PnP problem of the run (the tracker's
own calls, captured) with each of those local optimisations (``geometry.pnp_pose``'s
``lo_method`` and ``lo_iterations``, the tracker's ``pnp_lo_method`` and
``pnp_lo_iterations``; an optional third field is ``max_points``, the tracker's
``pnp_max_points``: RANSAC on that many evenly spaced matches), three times each, and reports its CPU ms per call and how far its
pose lies from the tracker's (rotation degrees, translation mm):

    python tools/profile_pose.py ../shared/data/scared_d9_640 --features orb \\
        --lo sigma:10 sigma:0 inner:10 inner:3 gc:10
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


def parse_lo(spec: str) -> tuple[str, int, int]:
    """'inner:3' -> ('inner', 3, 0); 'sigma:10:400' -> ('sigma', 10, 400)."""
    from ride_vo.geometry import LO_METHODS

    method, *rest = spec.split(":")
    if method not in LO_METHODS or len(rest) not in (1, 2) or not all(x.isdigit() for x in rest):
        raise argparse.ArgumentTypeError(
            f"{spec!r}: expected METHOD:ITERATIONS[:MAX_POINTS], METHOD one of "
            f"{', '.join(LO_METHODS)}"
        )
    return method, int(rest[0]), int(rest[1]) if len(rest) == 2 else 0


REPLAY_ROUNDS = 3  # calls per problem and setting in --lo, timed together


def replay(problems: list[tuple], lo: list[tuple[str, int, int]]) -> list[dict]:
    """Each captured ``pnp_pose`` call again with each (method, iterations, max points):
    CPU ms per call and the pose's distance to the captured call's own result."""
    from ride_vo import geometry as geo

    out = []
    for method, iters, max_points in lo:
        ms, rot, trans = [], [], []
        for args, kwargs, ref in problems:
            kw = {**kwargs, "lo_method": method, "lo_iterations": iters, "max_points": max_points}
            t = time.thread_time()
            for _ in range(REPLAY_ROUNDS):
                res = geo.pnp_pose(*args, **kw)
            ms.append((time.thread_time() - t) * 1e3 / REPLAY_ROUNDS)
            if res.ok and ref.ok:
                D = geo.inv_se3(ref.T_cr) @ res.T_cr
                rot.append(geo.rotation_angle_deg(D[:3, :3]))
                trans.append(float(np.linalg.norm(D[:3, 3])))
        out.append({
            "lo": f"{method}:{iters}" + (f":{max_points}" if max_points else ""),
            "cpu_ms_median": float(np.median(ms)) if ms else None,
            "rotation_diff_deg_mean": float(np.mean(rot)) if rot else None,
            "rotation_diff_deg_max": float(np.max(rot)) if rot else None,
            "translation_diff_mm_mean": float(np.mean(trans)) if trans else None,
        })  # fmt: skip
    return out


def profile(sequence: str, features: str, frames: str, lo: list | None = None) -> dict:
    import ride_vo.tracking.frontend as frontend
    from ride_vo.datasets import open_sequence
    from ride_vo.tracker import track
    from ride_vo.tracking.config import TrackerConfig, parse_frames

    geo = frontend.geo
    calls: dict[str, list[float]] = {"essential": [], "pnp": []}
    matches: list[int] = []
    real_e, real_p = geo.essential_pose, geo.pnp_pose

    problems: list[tuple] = []  # (args, kwargs, result) of every PnP call, for --lo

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

    def captured(fn):  # the tracker hands PnP fresh arrays per call: no copies needed
        def call(*a, **k):
            res = fn(*a, **k)
            problems.append((a, k, res))
            return res

        return call

    geo.essential_pose = timed(real_e, calls["essential"], matches)
    geo.pnp_pose = timed(captured(real_p) if lo else real_p, calls["pnp"])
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
    if lo:
        row["pnp_problems"] = len(problems)
        row["lo_replay"] = replay(problems, lo)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", help="stereo sequence (a folder ride-vo run reads)")
    p.add_argument(
        "--frames", default="100:140", help="START:END[:STEP], 0-based (default 100:140)"
    )
    p.add_argument("--features", nargs="+", default=["orb", "sift"], help="feature types")
    p.add_argument("--json", type=Path, default=None, help="JSON output")
    p.add_argument(
        "--lo",
        nargs="+",
        type=parse_lo,
        default=None,
        metavar="METHOD:ITERATIONS[:MAX_POINTS]",
        help="also replay the run's PnP problems with these local optimisations and RANSAC "
        "subsets (sigma:10 sigma:10:400 ...)",
    )
    args = p.parse_args(argv)
    if not Path(args.sequence).exists():
        print(f"profile_pose: {args.sequence}: no such sequence", file=sys.stderr)
        return 2
    rows = [profile(args.sequence, f, args.frames, args.lo) for f in args.features]
    print(f"{args.sequence}, frames {args.frames}, sequential, CPU ms per call (thread time)\n")
    print(
        "| features | calls | matches (median) | essential matrix median / mean | PnP median / mean |"
    )
    print("|---|---:|---:|---|---|")
    for r in rows:
        e = f"{r['essential_cpu_ms_median']:.1f} / {r['essential_cpu_ms_mean']:.1f}"
        q = f"{r['pnp_cpu_ms_median']:.1f} / {r['pnp_cpu_ms_mean']:.1f}"
        print(f"| {r['features']} | {r['calls']} | {r.get('matches_median', 0):.0f} | {e} | {q} |")
    for r in rows:
        if "lo_replay" not in r:
            continue
        print(
            f"\n{r['features']}: {r['pnp_problems']} PnP problems replayed, "
            f"{REPLAY_ROUNDS} times each\n"
        )
        print(
            "| local optimisation | CPU ms per call (median) | rotation vs the run's, deg mean / max | translation, mm mean |"
        )
        print("|---|---:|---|---:|")
        f = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
        for x in r["lo_replay"]:
            print(
                f"| {x['lo']} | {f(x['cpu_ms_median'], 1)} | {f(x['rotation_diff_deg_mean'], 4)} / {f(x['rotation_diff_deg_max'])} | {f(x['translation_diff_mm_mean'], 4)} |"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": "python tools/profile_pose.py " + " ".join(argv or sys.argv[1:])}
        meta["machine"] = f"{platform.machine()} {platform.processor()}".strip()
        args.json.write_text(json.dumps({**meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
