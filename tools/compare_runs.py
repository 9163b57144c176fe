"""Compare two training runs at equal iterations: seconds per iteration and loss curves.

    .venv/bin/python tools/compare_runs.py RUN_A RUN_B [--window 50] [--names A B]

RUN_A and RUN_B are `ride-vo train --out` folders that started from the same state with the
same seed and data, so iteration i drew the same pairs in both (an A/B of one setting, e.g.
`--precision`). Prints Markdown: the median `s_per_it` of the rows both logged, the mean
loss terms per window of iterations with B - A, the paired difference of the logged rows
(mean, its standard error, and the spread of A's rows as the scale of the curve's noise),
and the validations both ran.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from pathlib import Path

TERMS = ("loss", "orientation", "description", "keypoint")
VAL_TERMS = ("loss", "orientation", "description", "keypoint", "mma3_rot", "mma5_rot")


def read(path: Path) -> dict[int, dict[str, float]]:
    if not path.exists():
        return {}
    with path.open() as f:
        rows = {}
        for r in csv.DictReader(f):
            rows[int(float(r["iteration"]))] = {k: float(v) for k, v in r.items() if v}
        return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_a", type=Path)
    ap.add_argument("run_b", type=Path)
    ap.add_argument("--window", type=int, default=50, help="iterations per window")
    ap.add_argument("--names", nargs=2, default=None, help="column names (default the folders)")
    args = ap.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"compare_runs: {msg}", file=sys.stderr)
        return 2

    for run in (args.run_a, args.run_b):
        if not run.is_dir():
            return fail(f"{run}: no such folder")
        if not (run / "train.csv").is_file():
            return fail(f"{run}: no train.csv (not a `ride-vo train --out` folder)")
    if args.window < 1:
        return fail(f"--window {args.window}: must be at least 1")
    na, nb = args.names or (args.run_a.name, args.run_b.name)
    ta, tb = read(args.run_a / "train.csv"), read(args.run_b / "train.csv")
    common = sorted(set(ta) & set(tb))
    if not common:
        return fail("no iteration logged by both runs")
    sa = [ta[i]["s_per_it"] for i in common]
    sb = [tb[i]["s_per_it"] for i in common]
    ma, mb = statistics.median(sa), statistics.median(sb)
    print(f"iterations {common[0]}-{common[-1]}: {len(common)} rows logged by both\n")
    print(f"| s per iteration (train.csv rows) | {na} | {nb} | {na} / {nb} |")
    print("|---|---|---|---|")
    print(f"| median | {ma:.3f} | {mb:.3f} | {ma / mb:.2f} |")
    if len(common) > 1:  # quartiles need two rows
        qa, qb = statistics.quantiles(sa, n=4), statistics.quantiles(sb, n=4)
        print(f"| quartiles | {qa[0]:.3f}-{qa[2]:.3f} | {qb[0]:.3f}-{qb[2]:.3f} | |")
    print()

    w = args.window
    print("| iterations | " + " | ".join(f"{t} {na} / {nb} (B-A)" for t in TERMS) + " |")
    print("|---|" + "---|" * len(TERMS))
    first = common[0] - (common[0] - 1) % w
    for lo in range(first, common[-1] + 1, w):
        its = [i for i in common if lo <= i < lo + w]
        if not its:
            continue
        cells = []
        for t in TERMS:
            a = statistics.fmean(ta[i][t] for i in its)
            b = statistics.fmean(tb[i][t] for i in its)
            cells.append(f"{a:.4f} / {b:.4f} ({b - a:+.4f})")
        print(f"| {its[0]}-{its[-1]} | " + " | ".join(cells) + " |")
    print()
    print("| term | mean B-A per row | standard error | sd of A's rows | mean of A |")
    print("|---|---|---|---|---|")
    for t in TERMS:
        d = [tb[i][t] - ta[i][t] for i in common]
        se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
        sd = statistics.stdev(ta[i][t] for i in common) if len(common) > 1 else float("nan")
        mean_a = statistics.fmean(ta[i][t] for i in common)
        print(f"| {t} | {statistics.fmean(d):+.5f} | {se:.5f} | {sd:.4f} | {mean_a:.4f} |")

    va, vb = read(args.run_a / "val.csv"), read(args.run_b / "val.csv")
    vcommon = sorted(set(va) & set(vb))
    if vcommon:
        print("\n| validation @ | " + " | ".join(f"{t} {na} / {nb}" for t in VAL_TERMS) + " |")
        print("|---|" + "---|" * len(VAL_TERMS))
        for i in vcommon:
            cells = [f"{va[i].get(t, math.nan):.4f} / {vb[i].get(t, math.nan):.4f}"
                     for t in VAL_TERMS]  # fmt: skip
            print(f"| {i} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
