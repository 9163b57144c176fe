#!/usr/bin/env python
"""Average checkpoints of one network into one (a uniform weight "soup").

    python tools/average_checkpoints.py OUT.pt CKPT [CKPT ...] [--bn-batches N] [--data DIR]

CKPT: ride-vo checkpoints (snapshots, shipped ``.pt``) or training states (``last.pt``) of
the same configuration. Every floating-point entry is averaged with equal weight
(``ride_vo.ride.train.averaging``); with ``--bn-batches N`` the BatchNorm statistics are
then measured again on N training pairs of ``tools/train.sh``'s data (100 px crops, the
CPU run's sampler and augmentations, pairs drawn apart from the run's own). OUT is a
ride-vo checkpoint (``ride-vo export``, ``tools/eval.sh quick`` and ``tools/ship.sh`` read
it) whose ``info`` names its sources; its ``iteration`` is the largest of theirs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# pair indices far past any run's iterations: the recalibration pairs are not training pairs
BN_PAIR_OFFSET = 10_000_000


def train_specs(data: str, synth: str) -> list[str]:
    """``tools/train.sh``'s data list (the CPU run's)."""
    return [
        f"{data}/laparoscopy_cholecystectomy/endo.mp4",
        f"{data}/laparoscopy_cholecystectomy/frames_320x240",
        f"{data}/scared_d9_640:1-100",
        synth,
        f"{data}/train_extra",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the averaged checkpoint to write (.pt)")
    ap.add_argument("checkpoints", nargs="+", help="checkpoints or training states to average")
    ap.add_argument("--bn-batches", type=int, default=0, help="recalibrate BatchNorm on N pairs")
    ap.add_argument("--data", default=os.environ.get("RIDE_VO_SHARED_DATA", "../shared/data"))
    ap.add_argument("--synth", default="checkpoints/synth_train", help="the renders' folder")
    args = ap.parse_args(argv)
    if args.bn_batches < 0:
        ap.error(f"--bn-batches must be >= 0, got {args.bn_batches}")
    if len(args.checkpoints) < 2:
        ap.error("give at least two checkpoints to average")

    import torch

    from ride_vo.errors import InputError
    from ride_vo.ride.export import (
        CHECKPOINT_FORMAT,
        checkpoint_info,
        model_from_checkpoint_dict,
        read_checkpoint,
    )
    from ride_vo.ride.train.averaging import average_state_dicts, recalibrate_batchnorm
    from ride_vo.ride.train.trainer import eval_state_dict

    try:
        cks = [read_checkpoint(p) for p in args.checkpoints]
    except InputError as exc:
        print(f"average_checkpoints: {exc}", file=sys.stderr)
        return 2
    configs = [dict(c["config"]) for c in cks]
    for p, cfg in zip(args.checkpoints[1:], configs[1:]):
        if cfg != configs[0]:
            print(
                f"average_checkpoints: {p}: network {cfg.get('name')!r} differs from "
                f"{args.checkpoints[0]}'s {configs[0].get('name')!r}",
                file=sys.stderr,
            )
            return 2
    try:
        state = average_state_dicts([c["model"] for c in cks])
    except ValueError as exc:
        print(f"average_checkpoints: {exc}", file=sys.stderr)
        return 2
    model = model_from_checkpoint_dict({"config": cks[0]["config"], "model": state}, "average")
    iterations = [int(checkpoint_info(c).get("iteration", 0)) for c in cks]
    info = {
        "iteration": max(iterations),
        "averaged_from": [
            {"path": str(p), "iteration": it} for p, it in zip(args.checkpoints, iterations)
        ],
    }
    if args.bn_batches:
        from ride_vo.ride.train.data import Preprocess, load_source, parse_source, split_holdout
        from ride_vo.ride.train.trainer import PairSampler, collate

        torch.set_num_threads(1)
        pre = Preprocess(crop="auto", max_side=480)
        sources = []
        for spec in train_specs(args.data, args.synth):
            try:
                sources.append(split_holdout(load_source(parse_source(spec), pre), 10)[0])
            except (OSError, ValueError, InputError) as exc:
                print(f"average_checkpoints: training data {spec}: {exc}", file=sys.stderr)
                return 2
        cfg = model.config
        sampler = PairSampler(sources, 100, cfg.border, cfg.group_order if cfg.equivariant else 1)
        batches = (
            collate(sampler.pairs(BN_PAIR_OFFSET + i, 1)).images for i in range(args.bn_batches)
        )
        recalibrate_batchnorm(model, batches)
        info["bn_recalibrated_on_pairs"] = args.bn_batches
    out = {
        "format": CHECKPOINT_FORMAT,
        "config": cks[0]["config"],
        "model": eval_state_dict(model),
        "info": info,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    print(f"wrote {args.out}: the average of {len(cks)} checkpoints", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
