"""RIDE (and SiLK-style) keypoints from an exported ONNX graph, with onnxruntime only.

No torch here: the runtime path reads ``<model>.onnx`` and its JSON sidecar
``<model>.json`` written by ``ride_vo.ride.export.export_onnx`` (``ride-vo export``).

Pipeline of ``RideExtractor.__call__``: a uint8 gray, BGR or BGRA image (anything else is
an InputError, the check the classical extractors make; an empty or uniform image gives no
features, see :meth:`RideExtractor.__call__`)
-> gray (cv2.COLOR_BGR2GRAY), optional resize to ``input_size`` (cv2.INTER_AREA when
shrinking, INTER_LINEAR otherwise), uint8 / 255, (x - mean) / std, the network (dense
score map and raw descriptor fields), then in numpy: score threshold, border margin,
optional NMS, top-k, and at the kept pixels only the orientation (argmax of the histogram field; with
``alignment="continuous"`` the angle of its first circular harmonic; with ``"peak"`` the
argmax refined by the parabola through its bin and its two neighbours), the group alignment (cyclic shift of every field by minus the
orientation: a whole roll, or a fractional DFT shift, :func:`fractional_group_shift`) and
the L2 normalisation.

Where ``<model>.trunk.onnx`` (and the ``<model>.head.onnx`` its sidecar names) sit beside
the model, split from this very file by ``ride-vo export`` (:mod:`ride_vo.ride.onnx_split`),
the network step runs the trunk densely and the descriptor head only on the kept
keypoints' k x k trunk windows (one window gather and two matrix products): the same raw
fields as the dense graph to float rounding (within 1e-6 of their range on SCARED frames),
without the head's dense cost.

Coordinates: keypoints are (x, y) in pixels of the image passed in, integer = pixel centre
(OpenCV). Map pixel (u, v) is network-input pixel (u + border, v + border); after a resize
by (sx, sy) = (w_in / w_net, h_in / h_net), x = (x_net + 0.5) * sx - 0.5 (cv2.resize's
pixel-centre alignment), the same for y.

Orientations: degrees in [0, 360), orientation * 360/G (45 for C8), counter-clockwise as
displayed (image y axis down): a feature whose image content is rotated by +45 degrees
counter-clockwise on screen gets an orientation 45 degrees larger. Multiples of 360/G with
``alignment="argmax"`` (the default), continuous degrees with ``"continuous"`` and
``"peak"``. NaN for upright (SiLK) models.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride_vo.errors import InputError, NotAvailableError
from ride_vo.features.base import (
    Features,
    option_input_size,
    option_int,
    option_number,
    option_threads,
    to_gray_uint8,
)


def read_sidecar(model_path: str | Path) -> dict:
    """The JSON sidecar beside an ONNX model (``x.onnx`` -> ``x.json``)."""
    side = Path(model_path).with_suffix(".json")
    if not side.is_file():
        raise InputError(
            f"model {model_path}: sidecar {side.name} is missing (re-run ride-vo export)"
        )
    try:
        meta = json.loads(side.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"model sidecar {side}: not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(f"model sidecar {side}: not a JSON object (re-run ride-vo export)")
    for key in ("border", "group_order", "descriptor_dim", "outputs", "input"):
        if key not in meta:
            raise InputError(f"model sidecar {side}: missing key {key!r}")
    problem = _sidecar_problem(meta)
    if problem:
        raise InputError(f"model sidecar {side}: {problem} (re-run ride-vo export)")
    return meta


def _sidecar_problem(meta: dict) -> str | None:
    """What is wrong with a sidecar's values that the extractor relies on, or None."""

    def whole(v: object, least: int) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= least

    def number(v: object) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)

    if not whole(meta["border"], 0):
        return f"'border' must be an integer >= 0, not {meta['border']!r}"
    g, d = meta["group_order"], meta["descriptor_dim"]
    if not whole(g, 1):
        return f"'group_order' must be an integer >= 1, not {g!r}"
    if not whole(d, 1) or d % g:
        return f"'descriptor_dim' must be a positive multiple of group_order {g}, not {d!r}"
    outs = meta["outputs"]
    if (
        not isinstance(outs, list)
        or not all(isinstance(o, str) for o in outs)
        or "score" not in outs
    ):
        return f"'outputs' must be a list of names that includes 'score', not {outs!r}"
    inp = meta["input"]
    if not isinstance(inp, dict):
        return f"'input' must be an object (scale, mean, std), not {inp!r}"
    for key in ("scale", "mean", "std"):
        if key in inp and not number(inp[key]):
            return f"input {key!r} must be a finite number, not {inp[key]!r}"
    if "std" in inp and inp["std"] <= 0:
        return f"input 'std' must be positive, not {inp['std']!r}"
    # the optional keys the extractor reads
    if "equivariant" in meta and not isinstance(meta["equivariant"], bool):
        return f"'equivariant' must be true or false, not {meta['equivariant']!r}"
    if "name" in meta and not (isinstance(meta["name"], str) and meta["name"]):
        return f"'name' must be a non-empty string, not {meta['name']!r}"
    if "trunk" in outs:
        head = meta.get("head_model")
        if not isinstance(head, str) or not head or Path(head).name != head:
            return f"'head_model' must name the head's ONNX file beside the trunk, not {head!r}"
        k = meta.get("head_kernel", 5)
        if not whole(k, 1) or k % 2 == 0:
            return f"'head_kernel' must be an odd integer >= 1, not {k!r}"
    return None


def net_input_size(
    image_size: tuple[int, int],
    input_size: int | tuple[int, int] | None,
    input_scale: float | None = None,
) -> tuple[int, int]:
    """(w, h) fed to the network: unchanged for None, longest side = ``input_size`` for an
    int (aspect kept, rounded), or the given (w, h); with ``input_scale`` instead, every
    side times that factor (rounded), whatever the image's size."""
    w, h = image_size
    if input_scale is not None:
        return max(1, int(round(w * input_scale))), max(1, int(round(h * input_scale)))
    if input_size is None:
        return w, h
    if isinstance(input_size, (int, np.integer)):
        s = float(input_size) / max(w, h)
        return max(1, int(round(w * s))), max(1, int(round(h * s)))
    tw, th = input_size
    return int(tw), int(th)


def to_image_pixels(
    xy_net: np.ndarray, net_size: tuple[int, int], image_size: tuple[int, int]
) -> np.ndarray:
    """Network-input pixel coordinates -> given-image pixels (cv2.resize centre alignment)."""
    sx = image_size[0] / net_size[0]
    sy = image_size[1] / net_size[1]
    out = np.empty_like(xy_net, dtype=np.float32)
    out[:, 0] = (xy_net[:, 0] + 0.5) * sx - 0.5
    out[:, 1] = (xy_net[:, 1] + 0.5) * sy - 0.5
    return out


def select_keypoints(
    score: np.ndarray,
    max_keypoints: int,
    nms_radius: int = 0,
    margin: int = 0,
    threshold: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse selection on a score map [H, W] (map pixels).

    margin: map pixels dropped at each side; threshold: keep score > threshold (strictly, so
    0 keeps everything a sigmoid gives); nms_radius r > 0: keep only pixels equal to the max
    of their (2r+1) x (2r+1) window (max-pool NMS; plateaus keep all their pixels); then the
    ``max_keypoints`` highest, sorted by decreasing score (ties by raster order).
    Returns (rows, cols, scores).
    """
    s = np.asarray(score, dtype=np.float32)
    H, W = s.shape
    valid = s > threshold
    if margin > 0:
        valid[:margin] = False
        valid[H - margin :] = False
        valid[:, :margin] = False
        valid[:, W - margin :] = False
    if nms_radius > 0:
        k = 2 * int(nms_radius) + 1
        local_max = cv2.dilate(s, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE)
        valid &= s >= local_max
    flat = np.flatnonzero(valid.ravel())
    vals = s.ravel()[flat]
    if max_keypoints is not None and 0 < max_keypoints < flat.size:
        part = np.argpartition(-vals, max_keypoints - 1)[:max_keypoints]
        flat, vals = flat[part], vals[part]
    order = np.lexsort((flat, -vals))
    flat, vals = flat[order], vals[order]
    return (flat // W).astype(np.int64), (flat % W).astype(np.int64), vals


def subpixel_offsets(
    score: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel peak offsets (dx, dy) in map px, each in [-0.5, 0.5], at integer keypoints.

    A parabola through the score and its two neighbours along each axis separately; its
    vertex is the offset. Where the three values do not form a peak (curvature >= 0) or a
    neighbour lies outside the map, the offset is 0. Pure function of the score map.
    """
    s = np.asarray(score, dtype=np.float32)
    H, W = s.shape
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)

    def axis_offset(prev: np.ndarray, mid: np.ndarray, nxt: np.ndarray, ok: np.ndarray):
        curv = prev - 2.0 * mid + nxt
        use = ok & (curv < 0)
        off = np.zeros(mid.shape, np.float32)
        off[use] = 0.5 * (prev[use] - nxt[use]) / curv[use]
        return np.clip(off, -0.5, 0.5)

    okx = (c > 0) & (c < W - 1)
    oky = (r > 0) & (r < H - 1)
    cm, cp = np.clip(c - 1, 0, W - 1), np.clip(c + 1, 0, W - 1)
    rm, rp = np.clip(r - 1, 0, H - 1), np.clip(r + 1, 0, H - 1)
    mid = s[r, c]
    dx = axis_offset(s[r, cm], mid, s[r, cp], okx)
    dy = axis_offset(s[rm, c], mid, s[rp, c], oky)
    return dx, dy


ALIGNMENTS = ("argmax", "continuous", "peak")
INPUT_SCALES = (0.05, 4.0)  # the range ``input_scale`` accepts


def check_input_scale(
    input_scale: float | None,
    input_size: object = None,
    names: tuple[str, str] = ("input_size", "input_scale"),
) -> float | None:
    """``input_scale`` as a float (None stays None); an InputError when ``input_size`` is
    given too or the scale is outside :data:`INPUT_SCALES`. ``names``: how the two settings
    are called in the messages (e.g. the CLI's flags)."""
    if input_scale is None:
        return None
    size_name, scale_name = names
    if input_size is not None:
        raise InputError(f"{size_name} and {scale_name}: give one of the two")
    lo, hi = INPUT_SCALES
    if not lo <= float(input_scale) <= hi:
        raise InputError(f"{scale_name} {input_scale}: must be within {lo:g}-{hi:g}")
    return float(input_scale)


def continuous_orientation(hist: np.ndarray, softmax: bool = False) -> np.ndarray:
    """Continuous orientation, in group units in [0, G), of orientation histograms.

    hist: (..., G), the histogram field (field 0) at each point. The angle of its first
    circular harmonic, ``phi = -angle(sum_g V_g exp(-2 pi i g / G)) * G / (2 pi)`` mod G,
    with V the raw values (default) or softmax(hist) over the group axis (``softmax=True``,
    the distribution the orientation loss compares). For a histogram peaked at bin g0
    phi = g0. Rolling the histogram by +s (``V'[g] = V[g - s]``, e2cnn's response to a
    counter-clockwise rotation by s elements) adds exactly s; on raw values this holds for
    fractional s too when the histogram is shifted with :func:`fractional_group_shift`
    (only approximately after a softmax). A histogram whose first harmonic is 0 (flat)
    gets 0.
    """
    v = np.asarray(hist, dtype=np.float64)
    G = v.shape[-1]
    if softmax:
        v = np.exp(v - v.max(axis=-1, keepdims=True))
        v = v / v.sum(axis=-1, keepdims=True)
    c = v @ np.exp(-2j * np.pi * np.arange(G) / G)
    phi = np.mod(-np.angle(c) * G / (2 * np.pi), G)
    return np.where(phi >= G, phi - G, phi)  # np.mod(-1e-17, G) rounds to G


def peak_orientation(hist: np.ndarray) -> np.ndarray:
    """Orientation, in group units in [0, G), from the histogram's peak alone.

    hist: (..., G). The argmax bin g plus the vertex of the parabola through it and its two
    circular neighbours, ``g + (V[g-1] - V[g+1]) / (2 (V[g-1] - 2 V[g] + V[g+1]))``,
    clipped to +-0.5 (0 where the three are collinear). Unlike
    :func:`continuous_orientation` it ignores the bins away from the peak, so a second mode
    of the histogram does not pull the angle; like it, it adds exactly s when the
    histogram is rolled by an integer s.
    """
    v = np.asarray(hist, dtype=np.float64)
    G = v.shape[-1]
    g = v.argmax(axis=-1)

    def bin_value(k: np.ndarray) -> np.ndarray:
        return np.take_along_axis(v, (k % G)[..., None], axis=-1)[..., 0]

    left, mid, right = bin_value(g - 1), bin_value(g), bin_value(g + 1)
    den = left - 2.0 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (left - right) / den, 0.0)
    phi = np.mod(g + np.clip(off, -0.5, 0.5), G)
    return np.where(phi >= G, phi - G, phi)


def fractional_group_shift(x: np.ndarray, shift: np.ndarray | float) -> np.ndarray:
    """Roll ``x`` along its last (group) axis by a real ``shift`` (in group elements).

    ``out[..., g] = x[..., g - shift]`` in the sense of band-limited (trigonometric)
    interpolation: the DFT along the group axis is multiplied by ``exp(-2 pi i k shift /
    G)`` and inverted (``rfft``/``irfft``: for even G the Nyquist term is split evenly
    between +-G/2, i.e. scaled by ``cos(pi shift)``, so the result is real). At integer
    shifts this is exactly ``np.roll(x, shift, axis=-1)`` (to float rounding), the same
    sign as ``np.roll`` and as e2cnn's rotation action: a feature rotated counter-clockwise
    by s elements has its regular fields shifted by +s. Group alignment is therefore
    ``fractional_group_shift(fields, -phi)``. ``shift`` broadcasts against ``x.shape[:-1]``
    (e.g. (N, 1) against fields (N, C_D, G)). Output float64.
    """
    x = np.asarray(x, dtype=np.float64)
    G = x.shape[-1]
    s = np.asarray(shift, dtype=np.float64)[..., None]
    k = np.arange(G // 2 + 1)
    spec = np.fft.rfft(x, axis=-1) * np.exp(-2j * np.pi * k * s / G)
    return np.fft.irfft(spec, n=G, axis=-1)


def align_sparse(
    raw: np.ndarray, group_order: int, alignment: str = "argmax"
) -> tuple[np.ndarray, np.ndarray]:
    """Orientation and aligned, L2-normalised descriptors from raw fields.

    raw: (N, C_D * G) unaligned descriptors at N pixels, channel = field*G + g, field 0 =
    orientation histogram. ``alignment="argmax"``: orient (N,) int64 in [0, G), the argmax
    of the histogram, and ``desc[:, f*G + g] = raw[:, f*G + (g + orient) % G]`` normalised
    (the numpy twin of ``ride_vo.ride.network.align_descriptors``).
    ``alignment="continuous"``: orient (N,) float64 in [0, G), :func:`continuous_orientation`
    of the raw histogram (it scored 0.01-0.02 MMA@3 above the softmaxed one on training
    frames 1 and 22 of scared_d9_640 at 15-65 degrees), and every field shifted by ``-orient`` with
    :func:`fractional_group_shift` (equal to the argmax mode's roll wherever orient is an
    integer). ``alignment="peak"``: the same with :func:`peak_orientation` (the argmax bin
    plus a parabola's sub-bin offset). desc (N, C_D*G) float32.
    """
    N, D = raw.shape
    G = group_order
    fields = raw.reshape(N, D // G, G)
    if alignment in ("continuous", "peak"):
        hist = fields[:, 0, :]
        orient = (
            continuous_orientation(hist) if alignment == "continuous" else peak_orientation(hist)
        )
        aligned = fractional_group_shift(fields, -orient[:, None]).reshape(N, D)
        return orient, l2_normalise(aligned)
    if alignment != "argmax":
        raise InputError(f"alignment {alignment!r}: choose from {', '.join(ALIGNMENTS)}")
    orient = fields[:, 0, :].argmax(axis=1)
    idx = (np.arange(G)[None, :] + orient[:, None]) % G
    aligned = np.take_along_axis(fields, idx[:, None, :], axis=2).reshape(N, D)
    return orient.astype(np.int64), l2_normalise(aligned)


def l2_normalise(d: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    d = np.asarray(d, dtype=np.float32)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, eps)


def default_providers() -> list[str]:
    import onnxruntime as ort

    avail = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in avail]


def make_session(model_path: str | Path, threads: int | None = None, providers: list | None = None):
    """An onnxruntime InferenceSession with all graph optimisations; ``threads`` sets the
    intra-op thread count (None = onnxruntime's default, one per physical core)."""
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover - onnxruntime is a dependency
        raise NotAvailableError(f"onnxruntime is not installed ({exc})") from None
    model_path = Path(model_path)
    if not model_path.is_file():
        raise InputError(f"model {model_path}: no such file (export one with ride-vo export)")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads is not None:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(model_path), so, providers=providers or default_providers())
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types
        raise InputError(f"model {model_path}: onnxruntime cannot load it ({exc})") from None


def sparse_head_split(model_path: Path) -> Path | None:
    """``<stem>.trunk.onnx`` beside ``model_path`` when it was split from this very file
    (its sidecar's ``split_from_sha256``, see :mod:`ride_vo.ride.onnx_split`) in the current
    form (``"head_input": "index"``), else None: the dense graph runs instead."""
    import hashlib

    trunk = model_path.with_name(model_path.stem + ".trunk.onnx")
    side = trunk.with_suffix(".json")
    if not (trunk.is_file() and side.is_file() and model_path.is_file()):
        return None
    try:
        meta = json.loads(side.read_text())
    except json.JSONDecodeError:
        return None
    if meta.get("head_input") != "index":
        return None  # an older split (a conv head on copied patches): re-export to use one
    if meta.get("split_from_sha256") != hashlib.sha256(model_path.read_bytes()).hexdigest():
        return None
    return trunk


PRECISIONS = ("fp32", "int8")


def precision_path(model_path: Path, precision: str) -> Path:
    """The model file for ``precision``: ``x.onnx`` itself for fp32, ``x.int8.onnx`` (written
    by ``ride-vo export --int8``) for int8."""
    if precision not in PRECISIONS:
        raise InputError(f"precision {precision!r}: choose from {', '.join(PRECISIONS)}")
    if precision == "fp32" or model_path.name.endswith(".int8.onnx"):
        return model_path
    q = model_path.with_name(model_path.stem + ".int8.onnx")
    how = f"write it with `ride-vo export {model_path} --int8 IMAGES` (calibrated on frames of IMAGES)"
    if not q.is_file():  # exit 3, as for a missing fp32 model
        raise NotAvailableError(f"precision int8: {q} is missing; {how}")
    try:
        src = json.loads(q.with_suffix(".json").read_text())["quantization"]["calibration_frames"]
        want = src.get("source_sha256")
    except (OSError, KeyError, TypeError, json.JSONDecodeError):
        want = None  # an int8 copy written before the source was recorded
    if want is not None and model_path.is_file():
        import hashlib

        if hashlib.sha256(model_path.read_bytes()).hexdigest() != want:
            raise InputError(
                f"precision int8: {q} was quantised from another {model_path.name}; {how}"
            )
    return q


class NetworkCache:
    """One network pass shared by extractors that differ only in ``alignment``.

    Give the same instance to several :class:`RideExtractor` (``network_cache=``): an
    extractor that finds the same image, model file, precision and keypoint settings in the
    cache reuses the keypoints and raw descriptor fields, and only its group alignment runs.
    ``ride-vo eval --alignment argmax continuous`` uses one per learned method, so the two
    modes cost one network pass. Holds the last ``size`` images (a few MB each at 10,000
    keypoints); ``hits`` / ``misses`` count lookups."""

    def __init__(self, size: int = 4) -> None:
        self.size = int(size)
        self.hits = 0
        self.misses = 0
        self._entries: OrderedDict[tuple, tuple] = OrderedDict()

    def get(self, key: tuple) -> tuple | None:
        value = self._entries.get(key)
        if value is None:
            self.misses += 1
            return None
        self._entries.move_to_end(key)
        self.hits += 1
        return value

    def put(self, key: tuple, value: tuple) -> None:
        self._entries[key] = value
        self._entries.move_to_end(key)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)


class RideExtractor:
    """RIDE keypoints and descriptors from ``model_path`` (an ONNX file + JSON sidecar).

    max_keypoints: top-k (<= 0: all). input_size: None (native), int (longest side in px) or
    (w, h): the image is resized before the network and keypoints are scaled back.
    input_scale: instead of input_size, resize every image by this factor, so that images of
    different sizes (e.g. rolled copies on a grown canvas) keep one content scale.
    nms_radius: max-pool NMS radius in network-input px (0 = none, SiLK's default).
    subpixel: refine each keypoint by a parabola through its score neighbours
    (:func:`subpixel_offsets`; off by default, as in SiLK and the paper's evaluation).
    border_margin: extra network-input px dropped at each side beyond the ``border``
    (18 px) the network never sees. score_threshold: keep score > threshold. threads:
    onnxruntime intra-op threads, >= 1, or None for onnxruntime's default (one per physical
    core); 0 is refused, as by the classical extractors (to OpenCV it means no threading).
    providers: onnxruntime providers, a list or one name (default CUDA when available,
    else CPU). precision: ``"fp32"`` or ``"int8"`` (the statically quantised
    ``<name>.int8.onnx`` beside ``model_path``, see :func:`precision_path`).
    sparse_head: where ``<file>.trunk.onnx`` sits beside the chosen model file (written by
    ``ride-vo export --sparse-head``, :mod:`ride_vo.ride.onnx_split`), run that trunk
    densely and the descriptor head only at the kept keypoints (``<name>.head.onnx``):
    the same outputs to float rounding, without the head's dense cost (15 % of ride-t's
    MACs). False: the single dense graph.
    alignment: ``"argmax"`` (default: roll by the histogram's argmax, the paper's inference) or ``"continuous"`` (:func:`align_sparse`). A sidecar's "dense"
    layout is accepted too, with argmax alignment only: its graph outputs descriptors
    already aligned by the argmax, not the raw fields a continuous shift needs.
    network_cache: a :class:`NetworkCache` shared with other extractors of the same model
    (raw layouts only), so that one network pass serves several alignment modes.
    """

    def __init__(
        self,
        model_path: str | Path,
        max_keypoints: int = 10000,
        input_size: int | tuple[int, int] | None = None,
        input_scale: float | None = None,
        nms_radius: int = 0,
        subpixel: bool = False,
        border_margin: int = 0,
        score_threshold: float = 0.0,
        threads: int | None = None,
        providers: list[str] | None = None,
        alignment: str = "argmax",
        precision: str = "fp32",
        sparse_head: bool = True,
        network_cache: NetworkCache | None = None,
    ) -> None:
        # the options first: a wrong type is an InputError naming it, before the model loads
        max_keypoints = option_int("max_keypoints", max_keypoints)
        input_size = option_input_size(input_size)
        nms_radius = option_int("nms_radius", nms_radius)
        border_margin = option_int("border_margin", border_margin)
        score_threshold = option_number("score_threshold", score_threshold)
        threads = option_threads(threads)
        if isinstance(providers, str):
            providers = [providers]
        if providers is not None and not (
            isinstance(providers, list | tuple) and all(isinstance(p, str) for p in providers)
        ):
            raise InputError(
                f"providers: expected an onnxruntime provider name or a list of them, "
                f"got {providers!r}"
            )
        path = precision_path(Path(model_path), precision)
        if sparse_head and not path.name.endswith(".trunk.onnx"):
            path = sparse_head_split(path) or path
        self.model_path = path
        self.precision = precision
        self.meta = read_sidecar(self.model_path)
        if alignment not in ALIGNMENTS:
            raise InputError(f"alignment {alignment!r}: choose from {', '.join(ALIGNMENTS)}")
        raw_layout = "desc_raw" in self.meta["outputs"] or "trunk" in self.meta["outputs"]
        if alignment != "argmax" and not raw_layout:
            raise InputError(
                f"model {self.model_path}: alignment {alignment!r} needs the raw output layout "
                "(this graph outputs argmax-aligned descriptors; re-export with the raw layout)"
            )
        self.alignment = alignment
        if network_cache is not None and not isinstance(network_cache, NetworkCache):
            raise InputError(
                f"network_cache: expected a NetworkCache, not {type(network_cache).__name__}"
            )
        self.network_cache = network_cache if raw_layout else None
        self.session = make_session(self.model_path, threads, providers)
        self.head_session = None
        if "trunk" in self.meta["outputs"]:
            if self.meta.get("head_input") != "index":
                raise InputError(
                    f"model {self.model_path}: a trunk/head split of an older export (its "
                    "head takes copied patches); re-split it with `ride-vo export "
                    f"{self.meta.get('split_from', 'MODEL.onnx')}`"
                )
            # one thread: a small batched GEMM, and no idle pool threads to spin
            head = self.model_path.with_name(str(self.meta.get("head_model", "")))
            self.head_session = make_session(head, 1, providers)
            self.head_kernel = int(self.meta.get("head_kernel", 5))
        self.max_keypoints = max_keypoints or 0  # None or <= 0: all
        self.input_size = input_size
        self.input_scale = check_input_scale(input_scale, input_size)
        self.nms_radius = nms_radius or 0
        self.subpixel = bool(subpixel)
        self.border_margin = border_margin or 0
        self.score_threshold = score_threshold or 0.0
        self.border = int(self.meta["border"])
        self.group_order = int(self.meta["group_order"])
        self.equivariant = bool(self.meta.get("equivariant", self.group_order > 1))
        self.descriptor_dim = int(self.meta["descriptor_dim"])
        self.outputs = list(self.meta["outputs"])
        inp = self.meta["input"]
        self._scale = float(inp.get("scale", 1.0 / 255.0))
        self._mean = float(inp.get("mean", 0.0))
        self._std = float(inp.get("std", 1.0))
        self.name = str(self.meta.get("name", self.model_path.stem))

    def __repr__(self) -> str:
        return (
            f"RideExtractor({str(self.model_path)!r}, max_keypoints={self.max_keypoints}, "
            f"input_size={self.input_size}, input_scale={self.input_scale}, nms_radius={self.nms_radius}, "
            f"alignment={self.alignment!r})"
        )

    # -- steps, public so that benchmarks and tests can time or check each one ----------

    def preprocess(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
        """uint8 gray/BGR(A) image (checked as the classical extractors check theirs,
        :func:`ride_vo.features.base.to_gray_uint8`) -> (network input [1,1,h,w] float32,
        image (w,h), net (w,h))."""
        img = to_gray_uint8(image)
        h, w = img.shape
        nw, nh = self.network_size((w, h))
        if (nw, nh) != (w, h):
            interp = cv2.INTER_AREA if nw < w and nh < h else cv2.INTER_LINEAR
            img = cv2.resize(img, (nw, nh), interpolation=interp)
        x = img.astype(np.float32) * np.float32(self._scale)
        if self._mean != 0.0 or self._std != 1.0:
            x = (x - np.float32(self._mean)) / np.float32(self._std)
        return x[None, None], (w, h), (nw, nh)

    def network_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """The network input (w, h) for an image of ``image_size`` (w, h); an InputError
        when it is empty or too small for the network's border."""
        w, h = image_size
        if h == 0 or w == 0:
            raise InputError(f"image {w}x{h} is empty")
        nw, nh = net_input_size((w, h), self.input_size, self.input_scale)
        if nw <= 2 * self.border or nh <= 2 * self.border:
            raise InputError(
                f"image {w}x{h} (network input {nw}x{nh}) is too small for {self.name}: "
                f"needs more than {2 * self.border} px per side"
            )
        return nw, nh

    def run_network(self, x: np.ndarray) -> list[np.ndarray]:
        return self.session.run(None, {"image": x})

    def sparse_descriptors(
        self, trunk: np.ndarray, rows: np.ndarray, cols: np.ndarray
    ) -> np.ndarray:
        """Raw descriptor fields (N, C_D*G) at score-map pixels (rows, cols) from the trunk
        features [H'+k-1, W'+k-1, C] (channels last): the head graph gathers each pixel's
        k x k trunk window by flat index and applies the head as two matrix products
        (:mod:`ride_vo.ride.onnx_split`), the dense graph's head at those pixels to float
        rounding."""
        k = self.head_kernel
        if len(rows) == 0:
            return np.zeros((0, self.descriptor_dim), np.float32)
        dy, dx = np.divmod(np.arange(k * k), k)
        index = (rows[:, None] + dy) * trunk.shape[1] + (cols[:, None] + dx)
        feed = {"trunk": trunk[None], "index": index.astype(np.int64)}
        return self.head_session.run(None, feed)[0].reshape(len(rows), -1)

    def _cache_key(self, image: np.ndarray) -> tuple:
        img = np.ascontiguousarray(image)
        digest = hashlib.blake2b(img.data, digest_size=16).digest()
        settings = (str(self.model_path), self.precision, repr(self.input_size), self.input_scale,
                    self.max_keypoints, self.nms_radius, self.border_margin, self.score_threshold)  # fmt: skip
        return settings + (img.shape, img.dtype.str, digest)

    def _keypoints_and_raw(self, image: np.ndarray):
        """(score map, rows, cols, scores, raw fields or None, outputs, image size, net size):
        everything before the group alignment; from ``network_cache`` when it has them."""
        key = self._cache_key(image) if self.network_cache is not None else None
        if key is not None and (hit := self.network_cache.get(key)) is not None:
            return hit
        x, image_size, net_size = self.preprocess(image)
        outs = dict(zip(self.outputs, self.run_network(x)))
        score = outs["score"][0, 0]
        rows, cols, vals = select_keypoints(
            score, self.max_keypoints, self.nms_radius, self.border_margin, self.score_threshold
        )
        raw = None
        if "trunk" in outs:
            raw = self.sparse_descriptors(outs["trunk"][0], rows, cols)
        elif "desc_raw" in outs:
            raw = np.ascontiguousarray(outs["desc_raw"][0][:, rows, cols].T)  # (N, D)
        res = (score, rows, cols, vals, raw, outs, image_size, net_size)
        if key is not None:
            for a in (score, rows, cols, vals, raw):
                a.setflags(write=False)  # shared between extractors: read only
            self.network_cache.put(key, (score, rows, cols, vals, raw, {}, image_size, net_size))
        return res

    def __call__(self, image: np.ndarray) -> Features:
        """Features of a uint8 gray, BGR or BGRA image (:func:`to_gray_uint8`'s check).

        An empty image, or a uniform one (a single grey level: a black frame, a lens cap),
        gives no features, as SIFT, ORB and AKAZE give none: its score map is flat, and
        top-k of a flat map would be ``max_keypoints`` arbitrary pixels of one score, whose
        descriptors all look alike. The test is on the image, not the map:
        :func:`select_keypoints` keeps whole plateaus by design, and an untrained network's
        map can be flat on any image."""
        gray = to_gray_uint8(image)
        size = (gray.shape[1], gray.shape[0])
        if gray.size == 0:
            return Features.empty(self.descriptor_dim, size)
        self.network_size(size)  # too small: refused, uniform or not
        if gray.min() == gray.max():
            return Features.empty(self.descriptor_dim, size)
        score, rows, cols, vals, raw, outs, image_size, net_size = self._keypoints_and_raw(gray)
        if raw is not None:
            if self.equivariant:
                orient, desc = align_sparse(raw, self.group_order, self.alignment)
            else:
                orient, desc = None, l2_normalise(raw)
        else:
            desc = np.ascontiguousarray(outs["descriptors"][0][:, rows, cols].T, dtype=np.float32)
            orient = outs["orientation"][0][rows, cols] if self.equivariant else None
        if orient is None:
            ori = np.full(rows.shape, np.nan, np.float32)
        else:
            ori = (orient.astype(np.float32) * np.float32(360.0 / self.group_order)) % 360.0
        xy_net = np.stack([cols + self.border, rows + self.border], axis=1).astype(np.float32)
        if self.subpixel and len(rows):
            dx, dy = subpixel_offsets(score, rows, cols)
            xy_net += np.stack([dx, dy], axis=1)
        kps = xy_net if net_size == image_size else to_image_pixels(xy_net, net_size, image_size)
        return Features(
            kps.astype(np.float32),
            vals.astype(np.float32),
            desc.astype(np.float32, copy=False),
            ori.astype(np.float32),
            image_size,
        )


def default_threads() -> int | None:
    """RIDE_VO_THREADS from the environment, else None (onnxruntime's default)."""
    v = os.environ.get("RIDE_VO_THREADS")
    return int(v) if v else None


def extractor_info(ex: RideExtractor) -> dict[str, Any]:
    return {
        "model": str(ex.model_path),
        "name": ex.name,
        "descriptor_dim": ex.descriptor_dim,
        "border": ex.border,
        "alignment": ex.alignment,
        "providers": ex.session.get_providers(),
    }
