"""``ride-vo bench extract``: how fast RIDE extracts features on this machine.

Per configuration and input size: median ms per image for torch eager (the exported plain
network), onnxruntime fp32 (network only, both output layouts, and the whole
``RideExtractor`` call), onnxruntime int8 (static QDQ quantization calibrated on real
frames); achieved GFLOP/s = 2 * MACs / time against the peak of a large float32 matrix
product measured in the same run; OpenCV SIFT and ORB on the same images. The int8 cost in
descriptor quality is the mean matching accuracy (MMA, MNN matching, 3 px) on rotated
copies of real frames, fp32 minus int8.

Random weights are used where no trained ``<config>.onnx`` exists in ``--model-dir``
(default ``ride_vo.features.model_dir()``); speed does not depend on the weights, and the
MMA of random weights means little and is labelled so.
Needs torch + e2cnn + onnx (export, torch timing) and onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ride_vo.benchmarks import at_least_1

HELP = "feature extraction speed (torch, onnxruntime fp32/int8, SIFT, ORB) and int8 MMA cost"

REPO = Path(__file__).resolve().parents[2]


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        size = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected WxH, e.g. 640x512") from None
    if min(size) < 16:
        raise argparse.ArgumentTypeError(f"size {s!r}: width and height must be >= 16 px")
    return size


def _sizes(text: str) -> list[tuple[int, int]]:
    """``--sizes``: a comma list of WxH."""
    sizes = [_size(s.strip()) for s in text.split(",") if s.strip()]
    if not sizes:
        raise argparse.ArgumentTypeError("expected a comma list of WxH, e.g. 640x512,320x256")
    return sizes


def _numbers(kind: type):
    def parse(text: str) -> list:
        try:
            vals = [kind(s) for s in text.split(",") if s.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected a comma list of {kind.__name__}s"
            ) from None
        if not vals or not all(np.isfinite(vals)):
            raise argparse.ArgumentTypeError(f"{text!r}: expected finite {kind.__name__}s")
        return vals

    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--list", action="store_true", help="print each configuration's params and MACs, exit"
    )
    p.add_argument("--configs", default="ride-t,ride", help="comma list (default ride-t,ride)")
    p.add_argument(
        "--sizes", type=_sizes, default="640x512,320x256", help="comma list of WxH input sizes"
    )
    p.add_argument(
        "--reps", type=at_least_1, default=3, help="timed repetitions after 1 warm-up (default 3)"
    )
    p.add_argument(
        "--threads",
        type=at_least_1,
        default=None,
        help="threads for torch/onnxruntime (default: all cores)",
    )
    p.add_argument(
        "--frames",
        type=Path,
        default=None,
        help="folder of real frames (default ../shared/data/scared_d9_640/left)",
    )
    p.add_argument(
        "--calib-frames",
        type=at_least_1,
        default=8,
        help="int8 calibration frames, spread over frames 1-100 (default 8)",
    )
    p.add_argument(
        "--calib-size", type=_size, default=(320, 256), help="calibration WxH (default 320x256)"
    )
    p.add_argument(
        "--mma-frames",
        type=_numbers(int),
        default="120,150,180",
        help="frame numbers for the rotated-pair MMA",
    )
    p.add_argument(
        "--mma-angles",
        type=_numbers(float),
        default="45,90,135,180",
        help="rotation angles in degrees",
    )
    p.add_argument(
        "--mma-size", type=_size, default=(320, 256), help="MMA image WxH (default 320x256)"
    )
    p.add_argument(
        "--mma-keypoints", type=at_least_1, default=2000, help="top-k for the MMA (default 2000)"
    )
    p.add_argument(
        "--model-dir",
        type=Path,
        default=None,
        help="trained <config>.onnx here are used when present (default: where the "
        "extractors load from, ride_vo.features.model_dir())",
    )
    p.add_argument("--no-torch", action="store_true", help="skip torch eager timing")
    p.add_argument("--no-int8", action="store_true", help="skip int8 quantization")
    p.add_argument(
        "--extras-configs",
        default=None,
        help="configs also timed with the dense-output layout and the whole RideExtractor call "
        "(comma list of --configs, 'all' or 'none'; default ride-t when it is among --configs)",
    )
    p.add_argument("--no-classical", action="store_true", help="skip SIFT/ORB")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("runs/bench_extract.json"),
        help="JSON output (default runs/bench_extract.json; docs/benchmarks/extract.json is "
        "written only when named, so a trial run cannot overwrite it)",
    )
    p.add_argument(
        "--markdown", type=Path, default=None, help="also write the table as Markdown here"
    )


# ---- measurement helpers -----------------------------------------------------------------


def time_call(fn: Callable[[], Any], reps: int, warmup: int = 1) -> list[float]:
    """Wall-clock seconds of ``reps`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def matmul_peak_gflops(
    n: int = 2048, reps: int = 3, threads: int | None = None
) -> dict[str, float]:
    """Best GFLOP/s (2 n^3 per product) of an n x n float32 matrix product, numpy and torch."""
    rng = np.random.default_rng(0)
    a = rng.random((n, n), dtype=np.float32)
    b = rng.random((n, n), dtype=np.float32)
    flops = 2.0 * n**3
    res = {"n": n, "numpy": flops / min(time_call(lambda: a @ b, reps)) / 1e9}
    try:
        import torch

        if threads:
            torch.set_num_threads(threads)
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        with torch.inference_mode():
            res["torch"] = flops / min(time_call(lambda: ta @ tb, reps)) / 1e9
    except ImportError:
        pass
    res["peak"] = max(v for k, v in res.items() if k in ("numpy", "torch"))
    return res


def read_frame(folder: Path, number: int) -> np.ndarray:
    import cv2

    from ride_vo.errors import InputError

    path = folder / f"frame_{number:05d}.jpg"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"frame {path}: cannot read")
    return img


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def output_conv_nodes(model_path: Path) -> list[str]:
    """Names of the Conv nodes that are not followed by a ReLU: the heads' final 1x1 convs."""
    import onnx

    g = onnx.load(str(model_path)).graph
    consumers: dict[str, list[str]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n.op_type)
    return [
        n.name
        for n in g.node
        if n.op_type == "Conv" and "Relu" not in consumers.get(n.output[0], [])
    ]


def first_conv_nodes(model_path: Path) -> list[str]:
    """Names of the Conv nodes that read the graph input ``image`` (the first layer)."""
    import onnx

    g = onnx.load(str(model_path)).graph
    return [n.name for n in g.node if n.op_type == "Conv" and n.input[0] == "image"]


CALIBRATION_METHODS = ("minmax", "percentile", "entropy")


def quantize_int8(
    fp32_path: Path,
    out_path: Path,
    calib: list[np.ndarray],
    fp32_heads: bool = True,
    fp32_first: bool = True,
    method: str = "minmax",
) -> Path:
    """Static QDQ quantization (uint8 activations, int8 per-channel weights) of an
    exported RIDE graph. ``calib``: network inputs [1,1,H,W] float32.

    Only the convolutions and their ReLUs are quantised: the score tail (group max,
    sigmoid) stays float, so that the score map has no 8-bit plateaus (quantised, it let
    NMS keep ~27 % more keypoints than fp32 on SCARED frames at 320 px, ties on a plateau
    all surviving). fp32_heads: keep the heads' final 1x1 convs (< 1 % of the MACs) in
    float, so that the score logits and descriptor fields are not rounded to 8 bits.
    fp32_first: keep the first conv (1 input channel, 0.1 % of the MACs; slower in int8
    than in float) in float, on the unrounded image. method: calibration, one of
    :data:`CALIBRATION_METHODS` (percentile: the 99.999th percentile of |x|).
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    methods = {
        "minmax": CalibrationMethod.MinMax,
        "percentile": CalibrationMethod.Percentile,
        "entropy": CalibrationMethod.Entropy,
    }
    if method not in methods:
        raise ValueError(f"calibration method {method!r}: choose from {CALIBRATION_METHODS}")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(calib)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"image": x}

    src = fp32_path
    try:
        from onnxruntime.quantization.shape_inference import quant_pre_process

        pre = out_path.with_name(out_path.stem + "_pre.onnx")
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        src = pre
    except Exception:  # noqa: BLE001 - pre-processing is an optimisation only
        src = fp32_path
    exclude = output_conv_nodes(Path(src)) if fp32_heads else []
    if fp32_first:
        exclude += first_conv_nodes(Path(src))
    quantize_static(
        str(src),
        str(out_path),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
        op_types_to_quantize=["Conv", "Relu"],
        calibrate_method=methods[method],
        nodes_to_exclude=exclude,
        extra_options={"CalibPercentile": 99.999} if method == "percentile" else {},
    )
    if src != fp32_path:
        Path(src).unlink(missing_ok=True)
    side = fp32_path.with_suffix(".json")
    if side.is_file():
        meta = json.loads(side.read_text())
        meta["quantization"] = {
            "format": "QDQ",
            "activations": "uint8",
            "weights": "int8 per-channel",
            "calibration": f"{len(calib)} frames, {method}",
            "quantised_ops": ["Conv", "Relu"],
            "float_head_outputs": fp32_heads,
            "float_first_conv": fp32_first,
        }
        out_path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_path


def rotated_pair_mma(
    extract: Callable[[np.ndarray], Any],
    images: list[np.ndarray],
    angles: list[float],
    eps: float = 3.0,
) -> dict[str, float]:
    """MMA at ``eps`` px over (image, image rotated by angle about its centre) pairs.

    Rotation with cv2.warpAffine (bilinear, same canvas; positive = counter-clockwise as
    displayed); keypoints are kept only where covisible; MNN matching on descriptors; a
    match is correct when the rotation maps the source keypoint within eps px of its match.
    Per-pair fraction (0 without matches), averaged over pairs; also per angle.
    """
    import cv2

    from ride_vo.matching import match

    def inside(p, w, h):
        return (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)

    per_angle: dict[float, list[float]] = {a: [] for a in angles}
    for img in images:
        h, w = img.shape[:2]
        f0 = extract(img)
        for a in angles:
            M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), a, 1.0)
            Mi = cv2.invertAffineTransform(M)
            rot = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR)
            f1 = extract(rot)

            p01 = f0.keypoints @ M[:, :2].T + M[:, 2]
            p10 = f1.keypoints @ Mi[:, :2].T + Mi[:, 2]
            a0, a1 = (
                f0.subset(np.flatnonzero(inside(p01, w, h))),
                f1.subset(np.flatnonzero(inside(p10, w, h))),
            )
            if len(a0) == 0 or len(a1) == 0:
                per_angle[a].append(0.0)
                continue
            m = match(a0, a1, "mnn")
            if len(m) == 0:
                per_angle[a].append(0.0)
                continue
            proj = a0.keypoints[m[:, 0]] @ M[:, :2].T + M[:, 2]
            err = np.linalg.norm(proj - a1.keypoints[m[:, 1]], axis=1)
            per_angle[a].append(float((err <= eps).mean()))
    allv = [v for vs in per_angle.values() for v in vs]
    out = {"mma": float(np.mean(allv)) if allv else 0.0, "eps": eps, "pairs": len(allv)}
    out.update({f"mma_{a:g}deg": float(np.mean(v)) for a, v in per_angle.items()})
    return out


def layout_tail_cost(
    config: str,
    size: tuple[int, int],
    work: Path,
    threads: int,
    keypoints: int = 10000,
    reps: int = 20,
) -> dict[str, Any]:
    """What each output layout adds after the shared network, timed in isolation (short,
    repeated operations, best of ``reps``: robust to a loaded machine, unlike the
    whole-network timings). "dense": orientation argmax + group alignment + L2
    normalisation of every map pixel in onnxruntime (the dense graph's tail); "raw": reading
    ``keypoints`` pixels' fields and aligning/normalising them in numpy (``align_sparse``)."""
    import torch

    from ride_vo.features.ride import align_sparse, make_session
    from ride_vo.ride.export import _ExportWrapper
    from ride_vo.ride.network import get_config

    cfg = get_config(config)
    G, C, b = cfg.group_order, cfg.desc_fields, cfg.border
    H, W = size[1] - 2 * b, size[0] - 2 * b
    wrapper = _ExportWrapper(torch.nn.Identity(), cfg, "dense")

    class Tail(torch.nn.Module):
        def forward(self, logits, raw):
            return wrapper.heads(logits, raw)

    logits = torch.randn(1, 1, H, W)
    raw = torch.randn(1, C, G, H, W)
    path = work / f"{config}_tail.onnx"
    with torch.no_grad():
        torch.onnx.export(
            Tail(),
            (logits, raw),
            str(path),
            input_names=["logits", "raw"],
            opset_version=17,
            dynamo=False,
            external_data=False,
        )
    sess = make_session(path, threads)
    feeds = {"logits": logits.numpy(), "raw": raw.numpy()}
    dense = min(time_call(partial(sess.run, None, feeds), reps, warmup=2))
    flat = raw.numpy()[0].reshape(C * G, H, W)
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, H, keypoints), rng.integers(0, W, keypoints)
    sparse = min(time_call(lambda: align_sparse(flat[:, rows, cols].T, G), reps, warmup=2))
    return {
        "config": config,
        "size": f"{size[0]}x{size[1]}",
        "dense_tail_ms": 1e3 * dense,
        "raw_sparse_ms": 1e3 * sparse,
        "keypoints": keypoints,
        "descriptor_dim": C * G,
    }


# ---- the benchmark ------------------------------------------------------------------------


def _model_files(cfg_name: str, model_dir: Path, work: Path) -> dict[str, Any]:
    """fp32 ONNX files (raw + dense layouts) for a configuration: the trained one in
    model_dir if its sidecar says it is not random, else random weights (seed 0)."""
    from ride_vo.ride.export import export_onnx, export_random
    from ride_vo.ride.network import random_model

    trained = model_dir / f"{cfg_name}.onnx"
    info: dict[str, Any] = {"weights": "random (seed 0, BatchNorm calibrated on noise)"}
    raw = None
    if trained.is_file() and trained.with_suffix(".json").is_file():
        meta = json.loads(trained.with_suffix(".json").read_text())
        if (
            meta.get("training", {}).get("weights") != "random"
            and meta.get("output_layout", "raw") == "raw"
        ):
            raw = trained
            info = {"weights": f"trained ({trained})", "training": meta.get("training", {})}
    if raw is None:
        raw = export_random(cfg_name, work / f"{cfg_name}.onnx")
    dense = work / f"{cfg_name}_dense.onnx"
    plain = random_model(cfg_name).export_plain()
    export_onnx(plain, dense, layout="dense")
    return {"raw": raw, "dense": dense, "plain": plain, **info}


def _extras_configs(text: str | None, configs: list[str]) -> set[str]:
    """The configurations ``--extras-configs`` names (None: ride-t, when benchmarked);
    InputError for a name that is not among ``configs``."""
    from ride_vo.errors import InputError

    if text is None:
        return {"ride-t"} & set(configs)
    names = [c.strip() for c in text.split(",") if c.strip()]
    if names in (["all"], ["none"]):
        return set(configs) if names == ["all"] else set()
    bad = [c for c in names if c not in configs]
    if bad or not names:
        raise InputError(
            f"--extras-configs {text!r}: {', '.join(bad) or '(none given)'} not among --configs "
            f"({', '.join(configs)}); name some of those, 'all' or 'none'"
        )
    return set(names)


def _finish(result: dict, peaks: list[dict]) -> dict:
    """Percent of peak (best matmul of the run so far) on every row, and the targets."""
    best = max(peaks, key=lambda p: p["peak"])
    result["peak_gflops"] = dict(best)
    result["peak_measurements"] = list(peaks)
    for row in result["rows"]:
        if "gflops" in row:
            row["pct_peak"] = 100 * row["gflops"] / best["peak"]
    result["targets"] = check_targets(result)
    return result


def run_benchmark(
    args: argparse.Namespace,
    log: Callable[[str], None] = print,
    save: Callable[[dict], None] | None = None,
) -> dict:
    """Run the benchmark (see the module docstring); ``save(partial_result)`` is called
    after every measurement so that an interrupted run keeps what it measured."""
    import cv2
    import onnxruntime as ort

    from ride_vo.errors import InputError
    from ride_vo.features.ride import RideExtractor, make_session
    from ride_vo.ride.network import count_macs

    threads = args.threads or os.cpu_count() or 1
    frames = args.frames or (REPO.parent / "shared/data/scared_d9_640/left")
    if not frames.is_dir():
        raise InputError(f"frames folder {frames}: not found (pass --frames)")
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    from ride_vo.ride.network import CONFIGS

    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        raise InputError(
            f"--configs {args.configs!r}: unknown network configuration(s) "
            f"{', '.join(unknown) or '(none given)'}; choose from {', '.join(sorted(CONFIGS))}"
        )
    extras_configs = _extras_configs(args.extras_configs, configs)
    if args.model_dir is not None and not args.model_dir.is_dir():
        raise InputError(
            f"--model-dir {args.model_dir}: not a folder (of trained <config>.onnx; leave it out "
            "for the extractors' own)"
        )
    sizes = args.sizes
    reps = args.reps
    base = read_frame(frames, 101)
    result: dict[str, Any] = {
        "command": " ".join(["ride-vo"] + sys.argv[1:]),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "threads": threads,
            "loadavg_start": os.getloadavg(),
            "onnxruntime": ort.__version__,
            "opencv": cv2.__version__,
        },
        "reps": reps,
        "rows": [],
        "int8_mma": {},
    }
    try:
        import torch

        torch.set_num_threads(threads)
        result["machine"]["torch"] = torch.__version__
    except ImportError:
        torch = None
    peaks: list[dict] = []

    def measure_peak(when: str) -> None:
        pk = matmul_peak_gflops(threads=threads)
        pk["when"] = when
        peaks.append(pk)
        log(f"float32 matmul ({when}): {pk['peak']:.1f} GFLOP/s")

    measure_peak("start")

    def add(config, size, backend, secs, macs=None, **extra):
        med = statistics.median(secs)
        row = {
            "config": config,
            "size": f"{size[0]}x{size[1]}",
            "backend": backend,
            "median_ms": 1e3 * med,
            "times_ms": [1e3 * s for s in secs],
        }
        if macs:
            row["gflops"] = 2 * macs / med / 1e9
            # the machine is shared: a peak measured right after this row, too
            local = matmul_peak_gflops(reps=2, threads=threads)["peak"]
            row["peak_local_gflops"] = local
            row["pct_peak_local"] = 100 * row["gflops"] / local
        row.update(extra)
        result["rows"].append(row)
        if save is not None:
            save(_finish(result, peaks))
        g = f" {row['gflops']:7.1f} GFLOP/s" if macs else ""
        log(f"{config:8} {row['size']:>8} {backend:24} {row['median_ms']:9.1f} ms{g}")

    calib_n = args.calib_frames
    calib_ids = np.linspace(1, 100, calib_n).round().astype(int)
    mma_ids, angles = args.mma_frames, args.mma_angles
    mma_imgs = [resize(read_frame(frames, i), args.mma_size) for i in mma_ids]

    if not args.no_classical:
        cv2.setNumThreads(threads)
        sift = cv2.SIFT_create()
        orb = cv2.ORB_create(nfeatures=10000)
        for size in sizes:
            img = resize(base, size)
            for name, det in (("sift", sift), ("orb", orb)):
                n = len(det.detectAndCompute(img, None)[0])
                add(
                    name,
                    size,
                    f"opencv {cv2.__version__}",
                    time_call(partial(det.detectAndCompute, img, None), reps),
                    keypoints=n,
                )
    from ride_vo.features import model_dir

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for cfg_name in configs:
            files = _model_files(cfg_name, args.model_dir or model_dir(), work)
            result.setdefault("weights", {})[cfg_name] = files["weights"]
            log(f"{cfg_name}: weights {files['weights']}")
            int8_path = None
            if not args.no_int8:
                t = time.perf_counter()
                calib = []
                for i in calib_ids:
                    img = resize(read_frame(frames, int(i)), args.calib_size)
                    calib.append((img.astype(np.float32) / 255.0)[None, None])
                int8_path = quantize_int8(Path(files["raw"]), work / f"{cfg_name}_int8.onnx", calib)
                log(
                    f"{cfg_name}: int8 quantized in {time.perf_counter() - t:.0f} s "
                    f"({calib_n} calibration frames at {args.calib_size[0]}x{args.calib_size[1]})"
                )
            s_raw = make_session(files["raw"], threads)
            extras = cfg_name in extras_configs
            s_dense = make_session(files["dense"], threads) if extras else None
            s_int8 = make_session(int8_path, threads) if int8_path else None
            for size in sizes:
                img = resize(base, size)
                x = (img.astype(np.float32) / 255.0)[None, None]
                macs = count_macs(cfg_name, size[1], size[0])
                add(
                    cfg_name,
                    size,
                    "onnxruntime fp32",
                    time_call(partial(s_raw.run, None, {"image": x}), reps),
                    macs,
                )
                if s_int8 is not None:
                    add(
                        cfg_name,
                        size,
                        "onnxruntime int8",
                        time_call(partial(s_int8.run, None, {"image": x}), reps),
                        macs,
                    )
                if s_dense is not None:
                    add(
                        cfg_name,
                        size,
                        "onnxruntime fp32 dense",
                        time_call(partial(s_dense.run, None, {"image": x}), reps),
                        macs,
                    )
                if extras:
                    ex = RideExtractor(files["raw"], max_keypoints=10000, threads=threads)
                    if ex.model_path == Path(files["raw"]):  # no trunk/head split
                        ex.session = s_raw
                    add(
                        cfg_name,
                        size,
                        "extract total fp32",
                        time_call(partial(ex, img), reps),
                        macs,
                        note="RideExtractor call: preprocess + network + top-10000 + alignment"
                        + (" (descriptor head at the keypoints)" if ex.head_session else ""),
                    )
                if extras and torch is not None:
                    lt = layout_tail_cost(cfg_name, size, work, threads)
                    result.setdefault("layout_tail", []).append(lt)
                    log(
                        f"{cfg_name:8} {lt['size']:>8} layout tails: dense {lt['dense_tail_ms']:.1f} ms, "
                        f"raw + numpy at {lt['keypoints']} keypoints {lt['raw_sparse_ms']:.1f} ms"
                    )
                if torch is not None and not args.no_torch:
                    xt = torch.from_numpy(x)
                    with torch.inference_mode():
                        add(
                            cfg_name,
                            size,
                            "torch eager fp32",
                            time_call(partial(files["plain"], xt), reps),
                            macs,
                        )
            if s_int8 is not None and mma_imgs:
                t = time.perf_counter()
                mm = {}
                for label, path in (("fp32", files["raw"]), ("int8", int8_path)):
                    e = RideExtractor(path, max_keypoints=args.mma_keypoints, threads=threads)
                    mm[label] = rotated_pair_mma(e, mma_imgs, angles)
                mm["cost"] = mm["fp32"]["mma"] - mm["int8"]["mma"]
                mm["weights"] = files["weights"]
                mm["setup"] = (
                    f"frames {mma_ids} at {args.mma_size[0]}x{args.mma_size[1]}, angles {angles}, "
                    f"top-{args.mma_keypoints}, MNN, eps 3 px"
                )
                result["int8_mma"][cfg_name] = mm
                if save is not None:
                    save(_finish(result, peaks))
                log(
                    f"{cfg_name}: MMA@3px fp32 {mm['fp32']['mma']:.3f} int8 {mm['int8']['mma']:.3f} "
                    f"cost {mm['cost']:+.3f} ({time.perf_counter() - t:.0f} s)"
                )
            measure_peak(f"after {cfg_name}")
    measure_peak("end")
    result["machine"]["loadavg_end"] = os.getloadavg()
    result["complete"] = True
    return _finish(result, peaks)


def check_targets(result: dict) -> dict:
    """The issue's targets: fp32 network >= 60 % of the matmul peak; int8 >= 1.5x fp32
    at an MMA cost <= 0.02 (per configuration and size)."""
    rows = result["rows"]
    out = {}
    for r in rows:
        if r["backend"] != "onnxruntime fp32":
            continue
        key = f"{r['config']} {r['size']}"
        t = {
            "fp32_pct_peak": r.get("pct_peak"),
            "fp32_pct_peak_local": r.get("pct_peak_local"),
            "fp32_ge_60pct": (r.get("pct_peak") or 0) >= 60,
            "fp32_ge_60pct_local": (r.get("pct_peak_local") or 0) >= 60,
        }
        q = [
            s
            for s in rows
            if s["backend"] == "onnxruntime int8"
            and s["config"] == r["config"]
            and s["size"] == r["size"]
        ]
        if q:
            t["int8_speedup"] = r["median_ms"] / q[0]["median_ms"]
            mm = result["int8_mma"].get(r["config"])
            t["int8_mma_cost"] = mm["cost"] if mm else None
            t["int8_target_met"] = (
                t["int8_speedup"] >= 1.5 and mm is not None and mm["cost"] <= 0.02
            )
        out[key] = t
    return out


def markdown_table(result: dict) -> str:
    peak = result["peak_gflops"]
    all_peaks = ", ".join(
        f"{p['when']} {p['peak']:.0f}" for p in result.get("peak_measurements", [])
    )
    lines = [
        f"Peak float32 matmul ({peak['n']}x{peak['n']}, best of the run's measurements: {all_peaks}): "
        f"{peak['peak']:.1f} GFLOP/s "
        f"(numpy {peak['numpy']:.1f}"
        + (f", torch {peak['torch']:.1f}" if "torch" in peak else "")
        + ").",
        f"Median of {result['reps']} runs after 1 warm-up, {result['machine']['threads']} threads, "
        f"load average {result['machine']['loadavg_start'][0]:.1f} at start, "
        + (
            f"{result['machine']['loadavg_end'][0]:.1f} at end."
            if "loadavg_end" in result["machine"]
            else "(run not complete: partial results)."
        ),
        "",
        "| config | size | backend | median ms | GFLOP/s | % of run's best peak | % of peak measured right after | note |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for r in result["rows"]:
        g = f"{r['gflops']:.1f}" if "gflops" in r else ""
        p = f"{r['pct_peak']:.0f}" if "pct_peak" in r else ""
        pl = (
            f"{r['pct_peak_local']:.0f} (of {r['peak_local_gflops']:.0f})"
            if "pct_peak_local" in r
            else ""
        )
        note = f"{r['keypoints']} keypoints" if "keypoints" in r else ""
        lines.append(
            f"| {r['config']} | {r['size']} | {r['backend']} | {r['median_ms']:.1f} | {g} | {p} | {pl} | {note} |"
        )
    if result["int8_mma"]:
        lines += [
            "",
            "| config | weights | MMA@3px fp32 | MMA@3px int8 | cost (fp32 - int8) | setup |",
            "|---|---|---:|---:|---:|---|",
        ]
        for c, m in result["int8_mma"].items():
            lines.append(
                f"| {c} | {m['weights']} | {m['fp32']['mma']:.3f} | {m['int8']['mma']:.3f} | "
                f"{m['cost']:+.3f} | {m['setup']} |"
            )
    if result.get("layout_tail"):
        lines += [
            "",
            "| config | size | dense tail in onnxruntime (ms) | raw + numpy at 10000 keypoints (ms) |",
            "|---|---|---:|---:|",
        ]
        for lt in result["layout_tail"]:
            lines.append(
                f"| {lt['config']} | {lt['size']} | {lt['dense_tail_ms']:.1f} | {lt['raw_sparse_ms']:.1f} |"
            )
    lines += [
        "",
        "| config size | fp32 % of run's best peak | % of peak right after | >= 60 %? (best / right after) | int8 speed-up | int8 MMA cost | int8 target met? |",
        "|---|---:|---:|---|---:|---:|---|",
    ]
    for k, t in result["targets"].items():
        sp = f"{t['int8_speedup']:.2f}x" if "int8_speedup" in t else ""
        cost = f"{t['int8_mma_cost']:+.3f}" if t.get("int8_mma_cost") is not None else ""
        met = ("yes" if t.get("int8_target_met") else "no") if "int8_speedup" in t else ""
        lines.append(
            f"| {k} | {t['fp32_pct_peak']:.0f} | {t['fp32_pct_peak_local'] or 0:.0f} | "
            f"{'yes' if t['fp32_ge_60pct'] else 'no'} / {'yes' if t['fp32_ge_60pct_local'] else 'no'} | "
            f"{sp} | {cost} | {met} |"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.list:
        from ride_vo.ride.network import describe_configs, format_config_table

        print(format_config_table(describe_configs()))
        return 0
    from ride_vo.benchmarks import check_writable

    for flag, out in (("-o", args.output), ("--markdown", args.markdown)):
        if out:  # before the first measurement, not at it
            check_writable(out, flag, "bench extract")

    def save(partial: dict) -> None:
        args.output.write_text(json.dumps(partial, indent=2) + "\n")
        if args.markdown:
            args.markdown.write_text(markdown_table(partial) + "\n")

    result = run_benchmark(args, save=save)
    save(result)
    print()
    print(markdown_table(result))
    print(f"\nwrote {args.output}" + (f" and {args.markdown}" if args.markdown else ""))
    return 0
