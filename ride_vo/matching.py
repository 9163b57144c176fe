"""Descriptor matching: mutual nearest neighbour, ratio test, dual-softmax; GMS filtering.

``match(f0, f1, method="mnn" | "ratio" | "dual_softmax", **options) -> (M, 2) int64``
index pairs (row i of f0, row j of f1), sorted by the f0 index. ``f0``/``f1`` are
:class:`ride_vo.features.base.Features` or raw (N, D) descriptor arrays.

Metrics: float descriptors are compared by cosine similarity (rows are L2-normalised
here, so unnormalised input is fine); the distance reported is the Euclidean distance of
the unit vectors, sqrt(2 - 2 cos), in [0, 2]. uint8 descriptors are packed bit strings
(ORB, AKAZE) compared by Hamming distance in bits. Dual-softmax on binary descriptors uses
the cosine of their +-1 bit vectors, 1 - 2 * hamming / bits.

Bad arguments (descriptor arrays that are not (N, D) numbers, mismatched descriptor
sizes or types, an unknown method or option, a non-numeric or out-of-range setting, match
indices outside the keypoints) raise :class:`MatchInputError`: an
:class:`ride_vo.errors.InputError` (the CLI's one-line message) that is also a ValueError.

Memory is bounded: the N0 x N1 score matrix is never formed; rows are processed in blocks
of about ``block_elements`` (default 2**23, ~32 MB of float32 per block), so 10000 x 10000
runs in a few hundred MB at most. Binary descriptors are compared exactly by
:mod:`ride_vo.hamming` (an int8 matrix product on onnxruntime; ties go to the lower index,
as numpy's argmax does).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np

from ride_vo import hamming
from ride_vo.errors import InputError
from ride_vo.features.base import Features

METHODS = ("mnn", "ratio", "dual_softmax")
DEFAULT_BLOCK_ELEMENTS = 1 << 23
# binary descriptors: blocks of ~4 MB of int32 products (524 rows against 2,000), which the
# row and column reductions read from cache: ~10 % less CPU per 2,000 x 2,000 ORB call than
# one block on the 2-core AVX2 machine (17 against 19 ms), the same matches
HAMMING_BLOCK_ELEMENTS = 1 << 20

__all__ = [
    "METHODS",
    "MatchInputError",
    "gms_filter",
    "match",
    "match_dual_softmax",
    "match_mnn",
    "match_ratio",
    "match_ratio_guided",
]


# ----------------------------------------------------------------------------- helpers


# SiLK's descriptor scale factor: its matcher sees 1.41 x the unit descriptors.
SILK_DESCRIPTOR_SCALE = 1.41


class MatchInputError(InputError, ValueError):
    """Bad arguments to a matcher: an InputError (the CLI says it in one line, exit 2) that
    is also the ValueError these errors were before."""


def _descriptors(f: Features | np.ndarray) -> np.ndarray:
    d = f.descriptors if isinstance(f, Features) else np.asarray(f)
    if d.dtype.kind not in "biuf":
        raise MatchInputError(
            f"descriptors must be a Features or an (N, D) array of numbers, got {_what(f)}"
        )
    if d.ndim != 2:
        raise MatchInputError(f"descriptors must be (N, D), got shape {d.shape}")
    return d


def _what(x: object) -> str:
    if isinstance(x, np.ndarray):
        return f"a {x.dtype} array of shape {x.shape}"
    return type(x).__name__


def _number(name: str, value: object, positive: bool = False) -> float:
    """``value`` as a float; a MatchInputError naming ``name`` when it is not a finite real
    number (or, with ``positive``, not > 0)."""
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )
    if not ok or not math.isfinite(value) or (positive and value <= 0):
        want = "a number > 0" if positive else "a finite number"
        raise MatchInputError(f"{name}: must be {want}, got {value!r}")
    return float(value)


def _features(f: object, name: str, what: str) -> Features:
    if not isinstance(f, Features):
        raise MatchInputError(
            f"{what}: {name} must be a Features (keypoints and image size), got {_what(f)}"
        )
    return f


def _check_matches(matches: object, n0: int, n1: int) -> np.ndarray:
    """``matches`` as (M, 2) int64 after checking it is that: integers, 0 <= i < n0 and
    0 <= j < n1 (n0, n1 the keypoints of each side); a MatchInputError otherwise."""
    m = np.asarray(matches)
    if m.size == 0:
        return np.zeros((0, 2), np.int64)
    if m.ndim != 2 or m.shape[1] != 2:
        raise MatchInputError(f"matches must be an (M, 2) array of indices, got shape {m.shape}")
    if m.dtype.kind not in "iu":
        raise MatchInputError(f"matches must be integer indices, got {m.dtype}")
    for side, col, n in ((0, m[:, 0], n0), (1, m[:, 1], n1)):
        lo, hi = int(col.min()), int(col.max())
        if lo < 0 or hi >= n:
            bad = lo if lo < 0 else hi
            raise MatchInputError(
                f"matches: index {bad} of f{side} is outside its {n} keypoints (0..{n - 1})"
            )
    return m.astype(np.int64, copy=False)


class _Metric:
    """Similarity blocks for one descriptor pair; larger similarity = better match.

    float: similarity = cosine. binary: similarity = -hamming (bits), computed exactly as
    (bits - <a, b>) / 2 with a, b in {-1, +1} (float32 integer arithmetic is exact here).
    """

    def __init__(self, d0: np.ndarray, d1: np.ndarray) -> None:
        if d0.shape[1] != d1.shape[1]:
            raise MatchInputError(f"descriptor sizes differ: {d0.shape[1]} vs {d1.shape[1]}")
        b0, b1 = d0.dtype == np.uint8, d1.dtype == np.uint8
        if b0 != b1:
            raise MatchInputError(f"cannot match {d0.dtype} descriptors against {d1.dtype}")
        self.binary = b0
        if self.binary:
            self.bits = 8 * d0.shape[1]
            self.a = _pm1(d0)
            self.b = _pm1(d1)
        else:
            self.a = _unit(d0)
            self.b = _unit(d1)
        self.bt = np.ascontiguousarray(self.b.T)

    @property
    def shape(self) -> tuple[int, int]:
        return self.a.shape[0], self.b.shape[0]

    def block(self, r0: int, r1: int) -> np.ndarray:
        dot = self.a[r0:r1] @ self.bt
        if self.binary:
            # -hamming = (<a, b> - bits) / 2
            dot -= self.bits
            dot *= 0.5
        return dot

    def cosine_block(self, r0: int, r1: int) -> np.ndarray:
        dot = self.a[r0:r1] @ self.bt
        if self.binary:
            dot *= 1.0 / self.bits
        return dot

    def distance(self, sim: np.ndarray) -> np.ndarray:
        """Similarity -> distance (Hamming bits, or Euclidean between unit vectors)."""
        if self.binary:
            return -sim
        return np.sqrt(np.maximum(2.0 - 2.0 * sim, 0.0))


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, np.float32)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.ascontiguousarray(d / np.maximum(n, 1e-12), dtype=np.float32)


def _pm1(d: np.ndarray) -> np.ndarray:
    bits = np.unpackbits(np.ascontiguousarray(d, np.uint8), axis=1).astype(np.float32)
    bits *= 2.0
    bits -= 1.0
    return bits


def _rows_per_block(n1: int, block_elements: int | None) -> int:
    return max(1, int(block_elements or DEFAULT_BLOCK_ELEMENTS) // max(n1, 1))


def _blocks(n0: int, n1: int, block_elements: int | None) -> Iterator[tuple[int, int]]:
    per = _rows_per_block(n1, block_elements)
    for r0 in range(0, n0, per):
        yield r0, min(n0, r0 + per)


def _hamming_knn(
    d0: np.ndarray,
    d1: np.ndarray,
    k: int,
    columns: bool = False,
    block_elements: int | None = None,
) -> Any:
    """:func:`ride_vo.hamming.knn` in row blocks of ``block_elements`` products
    (default :data:`HAMMING_BLOCK_ELEMENTS`)."""
    per = _rows_per_block(len(d1), block_elements or HAMMING_BLOCK_ELEMENTS)
    return hamming.knn(d0, d1, k, columns, rows_per_block=per)


def _is_binary(d0: np.ndarray, d1: np.ndarray) -> bool:
    return d0.dtype == np.uint8 and d1.dtype == np.uint8 and d0.shape[1] == d1.shape[1]


def _empty(return_scores: bool) -> Any:
    m = np.zeros((0, 2), np.int64)
    return (m, np.zeros(0, np.float32)) if return_scores else m


def _out(i: np.ndarray, j: np.ndarray, s: np.ndarray, return_scores: bool) -> Any:
    m = np.stack([i, j], axis=1).astype(np.int64).reshape(-1, 2)
    return (m, s.astype(np.float32)) if return_scores else m


def _update_columns(s: np.ndarray, r0: int, col_best: np.ndarray, col_arg: np.ndarray) -> None:
    """Running column max / argmax over row blocks; the first row wins ties, as a dense
    argmax would. Only the columns that improve are arg-maxed (argmax along axis 0 of a
    C-ordered block is several times slower than max)."""
    cm = s.max(0)
    better = np.flatnonzero(cm > col_best)
    if better.size == 0:
        return
    col_best[better] = cm[better]
    sub = s if better.size == s.shape[1] else s[:, better]
    # the first row of each column's max: argmax along rows of the transposed block is
    # ~3x faster than argmax along axis 0 (same result, ties included)
    col_arg[better] = cv2.transpose(np.ascontiguousarray(sub)).argmax(1) + r0


def _row_col_best(
    metric: _Metric, block_elements: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row argmax, row max and column argmax of the similarity, blockwise over rows."""
    n0, n1 = metric.shape
    row_arg = np.empty(n0, np.int64)
    row_max = np.empty(n0, np.float32)
    col_max = np.full(n1, -np.inf, np.float32)
    col_arg = np.zeros(n1, np.int64)
    for r0, r1 in _blocks(n0, n1, block_elements):
        s = metric.block(r0, r1)
        a = s.argmax(1)
        row_arg[r0:r1] = a
        row_max[r0:r1] = s[np.arange(r1 - r0), a]
        _update_columns(s, r0, col_max, col_arg)
    return row_arg, row_max, col_arg


# ----------------------------------------------------------------------------- matchers


def match_mnn(
    f0: Features | np.ndarray,
    f1: Features | np.ndarray,
    max_distance: float | None = None,
    return_scores: bool = False,
    block_elements: int | None = None,
) -> Any:
    """Mutual nearest neighbours; optional ``max_distance`` (Hamming bits for binary,
    Euclidean distance of unit vectors for float). Scores: the distances."""
    d0, d1 = _descriptors(f0), _descriptors(f1)
    if max_distance is not None:
        max_distance = _number("max_distance", max_distance)
    if _is_binary(d0, d1) and len(d0) and len(d1):
        # exact Hamming (ride_vo.hamming), the same pairs as the float path
        I, D, col_arg = _hamming_knn(d0, d1, 1, columns=True, block_elements=block_elements)
        row_arg, row_dist = I[:, 0], D[:, 0]
        i = np.flatnonzero(col_arg[row_arg] == np.arange(len(d0)))
        dist = row_dist[i]
        if max_distance is not None:
            ok = dist <= max_distance
            i, dist = i[ok], dist[ok]
        return _out(i, row_arg[i], dist, return_scores)
    metric = _Metric(d0, d1)
    n0, n1 = metric.shape
    if n0 == 0 or n1 == 0:
        return _empty(return_scores)
    row_arg, row_max, col_arg = _row_col_best(metric, block_elements)
    i = np.flatnonzero(col_arg[row_arg] == np.arange(n0))
    dist = metric.distance(row_max[i])
    if max_distance is not None:
        ok = dist <= max_distance
        i, dist = i[ok], dist[ok]
    return _out(i, row_arg[i], dist, return_scores)


def match_ratio(
    f0: Features | np.ndarray,
    f1: Features | np.ndarray,
    ratio: float = 0.8,
    mutual: bool = False,
    max_distance: float | None = None,
    return_scores: bool = False,
    block_elements: int | None = None,
) -> Any:
    """Lowe's ratio test: keep i -> nn(i) when d1 < ratio * d2 (distances as in the module
    docstring; strict, so a row with two equally near candidates is rejected). With one
    candidate only, d2 is infinite. ``mutual=True`` also requires nn(nn(i)) = i.
    Scores: the ratios d1 / d2."""
    d0_, d1_ = _descriptors(f0), _descriptors(f1)
    ratio = _number("ratio", ratio, positive=True)
    if max_distance is not None:
        max_distance = _number("max_distance", max_distance)
    if _is_binary(d0_, d1_) and len(d0_) and len(d1_):
        # the mutual check's reverse pass comes from the same distances
        idx, dist, *col = _hamming_knn(d0_, d1_, 2, columns=mutual, block_elements=block_elements)
        nn, d1, d2 = idx[:, 0], dist[:, 0], dist[:, 1]
        col_arg = col[0] if mutual else None
    else:
        nn, d1, d2, col_arg = _ratio_float(d0_, d1_, mutual, block_elements)
    if len(nn) == 0:
        return _empty(return_scores)
    n0 = len(nn)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(np.isinf(d2), 0.0, d1 / d2)
    ok = d1 < ratio * d2
    if mutual:
        ok &= col_arg[nn] == np.arange(n0)
    if max_distance is not None:
        ok &= d1 <= max_distance
    i = np.flatnonzero(ok)
    return _out(i, nn[i], r[i], return_scores)


def _ratio_float(
    d0: np.ndarray, d1: np.ndarray, mutual: bool, block_elements: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Nearest index, nearest and second distances per row (and the column argmax)."""
    metric = _Metric(d0, d1)
    n0, n1 = metric.shape
    if n0 == 0 or n1 == 0:
        z = np.zeros(0, np.float32)
        return np.zeros(0, np.int64), z, z, None
    nn = np.empty(n0, np.int64)
    d1 = np.empty(n0, np.float32)
    d2 = np.full(n0, np.inf, np.float32)
    col_max = np.full(n1, -np.inf, np.float32)
    col_arg = np.zeros(n1, np.int64)
    for r0, r1 in _blocks(n0, n1, block_elements):
        s = metric.block(r0, r1)
        if mutual:
            _update_columns(s, r0, col_max, col_arg)
        rows = np.arange(r1 - r0)
        best = s.argmax(1)  # two max passes: much faster than argpartition
        sb = s[rows, best]
        nn[r0:r1] = best
        d1[r0:r1] = metric.distance(sb)
        if n1 >= 2:
            s[rows, best] = -np.inf
            d2[r0:r1] = metric.distance(s.max(1))
    return nn, d1, d2, col_arg if mutual else None


def match_dual_softmax(
    f0: Features | np.ndarray,
    f1: Features | np.ndarray,
    temperature: float = 0.1,
    threshold: float = 0.9,
    return_scores: bool = False,
    block_elements: int | None = None,
    descriptor_scale: float = SILK_DESCRIPTOR_SCALE,
) -> Any:
    """Dual-softmax (SiLK, RIDE: temperature 0.1, threshold 0.9).

    S = descriptor_scale**2 * cosine similarity: SiLK (whose matcher RIDE uses) multiplies
    its L2-normalised descriptors by 1.41 before matching, so its temperature 0.1 acts on
    about 2 x cosine. With plain cosines (``descriptor_scale=1``) and 10,000 keypoints no
    pair can reach P > 0.9 (the row softmax alone spreads e^10 against 10^4 others).
    P = softmax_rows(S / t) * softmax_cols(S / t); keep (i, j) when
    j = argmax_j P[i], i = argmax_i P[:, j] and P[i, j] > threshold. Two blockwise passes:
    the first gives the row and column log-sum-exps, the second
    log P = 2 S / t - lse_row[i] - lse_col[j] and its row / column argmax. Scores: P of the kept pairs.
    """
    temperature = _number("temperature", temperature, positive=True)
    threshold = _number("threshold", threshold)
    descriptor_scale = _number("descriptor_scale", descriptor_scale, positive=True)
    metric = _Metric(_descriptors(f0), _descriptors(f1))
    n0, n1 = metric.shape
    if n0 == 0 or n1 == 0:
        return _empty(return_scores)
    inv_t = descriptor_scale**2 / temperature
    blocks = list(_blocks(n0, n1, block_elements))
    lse_row, lse_col = _dual_softmax_lse(metric, blocks, inv_t)
    row_arg = np.empty(n0, np.int64)
    row_best = np.empty(n0, np.float32)
    col_best = np.full(n1, -np.inf, np.float32)
    col_arg = np.zeros(n1, np.int64)
    for r0, r1 in blocks:
        lp = metric.cosine_block(r0, r1)  # -> log P, in place
        lp *= 2.0 * inv_t
        lp -= lse_row[r0:r1, None]
        lp -= lse_col[None, :]
        a = lp.argmax(1)
        row_arg[r0:r1] = a
        row_best[r0:r1] = lp[np.arange(r1 - r0), a]
        _update_columns(lp, r0, col_best, col_arg)
    p = np.exp(row_best)
    ok = (col_arg[row_arg] == np.arange(n0)) & (p > threshold)
    i = np.flatnonzero(ok)
    return _out(i, row_arg[i], p[i], return_scores)


def _dual_softmax_lse(
    metric: _Metric, blocks: list[tuple[int, int]], inv_t: float
) -> tuple[np.ndarray, np.ndarray]:
    """Row and column log-sum-exp of S / t (float32), one blockwise pass.

    Cosines lie in [-1, 1], so exp(S/t - 1/t) lies in [exp(-2/t), 1]: one exp per element
    with a fixed shift, exact up to float32 rounding, while 2/t < 80 (no underflow); for
    smaller temperatures the row max and an online, max-shifted column sum are used.
    """
    n0, n1 = metric.shape
    lse_row = np.empty(n0, np.float32)
    col_s = np.zeros(n1, np.float64)
    if 2.0 * inv_t < 80.0:
        for r0, r1 in blocks:
            e = metric.cosine_block(r0, r1)
            e -= 1.0
            e *= inv_t
            np.exp(e, out=e)
            lse_row[r0:r1] = np.log(e.sum(1, dtype=np.float64)) + inv_t
            col_s += e.sum(0, dtype=np.float64)
        return lse_row, (np.log(col_s) + inv_t).astype(np.float32)
    col_m = np.full(n1, -np.inf, np.float64)
    for r0, r1 in blocks:
        z = metric.cosine_block(r0, r1)
        z *= inv_t
        rm = z.max(1, keepdims=True)
        lse_row[r0:r1] = rm[:, 0] + np.log(np.exp(z - rm).sum(1, dtype=np.float64))
        new_m = np.maximum(col_m, z.max(0).astype(np.float64))
        z -= new_m[None, :].astype(np.float32)
        np.exp(z, out=z)
        col_s = col_s * np.exp(col_m - new_m) + z.sum(0, dtype=np.float64)
        col_m = new_m
    return lse_row, (col_m + np.log(col_s)).astype(np.float32)


def match_ratio_guided(
    f0: Features,
    f1: Features,
    pred0: np.ndarray,
    cell_px: float,
    ratio: float = 0.8,
    mutual: bool = False,
    return_scores: bool = False,
) -> Any:
    """Lowe's ratio test (as :func:`match_ratio`) over the candidates near a prediction.

    ``pred0`` (N0, 2): where each keypoint of f0 is expected in f1's image (pixels; NaN
    rows get no match). The image is cut into square cells of ``cell_px``; row i is
    compared with f1's keypoints in the 3 x 3 cells around the cell of ``pred0[i]``, so
    every keypoint within ``cell_px`` of the prediction (either axis) is a candidate, and
    none beyond ``2 * cell_px``. Nearest and second-nearest distances are taken over those
    candidates; ``mutual=True`` asks that row i also be the nearest of f0's rows whose
    candidates include nn(i) (the relation is symmetric). Ties go to the lower index, as in
    the brute-force matchers. With cells larger than the image this is :func:`match_ratio`.
    ``f0`` may be raw descriptors; ``f1`` needs its keypoints (a Features).
    """
    d0, d1 = _descriptors(f0), _descriptors(f1)
    f1 = _features(f1, "f1", "match_ratio_guided")
    n0, n1 = len(d0), len(d1)
    cell_px = _number("cell_px", cell_px, positive=True)
    ratio = _number("ratio", ratio, positive=True)
    pred = np.asarray(pred0)
    if pred.shape != (n0, 2) or pred.dtype.kind not in "iuf":
        raise MatchInputError(
            f"pred0 must be ({n0}, 2) numbers, one predicted (x, y) per row of f0, "
            f"got {_what(pred)}"
        )
    pred0 = pred.astype(np.float64)
    if n0 == 0 or n1 == 0:
        return _empty(return_scores)
    ok0 = np.isfinite(pred0).all(1)
    c0 = np.full((n0, 2), np.iinfo(np.int32).min // 2, np.int64)
    c0[ok0] = np.floor(pred0[ok0] / cell_px).astype(np.int64)
    kp1 = np.asarray(f1.keypoints, np.float64)
    ok1 = np.isfinite(kp1).all(1)
    c1 = np.full((n1, 2), np.iinfo(np.int32).max // 2, np.int64)  # far from every c0
    c1[ok1] = np.floor(kp1[ok1] / cell_px).astype(np.int64)
    near = _NearCells(d0, d1)
    nn = np.zeros(n0, np.int64)
    best = np.full(n0, np.inf, np.float32)
    second = np.full(n0, np.inf, np.float32)
    for rows, cols in _cell_groups(c0, c1, np.flatnonzero(ok0)):
        j, b, s2 = near.two_nearest(rows, cols)
        nn[rows], best[rows], second[rows] = j, b, s2
    ok = np.isfinite(best) & (best < ratio * second)
    if mutual:  # nearest row of each column that a passing row chose
        cand = np.unique(nn[ok])
        col_arg = np.full(n1, -1, np.int64)
        for cols, rows in _cell_groups(c1, c0, cand):
            col_arg[cols] = near.nearest_row(cols, rows)
        ok &= col_arg[nn] == np.arange(n0)
    i = np.flatnonzero(ok)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(np.isinf(second), 0.0, best / second)
    return _out(i, nn[i], r[i], return_scores)


def _cell_groups(
    ca: np.ndarray, cb: np.ndarray, subset: np.ndarray
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """For each cell of ``ca`` among the rows ``subset``: those rows, and the rows of ``cb``
    in the 3 x 3 cells around it (both ascending)."""
    if len(subset) == 0:
        return
    cells, inv = np.unique(ca[subset], axis=0, return_inverse=True)
    order = np.argsort(inv.reshape(-1), kind="stable")
    bounds = np.searchsorted(inv.reshape(-1)[order], np.arange(len(cells) + 1))
    for k, (cx, cy) in enumerate(cells):
        rows = subset[order[bounds[k] : bounds[k + 1]]]
        cols = np.flatnonzero((np.abs(cb[:, 0] - cx) <= 1) & (np.abs(cb[:, 1] - cy) <= 1))
        if len(cols):
            yield rows, cols


class _NearCells:
    """Distances between selected rows of two descriptor sets (Hamming bits for binary,
    Euclidean between unit vectors for float), for :func:`match_ratio_guided`."""

    def __init__(self, d0: np.ndarray, d1: np.ndarray) -> None:
        self.binary = _is_binary(d0, d1)
        if self.binary:
            self.a, self.b = np.ascontiguousarray(d0), np.ascontiguousarray(d1)
        else:
            m = _Metric(d0, d1)
            self.a, self.b = m.a, m.b

    def two_nearest(
        self, rows: np.ndarray, cols: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per row: the nearest column (an index of the full set), its distance and the
        second-nearest distance (inf with one candidate)."""
        if self.binary:
            I, D = _hamming_knn(self.a[rows], self.b[cols], 2)
            return cols[I[:, 0]], D[:, 0], D[:, 1]
        s = self.a[rows] @ self.b[cols].T
        k = np.arange(len(rows))
        j = s.argmax(1)
        sb = s[k, j].copy()
        s[k, j] = -np.inf
        s2 = s.max(1) if len(cols) >= 2 else np.full(len(rows), -np.inf, np.float32)
        d = lambda v: np.sqrt(np.maximum(2.0 - 2.0 * v, 0.0)).astype(np.float32)  # noqa: E731
        return cols[j], d(sb), np.where(np.isfinite(s2), d(s2), np.inf).astype(np.float32)

    def nearest_row(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Per column: its nearest row among ``rows`` (an index of the full set)."""
        if self.binary:
            return rows[_hamming_knn(self.b[cols], self.a[rows], 1)[0][:, 0]]
        return rows[(self.b[cols] @ self.a[rows].T).argmax(1)]


_MATCHERS = {"mnn": match_mnn, "ratio": match_ratio, "dual_softmax": match_dual_softmax}


def match(
    f0: Features | np.ndarray,
    f1: Features | np.ndarray,
    method: str = "mnn",
    **options: Any,
) -> Any:
    """(M, 2) int64 index pairs matching f0's rows to f1's; see the module docstring.

    Options by method: mnn (max_distance), ratio (ratio=0.8, mutual=False, max_distance),
    dual_softmax (temperature=0.1, threshold=0.9); all take return_scores=False (then a
    tuple (matches, scores)) and block_elements (memory bound, elements per block).
    """
    key = method.lower().replace("-", "_") if isinstance(method, str) else None
    if key not in _MATCHERS:
        raise MatchInputError(
            f"unknown matching method {method!r}; choose from {', '.join(METHODS)}"
        )
    fn = _MATCHERS[key]
    try:
        inspect.signature(fn).bind(f0, f1, **options)
    except TypeError as e:  # an option this method does not take
        raise MatchInputError(f"matching method {key}: {e}") from None
    return fn(f0, f1, **options)


# ----------------------------------------------------------------------------- GMS


def gms_filter(
    f0: Features,
    f1: Features,
    matches: np.ndarray,
    with_rotation: bool = False,
    with_scale: bool = False,
    threshold_factor: float = 6.0,
) -> np.ndarray:
    """Keep the matches that GMS (grid-based motion statistics, OpenCV contrib
    ``cv2.xfeatures2d.matchGMS``) finds consistent with their neighbours' motion.

    Uses the keypoints and image sizes (``Features.image_size``) of f0 and f1. GMS needs
    many matches (thousands) to be meaningful; ``with_rotation`` / ``with_scale`` enable its
    rotation / scale grid hypotheses. Returns the kept rows of ``matches`` in their order.
    ``matches`` must be (M, 2) integer indices into f0's and f1's keypoints (checked before
    OpenCV sees them: it does not check them itself).
    """
    f0 = _features(f0, "f0", "gms_filter")
    f1 = _features(f1, "f1", "gms_filter")
    matches = _check_matches(matches, len(f0.keypoints), len(f1.keypoints))
    threshold_factor = _number("threshold_factor", threshold_factor, positive=True)
    if len(matches) == 0:
        return matches
    kp0 = [cv2.KeyPoint(float(x), float(y), 1.0) for x, y in f0.keypoints]
    kp1 = [cv2.KeyPoint(float(x), float(y), 1.0) for x, y in f1.keypoints]
    dm = [cv2.DMatch(int(i), int(j), 0.0) for i, j in matches]
    kept = cv2.xfeatures2d.matchGMS(
        tuple(int(v) for v in f0.image_size),
        tuple(int(v) for v in f1.image_size),
        kp0,
        kp1,
        dm,
        withRotation=bool(with_rotation),
        withScale=bool(with_scale),
        thresholdFactor=float(threshold_factor),
    )
    pairs = {(m.queryIdx, m.trainIdx) for m in kept}
    keep = np.array([(int(i), int(j)) in pairs for i, j in matches], bool)
    return matches[keep]
