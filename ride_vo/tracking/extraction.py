"""Which extractor and matcher the tracker uses, and on which device."""

from __future__ import annotations

import logging
import os
from typing import Any

from ride_vo.errors import InputError
from ride_vo.features import LEARNED
from ride_vo.tracking.config import TrackerConfig

log = logging.getLogger(__name__)

DEVICES = ("auto", "cpu", "cuda")


def _onnx_gpu() -> bool:
    """True when onnxruntime can run on CUDA here (learned features then run at full size)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return False
    return "CUDAExecutionProvider" in ort.get_available_providers()


def use_gpu(device: str) -> bool:
    """Whether learned features run on CUDA for ``device`` (auto: when onnxruntime has it).

    ``cuda`` without a CUDA-capable onnxruntime is an InputError that says what to install."""
    device = (device or "auto").lower()
    if device not in DEVICES:
        raise InputError(f"device {device!r}: choose from {', '.join(DEVICES)}")
    if device == "cpu":
        return False
    gpu = _onnx_gpu()
    if device == "cuda" and not gpu:
        raise InputError(
            "--device cuda: onnxruntime has no CUDA here (CPU-only onnxruntime, or no GPU); "
            "install the gpu extra (pip install 'ride-vo[gpu]') on a machine with an NVIDIA "
            "GPU, or run with --device cpu"
        )
    return gpu


def providers_for(gpu: bool) -> list[str]:
    return ["CUDAExecutionProvider", "CPUExecutionProvider"] if gpu else ["CPUExecutionProvider"]


# ``features="auto"`` on the CPU at the reduced input size picks ride-p (the pruned trunk,
# 39 % of ride-t's trunk MACs) with its auto (peak) alignment: over the nine SCARED d9
# samples of frames 1-100 at three RANSAC seeds its Sim(3) ATE is 0.87x SIFT's, level with
# ride-t's 0.87x, and its SE(3) ATE 0.74x against 0.83x; under rotation (quick protocol)
# MMA@3 0.975 against ride-t's 0.966 (argmax); rolled temporal pairs at the tracker's scale
# AUC@10 0.623 against 0.585; and 1.8x ride-t's frame rate on a 2-core AVX2 CPU
# (docs/benchmarks/tracker.md, "The CPU default network"). At any other size (or native)
# ride-t stays: at full size ride-t leads on the rolled pairs (0.769 against 0.730), and
# ride-p at 400 px tracks worse than at 320 (0.96x against 0.88x SIFT's Sim(3) ATE).
CPU_AUTO_SIZE = 320
CPU_AUTO_FEATURES = ("ride-p", "ride-t")  # the first whose model is found
GPU_AUTO_FEATURES = ("ride", "ride-t")


def resolve_features(cfg: TrackerConfig) -> tuple[str, int | None, str]:
    """(extractor name, input size, note) for ``cfg.features`` ('auto' picks the default).

    ``auto``: on a GPU ``ride`` at full size (else ride-t); on the CPU ``ride-p`` at
    :data:`CPU_AUTO_SIZE` px (the default size, or that size set; else ride-t), and ride-t
    at any other ``input_size`` (0: the native size); sift where no learned model is
    found."""
    from ride_vo.features import default_model_path

    name = cfg.features.lower()
    note = ""
    gpu = use_gpu(getattr(cfg, "device", "auto"))
    if name == "auto":
        if gpu:
            candidates = GPU_AUTO_FEATURES
        elif cfg.input_size in (None, CPU_AUTO_SIZE):
            candidates = CPU_AUTO_FEATURES
        else:
            candidates = ("ride-t",)
        found = [c for c in candidates if default_model_path(c).is_file()]
        if found:
            name = found[0]
            note = f"auto: {name} ({default_model_path(name)})"
        else:
            name = "sift"
            note = f"auto: {default_model_path(candidates[-1])} not found, fell back to sift"
    size = cfg.input_size
    if size is None and name in LEARNED and not gpu:
        size = CPU_AUTO_SIZE  # 320 px: ride-t ~0.45 s of CPU a frame on AVX2 int8, ride-p ~0.2 s
    if size == 0:  # asked for the native size
        size = None
    if name in LEARNED and note.startswith("auto: "):
        where = "full size" if size is None else f"{size} px input"
        note += f" at {where} on the {'GPU' if gpu else 'CPU'}"
    return name, size, note


def extractor_options(cfg: TrackerConfig, name: str, size: int | None) -> dict[str, Any]:
    """Options for :func:`ride_vo.features.load_extractor` from the tracker's settings."""
    opts: dict[str, Any] = {"max_keypoints": cfg.max_keypoints}
    if size is not None:
        opts["input_size"] = size
    if name in LEARNED:  # options only RideExtractor takes
        if cfg.nms_radius > 0:
            opts["nms_radius"] = int(cfg.nms_radius)
        if cfg.subpixel:
            opts["subpixel"] = True
        alignment = resolve_alignment(cfg, name)
        if alignment != "argmax":
            opts["alignment"] = alignment
        prec = resolve_precision(cfg, name)
        if prec != "fp32":
            opts["precision"] = prec
        device = getattr(cfg, "device", "auto")
        if device != "auto":
            opts["providers"] = providers_for(use_gpu(device))
        if threads := onnx_threads(cfg):
            opts["threads"] = threads
    return opts


def onnx_threads(cfg: TrackerConfig) -> int:
    """The learned extractor's onnxruntime intra-op threads: ``cfg.onnx_threads``, or with 0
    (auto, the default) one more than the cores while frames are prefetched (the extractor
    then shares the cores with the tracking thread, and onnxruntime's finer split of each
    convolution over more threads lets the core that tracking leaves free take more of it:
    on the 2-core AVX2 machine 3 threads gave ride-p and ride-t at 320 px more frames/s
    than 2 in 9 of 10 paired rounds, up to 11 %, with identical outputs; docs/benchmarks/tracker.md,
    "The extractor's threads beside the tracking thread"), and onnxruntime's default (one
    per core) when extraction runs sequentially."""
    threads = int(getattr(cfg, "onnx_threads", 0) or 0)
    if threads < 0:
        raise InputError(f"onnx_threads {threads}: must be >= 0 (0: auto)")
    if threads == 0 and int(getattr(cfg, "prefetch_frames", 0) or 0) > 0:
        threads = (os.cpu_count() or 1) + 1
    return threads


# ``alignment="auto"``: the group alignment each learned network tracks best with. ride-p
# (the pruned trunk) with peak alignment, over the nine SCARED d9 samples of frames 1-100 at
# three RANSAC seeds: Sim(3) ATE 0.87x SIFT's against 0.94x with argmax (SE(3) 0.74x against
# 0.82x); under rotation (quick protocol) MMA@3 0.975 against 0.871; rolled temporal pairs
# AUC@10 0.730 against 0.724 (docs/benchmarks/tracker.md, "ride-p with peak alignment").
# ride-t tracks a little better with argmax in Sim(3) (the same 27 runs: 0.87x against peak's
# 0.89x; SE(3) 0.83x against 0.79x).
AUTO_ALIGNMENT = {"ride-p": "peak"}


def resolve_alignment(cfg: TrackerConfig, name: str) -> str:
    """The group alignment of learned extractor ``name`` ('' for a classical one):
    ``cfg.alignment``, or with ``auto`` (the default) :data:`AUTO_ALIGNMENT`'s choice, argmax
    where it has none."""
    if name not in LEARNED:
        return ""
    from ride_vo.features.ride import ALIGNMENTS

    alignment = (getattr(cfg, "alignment", None) or "auto").lower()
    if alignment == "auto":
        return AUTO_ALIGNMENT.get(name, "argmax")
    if alignment not in ALIGNMENTS:
        raise InputError(f"alignment {alignment!r}: choose from auto, {', '.join(ALIGNMENTS)}")
    return alignment


PRECISIONS = ("auto", "fp32", "int8")


def resolve_precision(cfg: TrackerConfig, name: str) -> str:
    """fp32 or int8 for a learned extractor ('' for a classical one). ``auto`` (the
    default): int8 on the CPU when ``<name>.int8.onnx`` sits beside the model and was
    quantised from that model file, else fp32 (a stale copy is skipped with a warning)."""
    from ride_vo.features import default_model_path

    if name not in LEARNED:
        return ""
    prec = (cfg.precision or "fp32").lower()
    if prec not in PRECISIONS:
        raise InputError(f"precision {prec!r}: choose from {', '.join(PRECISIONS)}")
    if prec != "auto":
        return prec
    model = default_model_path(name)
    q = model.with_name(f"{name}.int8.onnx")
    if use_gpu(getattr(cfg, "device", "auto")) or not q.is_file():
        return "fp32"
    from ride_vo.features.ride import precision_path

    try:
        precision_path(model, "int8")  # refuses a copy made from other weights
    except InputError as exc:
        log.warning("precision auto: %s; running fp32", exc)
        return "fp32"
    return "int8"


def quiet_session(extractor: Any, cfg: TrackerConfig) -> None:
    """Rebuild a learned extractor's onnxruntime session without busy-waiting threads
    (``session.intra_op.allow_spinning`` 0) unless ``cfg.onnx_spinning``: spinning threads
    burn a core between and after runs, which the tracking thread needs. On the shared
    2-core machine one ride-t run at 320 px took ~13 % less CPU without spinning."""
    if getattr(cfg, "onnx_spinning", True) or not hasattr(extractor, "session"):
        return
    import onnxruntime as ort

    old = extractor.session
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    if threads := onnx_threads(cfg):
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    extractor.session = ort.InferenceSession(
        str(extractor.model_path), so, providers=old.get_providers()
    )


def matcher_for(cfg: TrackerConfig, name: str) -> tuple[str, dict[str, Any]]:
    m = cfg.matcher
    learned = name in LEARNED
    if m == "auto":
        # measured: dual-softmax (temperature 0.1) keeps no ride-t match at 0.1-0.5, MNN keeps ~1000
        m = "mnn" if learned else "ratio"
    if m == "ratio":
        return m, {"ratio": cfg.ratio, "mutual": True}
    if m == "dual_softmax":
        return m, {"threshold": cfg.dual_softmax_threshold}
    return m, {}


_matcher_for = matcher_for  # the name the tracker module used
