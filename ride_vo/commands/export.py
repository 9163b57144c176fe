"""``ride-vo export``: a RIDE checkpoint (or random weights) to ONNX + JSON sidecar."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HELP = "export a RIDE checkpoint to ONNX (+ JSON sidecar) for torch-free inference"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", nargs="?", help="checkpoint .pt written by training")
    p.add_argument(
        "-o",
        "--output",
        help="output .onnx path (default <config>.onnx where the extractors load from: $RIDE_VO_MODEL_DIR, else the package's ride_vo/models/)",
    )
    p.add_argument(
        "--random",
        metavar="CONFIG",
        help="export random weights of CONFIG instead of a checkpoint (tests, benchmarks)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --random (default 0)")
    p.add_argument(
        "--layout",
        choices=["raw", "dense"],
        default="raw",
        help="graph outputs: raw = score + unaligned fields, aligned in numpy at the keypoints "
        "(default, fastest); dense = score + orientation + aligned descriptors per pixel",
    )
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17, default 17)")
    p.add_argument("--mean", type=float, default=0.0, help="input mean after /255 (default 0)")
    p.add_argument("--std", type=float, default=1.0, help="input std after /255 (default 1)")
    p.add_argument(
        "--int8",
        metavar="IMAGES",
        default=None,
        help="also write a statically quantised int8 model (onnxruntime QDQ: uint8 "
        "activations, int8 per-channel weights, the heads' last convs in float) beside the "
        "fp32 one as <name>.int8.onnx, calibrated on frames of IMAGES (a folder of images, "
        "or a sequence folder: its left/). A CHECKPOINT ending in .onnx is quantised as is",
    )
    p.add_argument(
        "--calibration-frames",
        default="1-100",
        help="int8 calibration frames: FIRST-LAST (1-based, in file-name order) of IMAGES "
        "(default 1-100; never calibrate on evaluation frames)",
    )
    p.add_argument(
        "--calibration-count",
        type=int,
        default=8,
        help="calibration frames, spread evenly over --calibration-frames (default 8)",
    )
    p.add_argument(
        "--calibration-method",
        choices=["minmax", "percentile", "entropy"],
        default="minmax",
        help="int8 activation ranges: minmax (default), percentile (99.999th) or entropy",
    )
    p.add_argument(
        "--calibration-size",
        type=int,
        default=320,
        help="longest side (px) the calibration frames are resized to, as the extractor "
        "will see them (default 320, the tracker's CPU input size; 0: native)",
    )
    p.add_argument(
        "--no-sparse-head",
        dest="sparse_head",
        action="store_false",
        help="do not write the trunk/head split (<name>.trunk.onnx + <name>.head.onnx) that "
        "lets the extractor run the descriptor head at the kept keypoints only (same "
        "outputs, ~10 %% less CPU for ride-t). A CHECKPOINT ending in .onnx is split as is "
        "unless this is given",
    )
    p.add_argument(
        "--info",
        action="store_true",
        help="print parameter counts and MACs of every configuration and exit",
    )


def main(args: argparse.Namespace) -> int:
    from ride_vo.errors import InputError

    if args.info:
        from ride_vo.ride.network import describe_configs, format_config_table

        print(format_config_table(describe_configs()))
        return 0
    if (args.checkpoint is None) == (args.random is None):
        raise InputError("export: give either a CHECKPOINT or --random CONFIG")
    if args.checkpoint is not None and str(args.checkpoint).endswith(".onnx"):
        if args.int8 is None and not args.sparse_head:
            raise InputError(
                "export: an .onnx input is only for --int8 (quantising it) or splitting it"
            )
        src = Path(args.checkpoint)
        if not src.is_file():
            raise InputError(f"export: {src}: no such file")
        if args.sparse_head and args.output is None:
            split_model(src)
        if args.int8 is not None:
            out = quantize_model(src, args, Path(args.output) if args.output else None)
            print(f"wrote {out} and {out.with_suffix('.json')}")
        return 0
    if args.opset < 17:
        raise InputError(f"export: --opset {args.opset} is too old (need >= 17)")
    from ride_vo.features import default_model_path
    from ride_vo.ride import export as ex
    from ride_vo.ride.network import get_config

    if args.random is not None:
        try:
            cfg = get_config(args.random)
        except ValueError as exc:
            raise InputError(f"export: --random: {exc}") from None
        out = Path(args.output) if args.output else default_model_path(cfg.name)
        ex.export_random(
            cfg,
            out,
            seed=args.seed,
            layout=args.layout,
            opset=args.opset,
            mean=args.mean,
            std=args.std,
            sparse_head=args.sparse_head,
        )
    else:
        model = ex.load_checkpoint(args.checkpoint)
        out = Path(args.output) if args.output else default_model_path(model.config.name)
        info = {"checkpoint": str(args.checkpoint)}
        ex.export_onnx(
            model,
            out,
            layout=args.layout,
            opset=args.opset,
            mean=args.mean,
            std=args.std,
            training=info,
            sparse_head=args.sparse_head,
        )
    print(f"wrote {out} and {ex.sidecar_path(out)}")
    if args.int8 is not None:
        q = quantize_model(out, args, None)
        print(f"wrote {q} and {q.with_suffix('.json')}")
    return 0


def split_model(src: Path) -> bool:
    """Write the trunk/head split of the raw-layout ONNX ``src`` (see
    :mod:`ride_vo.ride.onnx_split`); False (and a note) where it cannot be split."""
    import json

    from ride_vo.ride.onnx_split import head_path, split_descriptor_head, trunk_path

    t = trunk_path(src)
    for stale in (t, t.with_suffix(".json"), head_path(src)):
        stale.unlink(missing_ok=True)
    try:
        meta = json.loads(src.with_suffix(".json").read_text())
        if meta.get("precision") == "int8":
            raise ValueError("a quantised graph is split by quantising its fp32 trunk")
        t, h = split_descriptor_head(src)
    except (ValueError, OSError) as exc:
        print(f"note: {src} not split into trunk + head ({exc})")
        return False
    print(f"wrote {t}, {t.with_suffix('.json')} and {h}")
    return True


def int8_path(fp32_path: Path) -> Path:
    """``x.onnx`` -> ``x.int8.onnx`` (sidecar ``x.int8.json``)."""
    return fp32_path.with_name(fp32_path.stem + ".int8.onnx")


def calibration_images(folder: Path, frames: str, count: int) -> list[Path]:
    """``count`` image files spread evenly over 1-based frames FIRST-LAST of ``folder``
    (or of its ``left/``), in file-name order."""
    from ride_vo.errors import InputError

    d = folder / "left" if (folder / "left").is_dir() else folder
    if not d.is_dir():
        raise InputError(f"export --int8: {folder}: not a folder of images")
    files = sorted(
        p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif")
    )
    try:
        a, b = (int(v) for v in frames.split("-"))
    except ValueError:
        raise InputError(
            f"export --calibration-frames {frames!r}: expected FIRST-LAST (1-based)"
        ) from None
    if not 1 <= a <= b <= len(files):
        raise InputError(
            f"export --calibration-frames {frames}: {d} has frames 1-{len(files)} only"
        )
    if count < 1:
        raise InputError("export --calibration-count must be at least 1")
    idx = sorted({int(round(v)) for v in np.linspace(a - 1, b - 1, min(count, b - a + 1))})
    return [files[i] for i in idx]


def quantize_model(fp32: Path, args: argparse.Namespace, out: Path | None) -> Path:
    """Static int8 (QDQ) copy of the fp32 ONNX ``fp32``, calibrated on the user's frames
    as the extractor preprocesses them; records the calibration in the sidecar."""
    import json

    import cv2

    from ride_vo.benchmarks.extract import quantize_int8
    from ride_vo.errors import InputError
    from ride_vo.features.ride import RideExtractor

    paths = calibration_images(Path(args.int8), args.calibration_frames, args.calibration_count)
    size = args.calibration_size or None
    ex = RideExtractor(fp32, input_size=size, providers=["CPUExecutionProvider"])
    calib = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"export --int8: {p}: cannot read the image")
        calib.append(ex.preprocess(img)[0])
    out = out or int8_path(fp32)
    method = getattr(args, "calibration_method", "minmax")
    quantize_int8(fp32, out, calib, method=method)
    frames = {
        "images": str(args.int8),
        "frames": args.calibration_frames,
        "files": [p.name for p in paths],
        "longest_side": size,
    }
    from ride_vo.ride.onnx_split import file_sha256

    frames["source_sha256"] = file_sha256(fp32)  # the extractor refuses a stale int8 copy
    _mark_int8(out.with_suffix(".json"), frames)
    # the fp32 graph's trunk/head split, if current: quantise its trunk too (the head, a
    # 1x1-output conv run at the kept keypoints, stays float)
    from ride_vo.features.ride import sparse_head_split
    from ride_vo.ride.onnx_split import trunk_path

    t = trunk_path(out)
    for stale in (t, t.with_suffix(".json")):
        stale.unlink(missing_ok=True)
    fp32_trunk = sparse_head_split(fp32) if getattr(args, "sparse_head", True) else None
    if fp32_trunk is not None:
        quantize_int8(fp32_trunk, t, calib, method=method)
        tmeta = json.loads(fp32_trunk.with_suffix(".json").read_text())
        head = fp32_trunk.with_name(tmeta["head_model"])
        if head.parent.resolve() != out.parent.resolve():
            import shutil

            shutil.copy(head, out.parent / head.name)
        tmeta["quantization"] = json.loads(t.with_suffix(".json").read_text())["quantization"]
        tmeta["split_from"] = out.name
        tmeta["split_from_sha256"] = file_sha256(out)
        t.with_suffix(".json").write_text(json.dumps(tmeta, indent=2) + "\n")
        _mark_int8(t.with_suffix(".json"), frames)
    return out


def _mark_int8(side: Path, frames: dict) -> None:
    import json

    if side.is_file():
        meta = json.loads(side.read_text())
        meta["precision"] = "int8"
        meta.setdefault("quantization", {})["calibration_frames"] = frames
        side.write_text(json.dumps(meta, indent=2) + "\n")
