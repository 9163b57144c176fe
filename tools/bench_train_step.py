"""Seconds per training step of this checkout beside another tree of the package.

    .venv/bin/python tools/bench_train_step.py STATE [--baseline SRC] [--steps 8] [--rounds 2]

STATE is a `last.pt` of `ride-vo train` (e.g. model/training/ride-t/last.pt); SRC a folder
holding another `ride_vo/` (e.g. `git archive COMMIT ride_vo | tar -x -C SRC`). Each round
runs every tree in its own process (the order alternating), each loading STATE and taking
the same `--steps` training steps on the run's data (tools/train.sh's sources, one torch
thread, float32, the run's own training settings, or those of --set KEY=VALUE). Prints the median seconds per step
of each tree per round, and whether the trees computed the same losses, bit for bit.
Prints a table and writes JSON with --json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # also when run by runpy (workers)
from bench_train_precision import TRAIN_DATA  # noqa: E402  (tools/train.sh's sources)

from ride_vo.errors import exit_with  # noqa: E402

fail = functools.partial(exit_with, "bench_train_step")  # one line on stderr, exit 2 (or code)


def worker(state: str, steps: int, data: list[str], work: Path, over: list[str]) -> None:
    """Run ``steps`` training steps from ``state``; print JSON {seconds, losses}."""
    import time

    import torch

    from ride_vo.ride.train.data import Preprocess, load_source, parse_source, split_holdout
    from ride_vo.ride.train.trainer import TrainConfig, Trainer

    torch.set_num_threads(1)
    ck = torch.load(state, map_location="cpu", weights_only=False)
    run = dict(ck.get("train_config") or {})
    known = TrainConfig.__dataclass_fields__
    kw = {k: v for k, v in run.items() if k in known}
    kw.update(threads=1, val_pairs=0, progress=False, precision="fp32")
    for item in over:  # KEY=VALUE over the run's settings, e.g. crop=182 batch=2
        k, v = item.split("=", 1)
        try:  # numbers and true/false as JSON, anything else as text
            kw[k] = json.loads(v)
        except json.JSONDecodeError:
            kw[k] = v
    pre = Preprocess(crop="auto", max_side=480)
    train = [split_holdout(load_source(parse_source(s), pre), 10)[0] for s in data]
    out_dir = work / str(os.getpid())
    t = Trainer(TrainConfig(**kw), train, [], str(out_dir))
    t.load(state)
    seconds, losses = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        losses.append(float(t.step()["loss"]))
        seconds.append(time.perf_counter() - t0)
    import ride_vo

    package = str(Path(ride_vo.__file__).parent)
    print(json.dumps({"seconds": seconds, "losses": losses, "package": package}))


def run_tree(
    src: Path | None, state: str, steps: int, data: list[str], work: Path, over: list[str]
) -> dict:
    # the tree goes first on sys.path: before the working directory (the run's relative
    # data paths need the repository as cwd) and before the editable install
    first = f"sys.path.insert(0, {str(src.resolve())!r}); " if src is not None else ""
    code = (
        f"import sys, runpy; {first}sys.argv = sys.argv[1:]; "
        f"runpy.run_path({str(Path(__file__).resolve())!r}, run_name='__main__')"
    )
    args = [
        sys.executable,
        "-c",
        code,
        "x",
        state,
        "--worker",
        "--steps",
        str(steps),
        "--work",
        str(work),
        *(["--set", *over] if over else []),
        "--data",
        *data,
    ]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(
            f"bench_train_step: the {'baseline' if src else 'current'} tree failed:\n{res.stderr[-2000:]}"
        )
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("state")
    ap.add_argument("--baseline", type=Path, help="a folder holding another ride_vo/ package")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--data", nargs="+", default=TRAIN_DATA)
    ap.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="training settings over the state's, e.g. crop=182 batch=2",
    )
    ap.add_argument(
        "--work",
        type=Path,
        default=Path("runs/bench_train_step"),
        help="the trainers' scratch folder",
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if not Path(a.state).is_file():
        fail(f"{a.state} does not exist")
    if a.worker:
        worker(a.state, a.steps, a.data, a.work, a.set)
        return
    from ride_vo.errors import InputError
    from ride_vo.ride.train.data import parse_source
    from ride_vo.ride.train.trainer import TrainConfig

    for item in a.set:
        if "=" not in item or item.split("=", 1)[0] not in TrainConfig.__dataclass_fields__:
            fail(f"--set {item!r}: expected KEY=VALUE with a training setting as KEY")
    if a.baseline is not None and not (a.baseline / "ride_vo" / "__init__.py").is_file():
        fail(f"{a.baseline} holds no ride_vo/ package")
    for spec in a.data:  # the workers read them from the repository (their cwd)
        try:
            path = ROOT / parse_source(spec).path
        except InputError as e:
            fail(str(e))
        if not path.exists():
            fail(f"--data {spec}: no such file or folder")
    trees = {"current": None} | ({"baseline": a.baseline} if a.baseline else {})
    rows, losses = [], {}
    for r in range(a.rounds):
        order = list(trees) if r % 2 == 0 else list(trees)[::-1]
        for name in order:
            out = run_tree(trees[name], a.state, a.steps, a.data, a.work, a.set)
            med = statistics.median(out["seconds"])
            if r == 0:
                print(f"{name}: ride_vo from {out['package']}")
            rows.append(
                {"round": r + 1, "tree": name, "median_s_per_step": med, "seconds": out["seconds"]}
            )
            losses.setdefault(name, out["losses"])
    print(f"Trainer.step from {a.state}, {a.steps} steps per process, one torch thread, float32")
    print("| round | tree | median s/step |\n|---|---|---:|")
    for row in rows:
        print(f"| {row['round']} | {row['tree']} | {row['median_s_per_step']:.3f} |")
    same = None
    if "baseline" in losses:
        same = losses["baseline"] == losses["current"]
        print(f"the same losses in both trees, bit for bit: {'yes' if same else 'no'}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(
            json.dumps(
                {
                    "state": a.state,
                    "steps": a.steps,
                    "rows": rows,
                    "losses": losses,
                    "same_losses": same,
                },
                indent=1,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
