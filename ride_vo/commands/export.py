"""``ride-vo export``: a RIDE checkpoint (or random weights) to ONNX + JSON sidecar."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ride_vo.ride.onnx_split import SPLIT, model_files

HELP = "export a RIDE checkpoint to ONNX (+ JSON sidecar) for torch-free inference"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", nargs="?", help="checkpoint .pt written by training")
    p.add_argument(
        "-o",
        "--output",
        help="output path, ending in .onnx (default <config>.onnx where the extractors load "
        "from: $RIDE_VO_MODEL_DIR, else the package's ride_vo/models/); with an .onnx "
        "CHECKPOINT the path of its --int8 copy (its split is written beside it). Its "
        "sidecar, split and int8 copy are named from its stem (<stem>.json, "
        "<stem>.trunk.onnx, <stem>.head.onnx, <stem>.int8.onnx ...)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing model at the output (and remove its int8 copy, which "
        "would be stale); without it such an export is refused. The files replaced or "
        "removed are listed",
    )
    p.add_argument(
        "--random",
        metavar="CONFIG",
        help="export random weights of CONFIG instead of a checkpoint (tests, benchmarks)",
    )
    p.add_argument("--seed", type=int, help="seed for --random (default 0)")
    p.add_argument(
        "--layout",
        choices=["raw", "dense"],
        help="graph outputs: raw = score + unaligned fields, aligned in numpy at the keypoints "
        "(default, fastest); dense = score + orientation + aligned descriptors per pixel",
    )
    p.add_argument(
        "--opset",
        type=int,
        help="ONNX opset (default 17): from 17 up to the highest that the installed "
        "torch's (TorchScript) exporter supports",
    )
    p.add_argument("--mean", type=float, help="input mean after /255 (default 0)")
    p.add_argument("--std", type=float, help="input std after /255, > 0 (default 1)")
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
        help="int8 calibration frames: FIRST-LAST (1-based, in file-name order) of IMAGES "
        "(default 1-100); evaluation frames (those `ride-vo train` refuses, e.g. 101-191 of "
        "scared_d9_640) are refused",
    )
    p.add_argument(
        "--calibration-count",
        type=int,
        help="calibration frames, spread evenly over --calibration-frames (default 8, or "
        "all of them where there are fewer; more than there are is refused)",
    )
    p.add_argument(
        "--calibration-method",
        choices=["minmax", "percentile", "entropy"],
        help="int8 activation ranges: minmax (default), percentile (99.999th) or entropy",
    )
    p.add_argument(
        "--calibration-size",
        type=int,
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


MIN_OPSET = 17


def max_opset() -> int | None:
    """The highest opset of torch's TorchScript ONNX exporter (the one ``export_onnx``
    uses), or None where this torch does not say."""
    try:
        from torch.onnx import _constants
    except ImportError:
        return None
    value = getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", None)
    return int(value) if value is not None else None


#: options that act only with --int8, and their defaults (None in args: not given)
INT8_DEFAULTS = {
    "calibration_frames": "1-100",
    "calibration_count": 8,
    "calibration_method": "minmax",
    "calibration_size": 320,
}
#: options of the exported graph (no effect on an .onnx input), and their defaults
GRAPH_DEFAULTS = {"layout": "raw", "opset": MIN_OPSET, "mean": 0.0, "std": 1.0}


def check_arguments(args: argparse.Namespace, onnx_input: bool = False) -> None:
    """Every option of ``args`` has an effect here (InputError naming one that has none)
    and is in range, with --int8 its calibration options too, before anything is read
    or written; options not given get their defaults."""
    import math

    from ride_vo.errors import InputError

    def given(names) -> list[str]:
        return ["--" + n.replace("_", "-") for n in names if getattr(args, n, None) is not None]

    if args.int8 is None and given(INT8_DEFAULTS):
        raise InputError(
            f"export: {given(INT8_DEFAULTS)[0]} applies to --int8 only (the int8 copy's "
            "calibration): add --int8 IMAGES or drop it"
        )
    if onnx_input and given(GRAPH_DEFAULTS):
        raise InputError(
            f"export: {given(GRAPH_DEFAULTS)[0]} has no effect on an .onnx input (its graph "
            "is split or quantised as it is): drop it"
        )
    if args.seed is not None and args.random is None:
        raise InputError("export: --seed applies to --random only: drop it")
    count_given = args.calibration_count is not None
    for name, value in {**INT8_DEFAULTS, **GRAPH_DEFAULTS, "seed": 0}.items():
        if getattr(args, name, None) is None:
            setattr(args, name, value)
    if not math.isfinite(args.mean):
        raise InputError(f"export: --mean {args.mean:g}: must be a finite number")
    if not (math.isfinite(args.std) and args.std > 0):
        raise InputError(
            f"export: --std {args.std:g}: must be a positive finite number (the input is "
            "divided by it)"
        )
    if args.int8 is None:
        return
    if args.calibration_count < 1:
        raise InputError(
            f"export: --calibration-count {args.calibration_count}: must be at least 1"
        )
    if args.calibration_size < 0:
        raise InputError(
            f"export: --calibration-size {args.calibration_size}: must be 0 (native) or a "
            "longest side in px"
        )
    first, last = frames_range(args.calibration_frames)
    if count_given and args.calibration_count > last - first + 1:
        raise InputError(
            f"export: --calibration-count {args.calibration_count}: --calibration-frames "
            f"{args.calibration_frames} holds {last - first + 1} frames only: give at most "
            "that many, or a wider range"
        )


def check_output(path: Path) -> Path:
    """``path`` as an output model: a ``<stem>.onnx`` name that is not another model's
    split file, not a folder (its companions are named from the stem: :func:`model_files`)."""
    from ride_vo.errors import InputError

    if path.suffix != ".onnx":
        raise InputError(
            f"export: -o {path}: the output must end in .onnx (its sidecar, split and int8 "
            "copy are written beside it as <stem>.json, <stem>.trunk.onnx, ...)"
        )
    if path.name.endswith((".trunk.onnx", ".head.onnx")):
        raise InputError(
            f"export: -o {path}: names a trunk/head split file of the model "
            f"{path.name.rsplit('.', 2)[0]}.onnx; choose another name"
        )
    if path.is_dir():
        raise InputError(f"export: -o {path}: is a folder; give the .onnx file to write")
    return path


def _names(paths: list[Path]) -> str:
    folders = {p.parent for p in paths}
    if len(folders) == 1:
        return f"{', '.join(p.name for p in paths)} in {folders.pop()}"
    return ", ".join(str(p) for p in paths)


def check_replacing(guarded: list[Path], overwrite: bool) -> None:
    """InputError naming the existing files of ``guarded`` (another model's, which the
    export would replace or remove) unless ``overwrite``."""
    from ride_vo.errors import InputError

    existing = [p for p in guarded if p.exists()]
    if existing and not overwrite:
        raise InputError(
            f"export: would replace or remove the existing {_names(existing)}: add "
            "--overwrite to replace that model, or give -o another path"
        )


def report_replaced(existing: list[Path]) -> None:
    """One line naming which of the files that existed before the export it replaced and
    which it removed."""
    replaced = [p for p in existing if p.exists()]
    removed = [p for p in existing if not p.exists()]
    parts = [
        f"{verb} {_names(ps)}" for verb, ps in (("replaced", replaced), ("removed", removed)) if ps
    ]
    if parts:
        print("; ".join(parts))


def frames_range(frames: str) -> tuple[int, int]:
    """``FIRST-LAST`` (1-based, inclusive) -> (FIRST, LAST); InputError otherwise."""
    from ride_vo.errors import InputError

    try:
        a, b = (int(v) for v in frames.split("-"))
    except ValueError:
        raise InputError(
            f"export --calibration-frames {frames!r}: expected FIRST-LAST (1-based)"
        ) from None
    if not 1 <= a <= b:
        raise InputError(
            f"export --calibration-frames {frames}: expected FIRST-LAST with 1 <= FIRST <= LAST"
        )
    return a, b


def read_calibration_frames(args: argparse.Namespace) -> list[tuple[Path, np.ndarray]]:
    """The --int8 calibration frames (path, grayscale uint8), all read: every problem with
    them is an InputError before any model file is written."""
    import cv2

    from ride_vo.errors import InputError

    out = []
    for p in calibration_images(Path(args.int8), args.calibration_frames, args.calibration_count):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"export --int8: {p}: cannot read the image")
        out.append((p, img))
    return out


def check_calibration_size(
    frames: list[tuple[Path, np.ndarray]], size: int, border: int, name: str
) -> None:
    """InputError when a calibration frame at --calibration-size ``size`` (0: native) is
    too small for the network's ``border``, as the extractor would refuse it."""
    from ride_vo.errors import InputError
    from ride_vo.features.ride import net_input_size

    for p, img in frames:
        h, w = img.shape[:2]
        nw, nh = net_input_size((w, h), size or None)
        if nw <= 2 * border or nh <= 2 * border:
            raise InputError(
                f"export --calibration-size {size}: {p} ({w}x{h}) becomes {nw}x{nh}, too "
                f"small for {name} (needs more than {2 * border} px per side)"
            )


def main(args: argparse.Namespace) -> int:
    from ride_vo.errors import InputError

    if args.info:
        from ride_vo.ride.network import describe_configs, format_config_table

        print(format_config_table(describe_configs()))
        return 0
    if (args.checkpoint is None) == (args.random is None):
        raise InputError("export: give either a CHECKPOINT or --random CONFIG")
    onnx_input = args.checkpoint is not None and str(args.checkpoint).endswith(".onnx")
    check_arguments(args, onnx_input)
    if onnx_input:
        if args.int8 is None and not args.sparse_head:
            raise InputError(
                "export: an .onnx input is only for --int8 (quantising it) or splitting it"
            )
        src = Path(args.checkpoint)
        if src.is_dir():
            raise InputError(f"export: {src}: is a folder; expected an exported .onnx model")
        if not src.is_file():
            raise InputError(f"export: {src}: no such file")
        if args.int8 is None and args.output is not None:
            raise InputError(
                f"export: -o {args.output}: without --int8 an .onnx input is split as is, "
                f"beside itself ({src.stem}.trunk.onnx, {src.stem}.head.onnx, where the "
                "extractor looks for them); -o names only the int8 copy: drop -o"
            )
        if args.output is not None and Path(args.output).resolve() == src.resolve():
            raise InputError(
                f"export: -o {args.output}: is the input model itself; the int8 copy needs "
                "another path (default: <name>.int8.onnx beside it)"
            )
    elif args.opset < MIN_OPSET:
        raise InputError(f"export: --opset {args.opset} is too old (need >= {MIN_OPSET})")
    else:
        high = max_opset()
        if high is not None and args.opset > high:
            raise InputError(
                f"export: --opset {args.opset}: the installed torch exports opsets "
                f"{MIN_OPSET}-{high} only"
            )
    if args.output is not None:
        check_output(Path(args.output))
    # every --int8 argument and calibration frame before anything is written: a bad one
    # must not leave the fp32 model (by default the package's own) overwritten
    frames = read_calibration_frames(args) if args.int8 is not None else None
    if onnx_input:
        # the frames as the extractor of this model sees them (refuses too small ones)
        inputs = calibration_inputs(src, args, frames) if frames is not None else None
        split = args.sparse_head and args.output is None
        touched = [model_files(src)[r] for r in SPLIT] if split else []  # its own, derived
        if frames is not None:
            q = Path(args.output) if args.output else int8_path(src)
            guarded = [model_files(q)[r] for r in ("model", "sidecar", "trunk", "trunk_sidecar")]
            head = model_files(src)["head"]
            copy = q.parent / head.name
            if args.sparse_head and copy.resolve() != head.resolve():
                if not (copy.is_file() and head.is_file() and same_bytes(copy, head)):
                    guarded.append(copy)
            check_replacing(guarded, args.overwrite)
            touched += guarded
        existing = [p for p in touched if p.exists()]
        if split:
            split_model(src)
        if frames is not None:
            out = quantize_model(src, args, q, frames, inputs)
            print(f"wrote {out} and {out.with_suffix('.json')} ({calibrated(args, frames)})")
        report_replaced(existing)
        return 0
    from ride_vo.features import default_model_path
    from ride_vo.ride import export as ex
    from ride_vo.ride.network import get_config

    if args.random is not None:
        try:
            cfg = get_config(args.random)
        except ValueError as exc:
            raise InputError(f"export: --random: {exc}") from None
        model = None
    else:
        model = ex.load_checkpoint(args.checkpoint)
        cfg = model.config
    if frames is not None:
        check_calibration_size(frames, args.calibration_size, cfg.border, cfg.name)
    out = Path(args.output) if args.output else default_model_path(cfg.name)
    # what the export writes or removes of a model already there: all its files (its
    # split only where a new one is written)
    new_split = args.sparse_head and args.layout == "raw"
    touched = [p for r, p in model_files(out).items() if new_split or r not in SPLIT]
    check_replacing(touched, args.overwrite)
    existing = [p for p in touched if p.exists()]
    graph = {"layout": args.layout, "opset": args.opset, "mean": args.mean, "std": args.std}
    if model is None:
        ex.export_random(cfg, out, seed=args.seed, sparse_head=args.sparse_head, **graph)
    else:
        info = {"checkpoint": str(args.checkpoint)}
        ex.export_onnx(model, out, training=info, sparse_head=args.sparse_head, **graph)
    print(f"wrote {out} and {ex.sidecar_path(out)}")
    if args.int8 is not None:
        q = quantize_model(out, args, None, frames)
        print(f"wrote {q} and {q.with_suffix('.json')} ({calibrated(args, frames)})")
    report_replaced(existing)
    return 0


def same_bytes(a: Path, b: Path) -> bool:
    return a.read_bytes() == b.read_bytes()


def calibrated(args: argparse.Namespace, frames: list) -> str:
    """How many frames the int8 copy was calibrated on, for the line that says it is written."""
    return (
        f"calibrated on {len(frames)} frames of {args.int8}, spread over {args.calibration_frames}"
    )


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
    return model_files(fp32_path)["int8"]


CALIBRATION_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif")


def calibration_images(folder: Path, frames: str, count: int) -> list[Path]:
    """``count`` image files spread evenly over 1-based frames FIRST-LAST of ``folder``
    (or of its ``left/``), in file-name order."""
    from ride_vo.errors import InputError

    d = folder / "left" if (folder / "left").is_dir() else folder
    if not d.is_dir():
        raise InputError(f"export --int8: {folder}: not a folder of images")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in CALIBRATION_EXTS)
    if not files:
        raise InputError(
            f"export --int8: {d}: no images ({', '.join(CALIBRATION_EXTS)}) to calibrate on"
        )
    a, b = frames_range(frames)
    if b > len(files):
        raise InputError(
            f"export --calibration-frames {frames}: {d} has frames 1-{len(files)} only"
        )
    check_not_evaluation_frames(files, a, b, frames)
    if count < 1:
        raise InputError("export --calibration-count must be at least 1")
    idx = sorted({int(round(v)) for v in np.linspace(a - 1, b - 1, min(count, b - a + 1))})
    return [files[i] for i in idx]


def check_not_evaluation_frames(files: list[Path], a: int, b: int, frames: str) -> None:
    """InputError when frames ``a``-``b`` (1-based) of ``files`` include evaluation data:
    the rule of the training loader (:func:`ride_vo.ride.train.data.check_not_evaluation`,
    e.g. frames 101-191 of scared_d9_640), with each file's number as training reads it
    (the last number in its name, else its position)."""
    from ride_vo.errors import InputError
    from ride_vo.ride.train.data import check_not_evaluation, frame_number

    numbers = [frame_number(p) for p in files]
    if None in numbers:
        numbers = list(range(1, len(files) + 1))

    def evaluation(k: int) -> bool:  # k: 1-based position
        try:
            check_not_evaluation(files[k - 1], numbers[k - 1])
        except InputError:
            return True
        return False

    bad = [k for k in range(a, b + 1) if evaluation(k)]
    if not bad:
        return
    first = next(k for k in range(1, len(files) + 1) if evaluation(k))
    safe = f": use frames within 1-{first - 1}" if first > 1 else ""
    raise InputError(
        f"export --calibration-frames {frames}: frames {bad[0]}-{bad[-1]} of {files[0].parent} "
        f"are evaluation data, which `ride-vo train` refuses too; never calibrate on them{safe}"
    )


def calibration_inputs(
    fp32: Path, args: argparse.Namespace, frames: list[tuple[Path, np.ndarray]]
) -> list[np.ndarray]:
    """The calibration frames as the extractor of ``fp32`` feeds them to the network."""
    from ride_vo.features.ride import RideExtractor

    size = args.calibration_size or None
    ex = RideExtractor(fp32, input_size=size, providers=["CPUExecutionProvider"])
    check_calibration_size(frames, args.calibration_size, ex.border, ex.name)
    return [ex.preprocess(img)[0] for _, img in frames]


def quantize_model(
    fp32: Path,
    args: argparse.Namespace,
    out: Path | None,
    frames: list[tuple[Path, np.ndarray]],
    inputs: list[np.ndarray] | None = None,
) -> Path:
    """Static int8 (QDQ) copy of the fp32 ONNX ``fp32``, calibrated on the user's frames
    (``frames`` from ``read_calibration_frames``; ``inputs`` their ``calibration_inputs``,
    else computed here) as the extractor preprocesses them; records the calibration in
    the sidecar."""
    import json

    from ride_vo.benchmarks.extract import quantize_int8

    paths = [p for p, _ in frames]
    size = args.calibration_size or None
    calib = inputs if inputs is not None else calibration_inputs(fp32, args, frames)
    out = out or int8_path(fp32)
    method = getattr(args, "calibration_method", "minmax")
    quantize_int8(fp32, out, calib, method=method)
    record = {
        "images": str(args.int8),
        "frames": args.calibration_frames,
        "files": [p.name for p in paths],
        "longest_side": size,
    }
    from ride_vo.ride.onnx_split import file_sha256

    record["source_sha256"] = file_sha256(fp32)  # the extractor refuses a stale int8 copy
    _mark_int8(out.with_suffix(".json"), record)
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
        _mark_int8(t.with_suffix(".json"), record)
    return out


def _mark_int8(side: Path, frames: dict) -> None:
    import json

    if side.is_file():
        meta = json.loads(side.read_text())
        meta["precision"] = "int8"
        meta.setdefault("quantization", {})["calibration_frames"] = frames
        side.write_text(json.dumps(meta, indent=2) + "\n")
