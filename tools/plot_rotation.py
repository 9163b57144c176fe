#!/usr/bin/env python
"""One per-angle MMA curve for the methods of several `ride-vo eval rotation` runs.

The learned rows of docs/RESULTS.md 1a run separately from the classical ones (ride-t
takes an hour for the 360 pairs here), so their results.json files are merged into one
plot. A method found in more than one file (SIFT re-run beside each model) is taken from
the first, and the script says whether its other runs agree.

    python tools/plot_rotation.py runs/a/rotation_scared/results.json \\
        runs/b/rotation_scared/results.json -o docs/results/rotation_scared_all_mma3.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def load_rotation_results(path: Path) -> dict:
    """results.json of `eval rotation` -> {method: {"per_angle": {angle: {eps: mma}}, "mma": ...}}."""
    try:
        d = json.loads(Path(path).read_text())
        res = d["results"]
        if d.get("experiment") != "rotation":
            raise KeyError("experiment")
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{path}: not a results.json of `ride-vo eval rotation` ({e})") from None

    def floats(m: dict) -> dict:
        return {float(k): v for k, v in m.items()}

    return {
        name: {
            "per_angle": {float(a): floats(v) for a, v in r["per_angle"].items()},
            "mma": floats(r["mma"]),
        }
        for name, r in res.items()
    }


def merge(runs: list[tuple[Path, dict]]) -> tuple[dict, list[str]]:
    """First run of each method wins; notes say whether repeats agree with it."""
    merged: dict = {}
    notes = []
    for path, res in runs:
        for name, r in res.items():
            if name not in merged:
                merged[name] = r
                continue
            first, again = merged[name]["per_angle"], r["per_angle"]
            same = first.keys() == again.keys() and all(
                first[a].keys() == again[a].keys()
                and np.allclose([first[a][e] for e in first[a]], [again[a][e] for e in first[a]])
                for a in first
            )
            notes.append(f"{name} in {path}: {'same as' if same else 'DIFFERS from'} its first run")
    return merged, notes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("results", nargs="+", type=Path, help="results.json files of eval rotation")
    p.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--eps", type=float, default=3.0, help="MMA threshold in px (default 3)")
    args = p.parse_args(argv)
    from ride_vo.eval.report import plot_rotation_curve

    merged, notes = merge([(f, load_rotation_results(f)) for f in args.results])
    for n in notes:
        print(n, file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_rotation_curve(merged, args.out, eps=args.eps)
    for name, r in merged.items():
        print(f"{name}: MMA@{args.eps:g} {r['mma'].get(args.eps, float('nan')):.3f}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
