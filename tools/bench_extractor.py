"""The ride-t extractor alone, as the tracker configures it on the CPU, variants interleaved.

    python tools/bench_extractor.py [--frames DIR] [--rounds 3] [--baseline-model M] > out.jsonl

Every variant runs in this one process (RideExtractor call: BGR -> gray, resize to 320 px,
network, top-2,000 with NMS radius 2, alignment), on the first 20 frames of DIR (default
../shared/data/scared_d9_640/left), onnxruntime threads not spinning, one warm-up call
each, then ``--rounds`` rounds over the variants; one JSON line per variant with the CPU
(process) and wall ms per frame of every round, and a last line with the load average.
``--baseline-model M`` (another export of the same network, e.g. the package's models
before a change, ``git archive REV ride_vo/models``) adds M's sparse-head variants at one
thread to the interleaving, so that a change to the exported graphs is timed beside its
baseline. The shared machine's load moves the figures: compare rows of one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import onnxruntime as ort

from ride_vo.features import packaged_model_dir
from ride_vo.features.ride import RideExtractor

VARIANTS = [
    ("fp32, dense graph, onnxruntime default threads", "fp32", False, None),
    ("fp32, trunk + sparse head, default threads", "fp32", True, None),
    ("fp32, trunk + sparse head, 1 thread", "fp32", True, 1),
    ("int8, trunk + float sparse head, default threads", "int8", True, None),
    ("int8, trunk + float sparse head, 1 thread", "int8", True, 1),
]


def _shown(path: Path) -> str:
    """A model path as the JSON records it: relative to the repository when inside it."""
    repo = Path(__file__).resolve().parents[1]
    p = Path(path).resolve()
    return str(p.relative_to(repo)) if p.is_relative_to(repo) else str(path)


def build(model: Path, prec: str, sparse: bool, threads: int | None) -> RideExtractor:
    ex = RideExtractor(
        model, max_keypoints=2000, input_size=320, nms_radius=2, precision=prec,
        sparse_head=sparse, threads=threads, providers=["CPUExecutionProvider"],
    )  # fmt: skip
    so = ort.SessionOptions()  # as the tracker rebuilds it: threads sleep between runs
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        so.intra_op_num_threads = threads
    ex.session = ort.InferenceSession(str(ex.model_path), so, providers=["CPUExecutionProvider"])
    return ex


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--frames", default="../shared/data/scared_d9_640/left")
    ap.add_argument("--model", default=str(packaged_model_dir() / "ride-t.onnx"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--baseline-model", default=None, help="another export to time beside")
    args = ap.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"bench_extractor: {msg}", file=sys.stderr)
        return 2

    if args.rounds < 1:
        return fail(f"--rounds {args.rounds}: must be at least 1")
    for opt, model in (("--model", args.model), ("--baseline-model", args.baseline_model)):
        if model is not None and not Path(model).is_file():
            return fail(f"{opt} {model}: no such file")
    if not Path(args.frames).is_dir():
        return fail(f"--frames {args.frames}: no such folder")
    files = sorted(p for p in Path(args.frames).iterdir() if p.suffix in (".jpg", ".png"))[:20]
    if not files:
        return fail(f"--frames {args.frames}: no .jpg or .png images in it")
    imgs = [cv2.imread(str(f)) for f in files]
    unread = [f for f, im in zip(files, imgs) if im is None]
    if unread:
        return fail(f"{unread[0]}: cannot read the image")
    print(json.dumps({"load_start": os.getloadavg()}))
    variants = [(name, Path(args.model), *rest) for name, *rest in VARIANTS]
    if args.baseline_model:
        variants += [
            (f"baseline {name}", Path(args.baseline_model), *rest)
            for name, *rest in VARIANTS
            if rest[1] and rest[2] == 1
        ]
    exs = [build(m, p, s, t) for _, m, p, s, t in variants]
    for ex in exs:
        ex(imgs[0])
    res: list[list[tuple[float, float, int]]] = [[] for _ in exs]
    for _ in range(args.rounds):
        for i, ex in enumerate(exs):
            c, w = time.process_time(), time.perf_counter()
            n = sum(len(ex(im).keypoints) for im in imgs)
            res[i].append(((time.process_time() - c) * 1e3 / len(imgs),
                           (time.perf_counter() - w) * 1e3 / len(imgs), n // len(imgs)))  # fmt: skip
    for (name, *_), ex, r in zip(variants, exs, res):
        print(json.dumps({
            "variant": name, "model": _shown(ex.model_path),
            "cpu_ms": [round(a, 1) for a, _, _ in r], "wall_ms": [round(b, 1) for _, b, _ in r],
            "keypoints": r[0][2],
        }))  # fmt: skip
    print(json.dumps({"load_end": os.getloadavg()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
