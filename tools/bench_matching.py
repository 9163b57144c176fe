#!/usr/bin/env python
"""Matching time on real ORB descriptors, the current package beside a baseline tree.

    python tools/bench_matching.py [--baseline SRC] [--images DIR] [--first 100]
        [--pairs 3] [--features 2000] [--rounds 3] [--reps 5] [--json OUT]

The tracker's binary matcher (``match(..., "ratio", ratio=0.8, mutual=True)``) on ORB
descriptors (OpenCV, ``--features`` per image) of left frames ``first`` against ``first + 1
.. first + pairs`` of DIR (default the left images of ../shared/data/scared_d9_640). Each
code tree runs in its own process (``--baseline SRC``: a ``ride_vo`` package under SRC, e.g.
from ``git archive``), alternating, ``--rounds`` times; every process reports the median
over pairs x ``--reps`` calls of process CPU ms (all threads) and wall ms per call, and the
number of matches (the same for both trees when the matchers agree). Prints a table and
writes the rows to --json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from ride_vo.errors import exit_with

REPO = Path(__file__).resolve().parents[1]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # the images the worker lists

WORKER = r"""
import json, statistics, sys, time
from pathlib import Path
import cv2
import ride_vo.matching as m
images, first, pairs, nfeat, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
files = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
orb = cv2.ORB_create(nfeat)
ds = [orb.detectAndCompute(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), None)[1] for f in files[first:first + pairs + 1]]
cpu, wall, matches = [], [], []
for j in range(1, len(ds)):
    m.match(ds[0], ds[j], "ratio", ratio=0.8, mutual=True)  # warm-up (sessions, caches)
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        r = m.match(ds[0], ds[j], "ratio", ratio=0.8, mutual=True)
        cpu.append((time.process_time() - c0) * 1e3)
        wall.append((time.perf_counter() - w0) * 1e3)
    matches.append(int(len(r)))
print(json.dumps({"module": m.__file__, "cpu_ms": statistics.median(cpu),
                  "wall_ms": statistics.median(wall), "matches": matches,
                  "descriptors": [int(len(d)) for d in ds]}))
"""


fail = functools.partial(exit_with, "bench_matching")  # one line on stderr, exit 2 (or code)


def run_tree(src: Path, args: argparse.Namespace) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    cmd = [sys.executable, "-c", WORKER, str(args.images.resolve()), str(args.first), str(args.pairs),
           str(args.features), str(args.reps)]  # fmt: skip
    out = subprocess.run(cmd, env=env, cwd="/", capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"bench_matching: the run under {src} failed:\n{out.stderr[-2000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    module = Path(res.pop("module")).resolve()  # which tree ran; not kept (a local path)
    if not module.is_relative_to(src.resolve()):
        sys.exit(f"bench_matching: the run meant for {src} imported {module}")
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, default=None, help="a tree holding ride_vo/")
    ap.add_argument("--images", type=Path, default=REPO.parent / "shared/data/scared_d9_640/left")
    ap.add_argument("--first", type=int, default=100, help="0-based index of the first image")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--features", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.images.is_dir():
        fail(f"--images {args.images} is not a folder")
    if args.baseline is not None and not (args.baseline / "ride_vo").is_dir():
        fail(f"--baseline {args.baseline} holds no ride_vo/ package")
    for name in ("pairs", "reps"):
        if getattr(args, name) < 1:
            fail(f"--{name} {getattr(args, name)}: must be at least 1")
    if args.first < 0:
        fail(f"--first {args.first}: must be at least 0")
    n = sum(p.suffix.lower() in IMAGE_SUFFIXES for p in args.images.iterdir())  # as the worker
    if n < args.first + args.pairs + 1:
        fail(
            f"--images {args.images} holds {n} images: --first {args.first} --pairs "
            f"{args.pairs} needs {args.first + args.pairs + 1}"
        )
    trees = [("current", REPO)] + ([("baseline", args.baseline)] if args.baseline else [])
    rows = []
    for rnd in range(args.rounds):
        for name, src in trees:
            r = run_tree(src, args)
            rows.append({"round": rnd + 1, "code": name, **r})
    print("| round | code | CPU ms / call | wall ms / call | matches per pair |")
    print("|---:|---|---:|---:|---|")
    for r in rows:
        m = " / ".join(str(x) for x in r["matches"])
        print(f"| {r['round']} | {r['code']} | {r['cpu_ms']:.1f} | {r['wall_ms']:.1f} | {m} |")
    if args.json:
        load = os.getloadavg()
        args.json.write_text(json.dumps({
            "command": "python tools/bench_matching.py " + " ".join(sys.argv[1:]),
            "machine": f"{platform.machine()} cpus={os.cpu_count()}",
            "load_average_at_end": list(load),
            "rows": rows,
        }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
