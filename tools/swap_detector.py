#!/usr/bin/env python
"""Keypoints of one learned model with the descriptors of another, on consecutive real frames.

    python tools/swap_detector.py A=MODEL.onnx B=OTHER.onnx [--images DIR] [--frames 1-100]
        [--steps 1 3] [--input-size 320] [--nms-radius 2] [--max-keypoints 2000] [--no-cross]
        [--json OUT]

Separates a checkpoint's detector from its descriptor: for every (keypoint model, descriptor
model) pair, each model's score map picks the keypoints (as the tracker does: top-k after NMS
at the given input size) and the other model's descriptor head describes them (its raw fields
at those map pixels, argmax group alignment). Frames i and i + step of DIR (default the left
images of ../shared/data/scared_d9_640) are matched by MNN and the matches scored by the
inliers of a MAGSAC++ fundamental matrix at 1, 2 and 4 px: real motion, no ground truth
needed (and the keypoints each image kept). Prints one line per (keypoints, descriptors,
step) and writes them to --json;
``--no-cross`` keeps each model's own pairing (a learning curve over checkpoints).

Both models must be trunk/head splits (``ride-vo export`` writes them) of networks with the
same border and group order; fp32, one onnxruntime thread.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from ride_vo.errors import exit_with  # noqa: E402

THRESHOLDS_PX = (1.0, 2.0, 4.0)


fail = functools.partial(exit_with, "swap_detector")  # one line on stderr, exit 2 (or code)


def parse_models(items: list[str]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep or not name or not path:
            fail(f"model {it!r}: expected NAME=PATH.onnx")
        if not Path(path).is_file():  # before RideExtractor, which asks for its sidecar first
            fail(f"model {path}: no such file")
        out[name] = Path(path)
    return out


def network_outputs(ex, image: np.ndarray) -> dict:
    """Score-map keypoints (rows, cols, scores) and the trunk of one image."""
    from ride_vo.features.ride import select_keypoints

    x, image_size, net_size = ex.preprocess(image)
    outs = dict(zip(ex.outputs, ex.run_network(x)))
    if "trunk" not in outs:
        fail(f"{ex.model_path} is not a trunk/head split")
    r, c, v = select_keypoints(
        outs["score"][0, 0], ex.max_keypoints, ex.nms_radius, ex.border_margin,
        ex.score_threshold,
    )  # fmt: skip
    return {"rows": r, "cols": c, "scores": v, "trunk": outs["trunk"][0],
            "image_size": image_size, "net_size": net_size}  # fmt: skip


def crossed_features(kp: dict, desc_ex, desc_out: dict):
    """Features at ``kp``'s keypoints described by ``desc_ex`` from its own trunk."""
    from ride_vo.features.base import Features
    from ride_vo.features.ride import align_sparse, to_image_pixels

    raw = desc_ex.sparse_descriptors(desc_out["trunk"], kp["rows"], kp["cols"])
    orient, desc = align_sparse(raw, desc_ex.group_order, "argmax")
    b = desc_ex.border
    xy = np.stack([kp["cols"] + b, kp["rows"] + b], axis=1).astype(np.float32)
    return Features(
        to_image_pixels(xy, kp["net_size"], kp["image_size"]),
        kp["scores"].astype(np.float32),
        desc,
        orient.astype(np.float32) * np.float32(360.0 / desc_ex.group_order),
        kp["image_size"],
    )


def pair_scores(f0, f1) -> dict[str, float]:
    from ride_vo.matching import match_mnn

    m = match_mnn(f0, f1)
    row = {"matches": float(len(m))}
    p0 = f0.keypoints[m[:, 0]].astype(np.float64)
    p1 = f1.keypoints[m[:, 1]].astype(np.float64)
    for th in THRESHOLDS_PX:
        n = 0
        if len(m) >= 8:
            _, mask = cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, th, 0.999, 1000)
            n = int(mask.sum()) if mask is not None else 0
        row[f"inliers_{th:g}px"] = float(n)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("models", nargs="+", help="NAME=PATH.onnx, two or more")
    ap.add_argument("--images", default=str(REPO.parent / "shared/data/scared_d9_640/left"))
    ap.add_argument("--frames", default="1-100", help="FIRST-LAST, 1-based (default 1-100)")
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--input-size", type=int, default=320)
    ap.add_argument("--nms-radius", type=int, default=2)
    ap.add_argument("--max-keypoints", type=int, default=2000)
    ap.add_argument(
        "--no-cross", action="store_true", help="each model's own keypoints and descriptors only"
    )
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from ride_vo.errors import RideVOError
    from ride_vo.features.ride import RideExtractor

    models = parse_models(args.models)
    try:
        a, b = (int(v) for v in args.frames.split("-"))
    except ValueError:
        fail(f"--frames {args.frames!r}: expected FIRST-LAST")
    if not 1 <= a <= b:
        fail(f"--frames {args.frames!r}: expected 1 <= FIRST <= LAST (1-based)")
    d = Path(args.images)
    files = (
        sorted(p for p in d.iterdir() if p.suffix.lower() in (".jpg", ".png")) if d.is_dir() else []
    )
    files = files[a - 1 : b]
    if len(files) < 2:
        fail(f"{d}: fewer than 2 images in frames {args.frames}")
    images = [cv2.imread(str(p)) for p in files]
    unreadable = [p.name for p, im in zip(files, images) if im is None]
    if unreadable:
        fail(f"{d}: {len(unreadable)} images do not decode ({', '.join(unreadable[:3])})")
    try:
        exs = {
            n: RideExtractor(
                p,
                max_keypoints=args.max_keypoints,
                input_size=args.input_size,
                nms_radius=args.nms_radius,
                threads=1,
            )  # fmt: skip
            for n, p in models.items()
        }
    except RideVOError as exc:
        fail(str(exc), exc.exit_code)
    combos = [(k, d) for k in exs for d in exs if not args.no_cross or k == d]
    # image by image, so that only one image's trunks are held (a trunk is ~16 MB at 320 px)
    feats: dict[tuple[str, str], list] = {c: [] for c in combos}
    for im in images:
        outs = {n: network_outputs(ex, im) for n, ex in exs.items()}
        for kp_name, desc_name in combos:
            f = crossed_features(outs[kp_name], exs[desc_name], outs[desc_name])
            feats[(kp_name, desc_name)].append(f)
    rows = []
    for (kp_name, desc_name), fs in feats.items():
        for step in args.steps:
            per = [pair_scores(fs[i], fs[i + step]) for i in range(len(fs) - step)]
            row = {"keypoints": kp_name, "descriptors": desc_name, "step": step,
                   "pairs": len(per), "keypoints_per_image": round(float(np.mean([len(f) for f in fs])), 1)}  # fmt: skip
            row.update({k: round(float(np.mean([p[k] for p in per])), 1) for k in per[0]})
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        res = {"command": " ".join(sys.argv), "models": {k: str(v) for k, v in models.items()},
               "images": os.path.relpath(d.resolve(), REPO), "frames": args.frames, "rows": rows}  # fmt: skip
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
