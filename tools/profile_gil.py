"""Which of the tracker's stages release Python's GIL, i.e. could overlap with tracking on a
thread.

Runs the tracker sequentially (``prefetch_frames=0``, no recording) on a sequence and keeps
the first calls of each stage's function: feature extraction, matching, the essential
matrix (MAGSAC++), PnP (USAC), SGBM keypoint depth and the window refinement (all of it,
and GTSAM's Levenberg-Marquardt ``optimize`` inside it on its own). Each
kept call is then replayed on a worker thread while the main thread counts a pure-Python
loop, and the count's rate is compared with its rate while the worker busies a core for as
long without the GIL (hashlib on large data), so that both see the same competition for
the cores. ``main pace`` near 0 means the stage holds the GIL (no other Python code runs
meanwhile, so a thread gains nothing); near 1, it releases it as well as the control. A
stage that mixes Python with library calls lands in between. Prints a Markdown table and
writes JSON.

    python tools/profile_gil.py ../shared/data/scared_d9_640 --frames 100:130 \\
        --features orb --json runs/profile_gil.json
"""

from __future__ import annotations

import argparse
import copy
import importlib
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

# stage -> (module, function) as the tracker looks it up at call time
STAGES: dict[str, tuple[str, str]] = {
    "matching": ("ride_vo.matching", "match"),
    "essential": ("ride_vo.geometry", "essential_pose"),
    "pnp": ("ride_vo.geometry", "pnp_pose"),
    "depth": ("ride_vo.stereo_depth", "keypoint_depth_sgbm"),
    "refine": ("ride_vo.graph", "refine_window"),
}
ORDER = ("extraction", *STAGES, "refine: LM optimize")


def capture(sequence: str, features: str, frames: str, keep: int) -> dict[str, list]:
    """The first ``keep`` calls of every stage in a sequential run: (function, args, kwargs)."""
    from ride_vo.datasets import open_sequence
    from ride_vo.tracking.config import TrackerConfig, parse_frames
    from ride_vo.tracking.tracker import Tracker

    calls: dict[str, list] = {s: [] for s in ORDER}
    lock = threading.Lock()

    def remember(stage: str, fn, a: tuple, k: dict) -> None:
        with lock:
            if len(calls[stage]) < keep:
                calls[stage].append((fn, a, k))

    def keeper(stage: str, fn):
        def call(*a, **k):
            remember(stage, fn, copy.deepcopy(a), copy.deepcopy(k))
            return fn(*a, **k)

        return call

    modules = {s: importlib.import_module(m) for s, (m, _) in STAGES.items()}
    real = {s: getattr(modules[s], f) for s, (_, f) in STAGES.items()}
    for s, (_, f) in STAGES.items():
        setattr(modules[s], f, keeper(s, real[s]))
    import gtsam

    lm = gtsam.LevenbergMarquardtOptimizer

    def lm_optimize(graph, values, params):
        return lm(graph, values, params).optimize()

    def lm_keeper(graph, values, params):  # GTSAM's objects are kept, not copied
        remember("refine: LM optimize", lm_optimize, (graph, values, params), {})
        return lm(graph, values, params)

    gtsam.LevenbergMarquardtOptimizer = lm_keeper
    try:
        seq = open_sequence(sequence)
        cfg = TrackerConfig(features=features, record=False, prefetch_frames=0, depth="sgbm")
        with tempfile.TemporaryDirectory() as out:
            tr = Tracker(seq, cfg, Path(out))
            tr.source.extractor = keeper("extraction", tr.extractor)
            tr.run(parse_frames(frames, len(seq)))
    finally:
        gtsam.LevenbergMarquardtOptimizer = lm
        for s, (_, f) in STAGES.items():
            setattr(modules[s], f, real[s])
    return calls


def _count_while(work) -> tuple[float, float]:
    """Run ``work`` on a worker thread; the main thread's pure-Python loop rate meanwhile
    (iterations / s) and the wall time (s)."""
    done = threading.Event()

    def run():
        try:
            work()
        finally:
            done.set()

    th = threading.Thread(target=run)
    n, t0 = 0, time.perf_counter()
    th.start()
    while not done.is_set():
        n += 1
    dt = time.perf_counter() - t0
    th.join()
    return n / dt, dt


def burn(seconds: float) -> None:
    """Busy one core for ``seconds`` without the GIL (hashlib releases it on large data):
    the control, whose load on the cores is that of a GIL-free call."""
    import hashlib

    data = bytes(1 << 20)
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        hashlib.sha256(data).digest()


def replay_round(stage_calls: list) -> tuple[float, float]:
    """One replay of the calls beside the main loop: (main pace, wall s per call)."""

    def replay():
        for fn, a, k in stage_calls:
            fn(*a, **k)

    rate, dt = _count_while(replay)
    free, _ = _count_while(lambda: burn(dt))
    return rate / free, dt / len(stage_calls)


def measure(stage_calls: list, rounds: int) -> dict:
    """Serial wall ms per call, and the main thread's pace while the calls replay."""
    t0 = time.perf_counter()
    for fn, a, k in stage_calls:
        fn(*a, **k)
    serial = (time.perf_counter() - t0) / len(stage_calls)
    # hand the GIL over every 0.5 ms (Python's default: 5 ms), so that the few Python
    # steps between a stage's library calls do not give the main loop whole slices
    interval = sys.getswitchinterval()
    sys.setswitchinterval(5e-4)
    try:
        paces, walls = zip(*(replay_round(stage_calls) for _ in range(rounds)))
    finally:
        sys.setswitchinterval(interval)
    return {
        "calls": len(stage_calls),
        "serial_ms_per_call": serial * 1e3,
        "threaded_ms_per_call": float(np.median(walls)) * 1e3,
        "main_pace": float(np.median(paces)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequence", help="stereo sequence (a folder ride-vo run reads)")
    p.add_argument(
        "--frames", default="100:130", help="START:END[:STEP], 0-based (default 100:130)"
    )
    p.add_argument("--features", default="orb", help="feature type (default orb)")
    p.add_argument("--calls", type=int, default=5, help="calls kept per stage (default 5)")
    p.add_argument("--rounds", type=int, default=3, help="replays per stage (median; default 3)")
    p.add_argument("--json", type=Path, default=None, help="JSON output")
    args = p.parse_args(argv)
    if not Path(args.sequence).exists():
        print(f"profile_gil: {args.sequence}: no such sequence", file=sys.stderr)
        return 2
    if args.calls < 1 or args.rounds < 1:
        print("profile_gil: --calls and --rounds must be at least 1", file=sys.stderr)
        return 2
    calls = capture(args.sequence, args.features, args.frames, args.calls)
    rows = []
    for stage in ORDER:
        if calls[stage]:
            rows.append({"stage": stage, **measure(calls[stage], args.rounds)})
        else:
            rows.append({"stage": stage, "calls": 0})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{args.sequence}, frames {args.frames}, {args.features}; {os.cpu_count()} CPUs, "
        f"load average {load:.1f}\n"
    )
    print("| stage | calls | ms per call, alone | ms per call, beside the loop | main pace |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        if not r["calls"]:
            print(f"| {r['stage']} | 0 | - | - | - |")
            continue
        print(
            f"| {r['stage']} | {r['calls']} | {r['serial_ms_per_call']:.1f} | "
            f"{r['threaded_ms_per_call']:.1f} | {r['main_pace']:.2f} |"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": "python tools/profile_gil.py " + " ".join(argv or sys.argv[1:])}
        meta["machine"] = f"{platform.machine()} {platform.processor()}".strip()
        meta["cpus"], meta["load_average"] = os.cpu_count(), load
        args.json.write_text(json.dumps({**meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
