"""Tracker settings: :class:`TrackerConfig`, the named presets, config files, frame ranges."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from types import UnionType
from typing import Any, Union, get_args, get_origin, get_type_hints

from ride_vo.errors import InputError, read_text


@dataclass
class TrackerConfig:
    """Every setting of the tracker, with defaults (see :data:`PRESETS`)."""

    # features
    features: str = "auto"  # auto: ride-p on the CPU, ride on a GPU (extraction.resolve_features)
    max_keypoints: int = 2000
    input_size: int | None = None  # extractor's longest side; None: auto (320 learned), 0: native
    # learned features only: max-pool NMS radius in network-input px (0: none). Measured with
    # ride-t (2,100 it) at 320 px: synth_gentle 0:40 SE(3) ATE 0.656 mm at 0 -> 0.256 at 2;
    # SCARED d9 0:100 Sim(3) 0.254 -> 0.188 (4: 0.353, too few points), SE(3) 0.343 -> 0.441
    nms_radius: int = 2
    # learned features: parabola refinement of keypoints on the score map (at most half a
    # network pixel; the same keypoints and matches). On: over the nine SCARED d9 samples at
    # three RANSAC seeds (27 runs, 320 px) Sim(3) ATE 0.77x SIFT's against 0.86x without it
    # for ride-p (SE(3) 0.74x against 0.73x) and 0.81x against 0.87x for ride-t (SE(3) 0.77x
    # against 0.83x), 10 % more PnP inliers (docs/benchmarks/tracker.md, "Sub-pixel keypoints")
    subpixel: bool = True
    # learned features: group alignment, argmax (roll by the orientation histogram's argmax)
    # | continuous (fractional shift by its first circular harmonic) | peak (fractional shift by
    # the argmax refined by a parabola through its neighbours), see docs/RESULTS.md 1a; auto:
    # each network's measured best in the tracker (extraction.AUTO_ALIGNMENT: peak for ride-p,
    # argmax for the others)
    alignment: str = "auto"
    matcher: str = "auto"  # mnn | ratio | dual_softmax | auto (learned: mnn, else ratio)
    ratio: float = 0.85
    dual_softmax_threshold: float = 0.5
    gms: bool = False
    # binary descriptors with the ratio matcher: compare each keyframe keypoint only with the
    # frame's keypoints in the 3 x 3 cells of this size (px) around where the last pose puts
    # it, and match globally where that fails (0: always globally). Off: 32 or 64 px halve ORB
    # matching but raised the ATE over the nine SCARED d9 samples (docs/benchmarks/tracker.md)
    guided_cell_px: float = 0.0
    # two-view and PnP
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 1000
    pnp_threshold_px: float = 2.0
    pnp_max_iters: int = 1000
    # USAC's local optimisation in PnP, iterations per new best model (0: none; the pose is
    # refined by Levenberg-Marquardt on the inliers either way), and its kind: sigma
    # (MAGSAC++'s sigma consensus) | inner (LO-RANSAC's inner least squares) | gc (graph cut)
    pnp_lo_iterations: int = 10
    pnp_lo_method: str = "sigma"
    # PnP's RANSAC on at most this many 3D matches, evenly spaced (0: all); the inliers and
    # the refinement use all of them
    pnp_max_points: int = 0
    # a PnP that fails within pnp_max_iters is tried once more with this many iterations
    # (0: no retry). SCARED d9 frame 98 against the keyframe at frame 92 (a third of the frame
    # rate, ride-t at full size) has 60 PnP inliers of 572: 1,000 iterations missed them for
    # one of six seeds, and the run lost track; 5,000 found them for all six
    pnp_retry_iters: int = 10000
    # USAC's random state for PnP: runs are deterministic for a seed; other seeds measure
    # how much an accuracy figure owes to RANSAC's sampling
    ransac_seed: int = 0
    check_max_rotation_deg: float = 5.0
    check_min_support: float = 0.8  # PnP's epipolar inliers / MAGSAC++'s
    # depth
    depth: str = "auto"  # auto (dataset depth, else sgbm) | dataset | sgbm | sparse
    min_depth_mm: float = 20.0
    max_depth_mm: float = 300.0
    sgbm_block_size: int = 5
    sgbm_lr_check: str = "internal"  # internal (one SGBM pass) | mirror (second pass, stricter)
    # SGBM on the pair resized by this factor (0.5: a quarter of the pixels and half the
    # disparities), its disparity map brought back to full size
    sgbm_scale: float = 1.0
    # keyframes and tracking loss
    kf_inlier_ratio: float = (
        0.75  # ORB-SLAM's stereo rule (0.6 and 0.5 measured: fewer keyframes, higher ATE)
    )
    kf_max_rotation_deg: float = 10.0
    kf_max_translation_ratio: float = 0.08  # translation / median keyframe depth
    kf_max_frames: int = 40
    min_inliers: int = 20
    min_keyframe_points: int = 40
    recover_keyframes: int = 3
    # image checks
    black_max_mean: float = 12.0
    black_max_std: float = 4.0
    blur_min_laplacian_var: float = 2.0
    # refinement
    refine: bool = True
    window_keyframes: int = 8
    ba_iterations: int = 10
    # the window's Levenberg-Marquardt stops when an iteration lowers the error by less
    # than this share. 1e-3 (GTSAM's default: 1e-5) saves a third of its iterations at the
    # same ATE over the nine SCARED samples (docs/benchmarks/tracker.md)
    ba_relative_error_tol: float = 1e-3
    ba_max_landmarks: int = 800
    ba_update_points: bool = False  # True: keyframe 3D points for PnP follow the refined landmarks
    pixel_sigma: float = 1.0
    stereo_sigma: float = 4.0  # px on the right-image coordinate (carries the SGBM depth error)
    # speed: frames read and extracted ahead on a worker thread while the current one is
    # tracked (0: sequential; the outputs are the same either way)
    prefetch_frames: int = 1
    # where learned features run: auto (CUDA when onnxruntime has it) | cpu | cuda
    device: str = "auto"
    # onnxruntime's threads busy-wait for work between runs (its default); off, they sleep
    # and leave the core to tracking
    onnx_spinning: bool = False
    # onnxruntime intra-op threads of the learned extractor (0: auto, one more than the
    # cores while frames are prefetched, onnxruntime's default of one per core otherwise)
    onnx_threads: int = 0
    # learned features: fp32, int8 (<name>.int8.onnx from `ride-vo export --int8`), or auto
    # (the default: int8 on the CPU where that file exists and was made from these exact
    # fp32 weights, else fp32; docs/benchmarks/tracker.md gives its accuracy)
    precision: str = "auto"
    # outputs
    record: bool = True
    record_every: int = 1  # log images every N frames
    # log the recording on a worker thread while the next frame is tracked (the same rows
    # in run.rrd either way); off by default: on a 2-core machine, where intake already
    # runs on the second core, it moved the record stage off the tracking thread but did
    # not raise the frame rate (docs/benchmarks/tracker.md, "Recording")
    record_background: bool = False
    write_every: int = 5  # rewrite trajectory/summary every N frames

    @classmethod
    def from_dict(cls, d: dict[str, Any], base: TrackerConfig | None = None) -> TrackerConfig:
        """Override ``base`` (default: defaults) with a dict; unknown keys and values of the
        wrong type are an InputError (an int is taken where a float is expected)."""
        base = base or cls()
        if not isinstance(d, dict):
            raise InputError(f"tracker config: expected a mapping of settings, not {d!r}")
        names = {f.name for f in fields(cls)}
        not_names = [k for k in d if not isinstance(k, str)]
        if not_names:  # YAML reads `1: 2` as an int key
            raise InputError(
                f"tracker config: setting names must be text, not {', '.join(map(repr, not_names))}"
            )
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"tracker config: unknown key(s) {', '.join(unknown)}")
        hints = get_type_hints(cls)
        cfg = replace(base, **{k: checked_value(k, v, hints[k]) for k, v in d.items()})
        cfg.check()
        return cfg

    def check(self) -> None:
        """InputError naming every setting outside its range or choices (the tracker calls
        this before it reads a frame)."""
        bad = [f"{k} {why}" for k, why in setting_problems(self)]
        if bad:
            raise InputError("tracker config: " + "; ".join(bad))


# settings with a fixed set of values, checked with every feature type (alignment and
# precision matter to learned features only, but a typo is refused with ORB as well);
# ``features`` is checked where it is resolved (the models present decide)
CHOICES: dict[str, tuple[str, ...]] = {
    "matcher": ("auto", "mnn", "ratio", "dual_softmax"),
    "depth": ("auto", "dataset", "sgbm", "sparse"),
    "sgbm_lr_check": ("internal", "mirror"),
    # these mirror geometry.LO_METHODS, features.ride.ALIGNMENTS / PRECISIONS and
    # extraction.DEVICES, so that the config needs neither cv2 nor onnxruntime (a test
    # keeps them equal)
    "pnp_lo_method": ("sigma", "inner", "gc"),
    "alignment": ("auto", "argmax", "continuous", "peak"),
    "precision": ("auto", "fp32", "int8"),
    "device": ("auto", "cpu", "cuda"),
}
CASELESS = ("alignment", "precision", "device")
AT_LEAST_1 = (
    "ransac_max_iters", "pnp_max_iters", "kf_max_frames", "min_inliers",
    "min_keyframe_points", "window_keyframes", "ba_iterations", "ba_max_landmarks",
    "record_every", "write_every", "sgbm_block_size",
)  # fmt: skip
AT_LEAST_0 = (
    "max_keypoints", "nms_radius", "guided_cell_px", "pnp_lo_iterations", "pnp_retry_iters",
    "pnp_max_points",
    "ransac_seed", "recover_keyframes", "prefetch_frames", "onnx_threads", "ba_relative_error_tol",
    "check_max_rotation_deg", "kf_max_rotation_deg", "kf_max_translation_ratio",
)  # fmt: skip
POSITIVE = (
    "ransac_threshold_px", "pnp_threshold_px", "min_depth_mm", "pixel_sigma", "stereo_sigma",
)  # fmt: skip
FRACTION = ("ratio", "kf_inlier_ratio")  # (0, 1]
UNIT = ("dual_softmax_threshold", "check_min_support")  # [0, 1]
MAX_THREADS_PER_CORE = 8  # onnx_threads, and train's --threads
# below 1/8 an endoscope frame leaves too few pixels for SGBM's disparity range (at 0.001
# OpenCV tried to allocate 2^64 bytes)
MIN_SGBM_SCALE = 0.125
INT_MAX = 2**31 - 1  # the integer settings reach OpenCV and onnxruntime as C ints
# keypoints per image: more than a 4K frame's pixels / 8; near INT_MAX OpenCV's detectors
# fail with std::bad_alloc on every frame
MAX_KEYPOINTS = 1_000_000


def setting_problems(cfg: TrackerConfig) -> list[tuple[str, str]]:
    """(setting, why) for each value of ``cfg`` of the wrong type, else outside its range
    or choices."""
    out: list[tuple[str, str]] = []
    hints = get_type_hints(TrackerConfig)
    for f in fields(cfg):  # a TrackerConfig(...) built in Python has no type checks of its own
        try:
            checked_value(f.name, getattr(cfg, f.name), hints[f.name])
        except InputError:
            want = " or ".join(
                "null" if t is type(None) else t.__name__ for t in _types(hints[f.name])
            )
            out.append((f.name, f"{getattr(cfg, f.name)!r} must be {want}"))
    if out:  # the range checks below need values of the right type
        return out
    for k, choices in CHOICES.items():
        v = getattr(cfg, k)
        if k in CASELESS and isinstance(v, str):  # where they are resolved, case is ignored
            v = v.lower() or "auto"
        if v not in choices:
            out.append((k, f"{getattr(cfg, k)!r}: choose from {', '.join(choices)}"))
    for names, ok, rule in (
        (AT_LEAST_1, lambda v: v >= 1, "must be at least 1"),
        (AT_LEAST_0, lambda v: v >= 0, "must be at least 0"),
        (POSITIVE, lambda v: v > 0, "must be positive"),
        (FRACTION, lambda v: 0 < v <= 1, "must be in (0, 1]"),
        (UNIT, lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    ):
        out += [(k, f"{getattr(cfg, k)!r} {rule}") for k in names if not ok(getattr(cfg, k))]
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if float in _types(hints[f.name]) and isinstance(v, float) and not math.isfinite(v):
            out.append((f.name, f"{v!r} must be a finite number"))
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) > INT_MAX:
            out.append((f.name, f"{v!r} is too large (at most {INT_MAX})"))
    if cfg.max_keypoints > MAX_KEYPOINTS:
        out.append(("max_keypoints", f"{cfg.max_keypoints!r} is more than {MAX_KEYPOINTS:,}"))
    if 0 < cfg.guided_cell_px < 1:  # cells below a pixel: every keypoint its own cell
        out.append(("guided_cell_px", f"{cfg.guided_cell_px!r} must be 0 (off) or at least 1 px"))
    if 0 < cfg.pnp_max_points < 6:  # PnP's RANSAC needs six correspondences
        out.append(("pnp_max_points", f"{cfg.pnp_max_points!r} must be 0 (all) or at least 6"))
    if not MIN_SGBM_SCALE <= cfg.sgbm_scale <= 1:
        out.append(("sgbm_scale", f"{cfg.sgbm_scale!r} must be in [{MIN_SGBM_SCALE}, 1]"))
    if not 0 < cfg.ransac_confidence < 1:
        out.append(("ransac_confidence", f"{cfg.ransac_confidence!r} must be in (0, 1)"))
    if cfg.max_depth_mm <= cfg.min_depth_mm:
        out.append(("max_depth_mm", f"{cfg.max_depth_mm!r} must exceed min_depth_mm"))
    if cfg.input_size is not None and cfg.input_size < 0:
        out.append(("input_size", f"{cfg.input_size!r} must be null (auto), 0 (native) or a size"))
    if cfg.sgbm_block_size % 2 == 0:
        out.append(("sgbm_block_size", f"{cfg.sgbm_block_size!r} must be odd"))
    cores = os.cpu_count() or 1
    if cfg.onnx_threads > MAX_THREADS_PER_CORE * cores:  # each is an OS thread with its stack
        out.append((
            "onnx_threads",
            f"{cfg.onnx_threads!r} is more than {MAX_THREADS_PER_CORE} per core of this machine's "
            f"{cores} (at most {MAX_THREADS_PER_CORE * cores}; 0: auto)",
        ))  # fmt: skip
    return out


def _types(hint: Any) -> tuple[Any, ...]:
    return get_args(hint) if get_origin(hint) in (Union, UnionType) else (hint,)


def checked_value(key: str, value: Any, hint: Any) -> Any:
    """``value`` as the setting ``key`` of type ``hint`` (int, float, bool, str, or one of
    them or None) takes it; an InputError that names the key and the types otherwise."""
    allowed = _types(hint)
    for t in allowed:
        if t is type(None) and value is None:
            return None
        if t is float and isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if t is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if t in (bool, str) and isinstance(value, t):
            return value
    want = " or ".join("null" if t is type(None) else t.__name__ for t in allowed)
    raise InputError(f"tracker config: {key} must be {want}, not {value!r}")


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # fewer points, no window refinement: fastest
    "fast": {"max_keypoints": 1000, "refine": False, "ransac_max_iters": 500, "record_every": 5},
    # more points and a longer window
    "accurate": {
        "max_keypoints": 4000,
        "window_keyframes": 12,
        "ba_iterations": 20,
        "ransac_max_iters": 3000,
    },
    # learned features at the image's native size, as on a GPU, instead of the CPU's 320 px:
    # ~4x the network time; on SCARED d9 (nine samples of frames 1-100, the 4,100 ride-t) the
    # Sim(3) ATE pools to 0.79x SIFT's, against 0.91x at 320 px (docs/benchmarks/tracker.md)
    "native": {"input_size": 0},
}


def preset(name: str) -> TrackerConfig:
    if not isinstance(name, str) or name not in PRESETS:
        raise InputError(f"unknown tracker preset {name!r}; choose from {', '.join(PRESETS)}")
    return TrackerConfig.from_dict(PRESETS[name])


def load_config(path: str | Path) -> TrackerConfig:
    """A JSON or YAML file of TrackerConfig keys; ``preset: NAME`` picks the base."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{p}: a folder, not a config file (JSON or YAML)")
    if not p.is_file():
        raise InputError(f"{p}: config file not found")
    text = read_text(p, "config file")
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore[import-untyped]
            except ImportError:
                raise InputError(
                    f"{p}: YAML configs need PyYAML; write the config as JSON"
                ) from None
            d = yaml.safe_load(text) or {}
        else:
            import json

            d = json.loads(text)
    except Exception as e:  # parse errors of either library
        raise InputError(f"{p}: cannot parse config: {str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise InputError(f"{p}: config must be a mapping of settings")
    base = preset(d.pop("preset", "default"))
    return TrackerConfig.from_dict(d, base)


def parse_settings(items: list[str], flag: str = "--set") -> dict[str, Any]:
    """``KEY=VALUE`` strings -> TrackerConfig overrides, VALUE read as JSON, else as a
    number where Python reads one that JSON does not (``.5``, ``5.``, ``1e3``), else as a
    string (``matcher=ratio``, ``ba_iterations=20``, ``record=false``, ``ratio=.5``)."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{flag} {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = _number(value)
    return out


def _number(text: str) -> Any:
    """``text`` as an int (``+2``) or a finite float (``.5``, ``5.``) when it spells one,
    else ``text`` itself (``nan`` and ``inf`` stay text, which the type check names)."""
    for kind in (int, float):
        try:
            v = kind(text)
        except ValueError:
            continue
        return v if math.isfinite(v) else text
    return text


def parse_frames(spec: str | None, n: int) -> range:
    """'START:END[:STEP]' (0-based, END exclusive, either may be empty) -> range over [0, n).

    STEP (default 1) keeps every STEP-th frame, e.g. ``0:100:2`` for frames 0, 2, ..., 98:
    the same video at half the frame rate, with twice the motion between frames.
    """
    if not spec:
        return range(n)
    if not isinstance(spec, str):
        raise InputError(f"--frames {spec!r}: expected a string START:END or START:END:STEP")
    parts = spec.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        start = int(parts[0]) if parts[0].strip() else 0
        end = int(parts[1]) if parts[1].strip() else n
        step = int(parts[2]) if len(parts) == 3 and parts[2].strip() else 1
    except ValueError:
        raise InputError(
            f"--frames {spec!r}: expected START:END or START:END:STEP (integers)"
        ) from None
    if step < 1:
        raise InputError(f"--frames {spec!r}: STEP must be a positive integer")
    if start < 0 or end < 0:
        raise InputError(
            f"--frames {spec!r}: START and END are 0-based frame numbers (not negative; "
            f"this sequence has frames 0..{n - 1})"
        )
    end = min(n, end)
    if start >= end:
        raise InputError(f"--frames {spec!r}: empty range for a sequence of {n} frames")
    return range(start, end, step)
