"""Matchers with known answers: MNN, ratio test, dual-softmax, blockwise == dense, GMS."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from ride_vo.features.base import Features
from ride_vo.matching import gms_filter, match, match_ratio_guided


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def random_float(n: int, d: int = 64, seed: int = 0) -> np.ndarray:
    return unit(np.random.default_rng(seed).standard_normal((n, d)))


def random_binary(n: int, nbytes: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, nbytes), dtype=np.uint8)


def hamming_dense(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x = np.unpackbits(a, axis=1)[:, None, :] != np.unpackbits(b, axis=1)[None, :, :]
    return x.sum(2)


def as_features(desc: np.ndarray, kp: np.ndarray | None = None, size=(640, 480)) -> Features:
    n = len(desc)
    if kp is None:
        kp = np.zeros((n, 2), np.float32)
    return Features(
        kp.astype(np.float32), np.ones(n, np.float32), desc, np.full(n, np.nan, np.float32), size
    )


@pytest.mark.parametrize("method", ["mnn", "ratio", "dual_softmax"])
@pytest.mark.parametrize("kind", ["float", "binary"])
def test_permutation_is_recovered(method: str, kind: str) -> None:
    n = 300
    d0 = random_float(n) if kind == "float" else random_binary(n)
    perm = np.random.default_rng(1).permutation(n)
    d1 = d0[perm]  # d1[k] = d0[perm[k]]  ->  d0[i] matches d1[argsort(perm)[i]]
    m = match(d0, d1, method)
    assert m.dtype == np.int64 and m.shape == (n, 2)
    np.testing.assert_array_equal(m[:, 0], np.arange(n))
    np.testing.assert_array_equal(m[:, 1], np.argsort(perm))
    # same through Features
    np.testing.assert_array_equal(match(as_features(d0), as_features(d1), method), m)


def test_noisy_permutation_float_with_distractors() -> None:
    rng = np.random.default_rng(2)
    n = 200
    d0 = random_float(n, seed=3)
    perm = rng.permutation(n)
    d1 = unit(d0[perm] + 0.05 * rng.standard_normal(d0.shape))
    d1 = np.concatenate([d1, random_float(100, seed=4)])  # unmatched extras in image 1
    for method, opts in (("mnn", {}), ("ratio", {}), ("dual_softmax", {"threshold": 0.5})):
        m = match(d0, d1, method, **opts)
        assert len(m) == n, method
        np.testing.assert_array_equal(m[:, 1], np.argsort(perm))
    # at the paper's threshold 0.9 on plain cosines dual-softmax keeps fewer, all right;
    # with SiLK's descriptor scale (the default) it keeps every true pair and no extra
    m = match(d0, d1, "dual_softmax", descriptor_scale=1.0)
    assert 0 < len(m) < n
    np.testing.assert_array_equal(m[:, 1], np.argsort(perm)[m[:, 0]])
    m = match(d0, d1, "dual_softmax")
    assert len(m) == n
    np.testing.assert_array_equal(m[:, 1], np.argsort(perm))


def test_mnn_rejects_non_mutual() -> None:
    # rows 0 and 1 both prefer column 0, which prefers row 0: row 1 gets nothing
    d0 = unit(np.array([[1.0, 0.0, 0.0], [0.9, 0.1, 0.0], [0.0, 0.0, 1.0]]))
    d1 = unit(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]))
    m, dist = match(d0, d1, "mnn", return_scores=True)
    np.testing.assert_array_equal(m, [[0, 0], [2, 1]])
    np.testing.assert_allclose(dist, [0.0, np.sqrt(2 - 2 / np.sqrt(2))], atol=1e-6)
    m = match(d0, d1, "mnn", max_distance=0.1)
    np.testing.assert_array_equal(m, [[0, 0]])


def test_ratio_rejects_ambiguous_rows() -> None:
    base = random_float(50, seed=5)
    d1 = base.copy()
    d0 = base.copy()
    # row 7 of d0 sits exactly half-way between d1[7] and d1[8]: ratio 1, rejected
    d0[7] = unit((base[7] + base[8])[None])[0]
    m, r = match(d0, d1, "ratio", return_scores=True)
    assert 7 not in m[:, 0]
    assert len(m) == 49
    np.testing.assert_array_equal(m[:, 0], m[:, 1])
    np.testing.assert_allclose(r, 0.0, atol=1e-3)
    # a row whose two nearest distances have ratio 0.75 passes at 0.8 and fails at 0.7
    e = np.eye(4, dtype=np.float32)
    q = unit(np.array([[1.0, 0.0, 0.0, 0.0]]))
    c = np.stack([e[0] * 0.6 + e[1] * 0.8, e[0] * 0.28 + e[2] * 0.96])  # cos 0.6 and 0.28
    d_1, d_2 = np.sqrt(2 - 2 * 0.6), np.sqrt(2 - 2 * 0.28)  # 0.894 and 1.2
    assert abs(d_1 / d_2 - 0.745) < 1e-3
    assert len(match(q, c, "ratio", ratio=0.8)) == 1
    assert len(match(q, c, "ratio", ratio=0.7)) == 0


def test_ratio_binary_uses_hamming() -> None:
    a = np.zeros((1, 4), np.uint8)
    b = np.zeros((3, 4), np.uint8)
    b[0, 0] = 0b00000111  # 3 bits away
    b[1, 0] = 0b11111000  # 5 bits away
    b[2] = 255  # 32 bits away
    m, r = match(a, b, "ratio", ratio=0.8, return_scores=True)
    np.testing.assert_array_equal(m, [[0, 0]])
    np.testing.assert_allclose(r, [3 / 5])
    assert len(match(a, b, "ratio", ratio=0.6)) == 0
    m, dist = match(a, b, "mnn", return_scores=True)
    np.testing.assert_array_equal(m, [[0, 0]])
    np.testing.assert_array_equal(dist, [3])


def test_ratio_single_candidate_and_mutual() -> None:
    d0 = random_float(5, seed=6)
    m = match(d0, d0[2:3], "ratio")  # one candidate: d2 = inf, every row passes
    np.testing.assert_array_equal(m, np.stack([np.arange(5), np.zeros(5, int)], 1))
    m = match(d0, d0[2:3], "ratio", mutual=True)
    np.testing.assert_array_equal(m, [[2, 0]])


def test_dual_softmax_threshold() -> None:
    # two 2-d unit rows at angle a: S = [[1, c], [c, 1]], P_00 = (1 / (1 + e^{(c-1)/t}))^2
    for c in (0.9, 0.5):
        d = np.array([[1.0, 0.0], [c, np.sqrt(1 - c * c)]], np.float32)
        p = (1.0 / (1.0 + np.exp((c - 1.0) / 0.1))) ** 2
        m, s = match(d, d, "dual_softmax", return_scores=True, descriptor_scale=1.0)
        if p > 0.9:
            np.testing.assert_array_equal(m, [[0, 0], [1, 1]])
            np.testing.assert_allclose(s, [p, p], rtol=1e-5)
        else:
            assert len(m) == 0
        m, s = match(d, d, "dual_softmax", threshold=0.0, return_scores=True, descriptor_scale=1.0)
        np.testing.assert_allclose(s, [p, p], rtol=1e-5)
    # c = 0.9: P = 0.071 (rejected at 0.9), c = 0.5: P = 0.987 (kept)
    d = np.array([[1.0, 0.0], [0.5, np.sqrt(0.75)]], np.float32)
    assert len(match(d, d, "dual_softmax", descriptor_scale=1.0)) == 2
    assert len(match(d, d, "dual_softmax", temperature=1.0, descriptor_scale=1.0)) == 0


def test_dual_softmax_descriptor_scale_is_silk_convention() -> None:
    # default S = 1.41^2 cos: the same as plain cosines at temperature 0.1 / 1.41^2
    rng = np.random.default_rng(3)
    d0 = random_float(3000, 64, seed=4)
    d1 = unit(d0 + 0.02 * rng.standard_normal(d0.shape))
    m, s = match(d0, d1, "dual_softmax", return_scores=True)
    m2, s2 = match(
        d0, d1, "dual_softmax", return_scores=True, temperature=0.1 / 1.41**2, descriptor_scale=1.0
    )
    np.testing.assert_array_equal(m, m2)
    np.testing.assert_allclose(s, s2, rtol=1e-4)
    # with SiLK's scale the paper's settings keep nearly every true pair of 3000 keypoints ...
    assert len(m) > 2900 and np.all(m[:, 0] == m[:, 1])
    # ... which plain cosines at temperature 0.1 cannot: P <= ~0.6 with this many rows
    assert len(match(d0, d1, "dual_softmax", descriptor_scale=1.0)) < 100


def dense_dual_softmax(d0: np.ndarray, d1: np.ndarray, t: float, thr: float) -> np.ndarray:
    s = unit(d0) @ unit(d1).T * 1.41**2 / t  # SiLK's descriptor scale (the default)
    a = np.exp(s - s.max(1, keepdims=True))
    b = np.exp(s - s.max(0, keepdims=True))
    p = a / a.sum(1, keepdims=True) * (b / b.sum(0, keepdims=True))
    j = p.argmax(1)
    i = np.flatnonzero((p.argmax(0)[j] == np.arange(len(d0))) & (p[np.arange(len(d0)), j] > thr))
    return np.stack([i, j[i]], 1)


@pytest.mark.parametrize("kind", ["float", "binary"])
def test_blockwise_equals_dense(kind: str) -> None:
    rng = np.random.default_rng(7)
    n0, n1 = 700, 500
    if kind == "float":
        d0 = random_float(n0, 32, seed=8)
        src = d0[rng.choice(n0, n1, replace=False)]
        d1 = unit(src + 0.12 * rng.standard_normal(src.shape))
        sim = d0 @ d1.T
    else:
        d0 = random_binary(n0, 8, seed=8)
        d1 = d0[rng.choice(n0, n1, replace=False)].copy()
        flip = rng.integers(0, 256, d1.shape, dtype=np.uint8) & rng.integers(
            0, 256, d1.shape, dtype=np.uint8
        )
        d1 ^= flip & np.uint8(0b00100101)
        sim = -hamming_dense(d0, d1).astype(np.float64)
    # dense references
    j = sim.argmax(1)
    i = np.flatnonzero(sim.argmax(0)[j] == np.arange(n0))
    mnn_ref = np.stack([i, j[i]], 1)
    top = np.sort(sim, axis=1)
    if kind == "float":
        dist = np.sqrt(np.maximum(2 - 2 * top, 0))
        d_1, d_2 = dist[:, -1], dist[:, -2]
    else:
        d_1, d_2 = -top[:, -1], -top[:, -2]
    ok = np.flatnonzero(d_1 < 0.8 * d_2)
    ratio_ref = np.stack([ok, sim.argmax(1)[ok]], 1)
    mutual = ok[sim.argmax(0)[sim.argmax(1)[ok]] == ok]
    mutual_ref = np.stack([mutual, sim.argmax(1)[mutual]], 1)
    for block in (None, 1, 37, 5000, 10**9):
        m = match(d0, d1, "mnn", block_elements=block)
        np.testing.assert_array_equal(m, mnn_ref)
        m = match(d0, d1, "ratio", block_elements=block)
        np.testing.assert_array_equal(m, ratio_ref)
        m = match(d0, d1, "ratio", mutual=True, block_elements=block)
        np.testing.assert_array_equal(m, mutual_ref)
    assert len(mnn_ref) > 50 and len(mutual_ref) > 20  # not vacuous
    assert len(mutual_ref) < len(ratio_ref) or len(mnn_ref) < n0
    if kind == "float":
        ref = dense_dual_softmax(d0, d1, 0.1, 0.5)
        assert len(ref) > 50
        for block in (None, 1, 37000, 10**9):
            m = match(d0, d1, "dual_softmax", threshold=0.5, block_elements=block)
            np.testing.assert_array_equal(m, ref)


def test_hamming_exact_against_popcount() -> None:
    a, b = random_binary(40, 61, seed=9), random_binary(30, 61, seed=10)
    h = hamming_dense(a, b)
    m, dist = match(a, b, "mnn", return_scores=True)
    np.testing.assert_array_equal(dist, h[m[:, 0], m[:, 1]])
    np.testing.assert_array_equal(m[:, 1], h.argmin(1)[m[:, 0]])


def test_empty_and_mismatched_inputs() -> None:
    a = random_float(5)
    for method in ("mnn", "ratio", "dual_softmax"):
        assert match(a, a[:0], method).shape == (0, 2)
        assert match(a[:0], a, method).shape == (0, 2)
        m, s = match(a[:0], a, method, return_scores=True)
        assert m.shape == (0, 2) and s.shape == (0,)
    with pytest.raises(ValueError, match="sizes"):
        match(a, random_float(5, d=32))
    with pytest.raises(ValueError, match="uint8"):
        match(a, random_binary(5, 64))
    with pytest.raises(ValueError, match="method"):
        match(a, a, "nope")


def test_gms_keeps_consistent_motion_drops_outliers() -> None:
    rng = np.random.default_rng(11)
    w, h = 640, 480
    n_in, n_out = 3000, 600
    kp0 = rng.uniform([0, 0], [w - 1, h - 1], (n_in + n_out, 2))
    kp1 = kp0 + np.array([12.0, -7.0])  # one consistent translation ...
    kp1[n_in:] = rng.uniform([0, 0], [w - 1, h - 1], (n_out, 2))  # ... and random outliers
    kp1 = np.clip(kp1, 0, [w - 1, h - 1])
    desc = np.zeros((n_in + n_out, 1), np.float32)
    f0, f1 = as_features(desc, kp0, (w, h)), as_features(desc, kp1, (w, h))
    matches = np.stack([np.arange(n_in + n_out)] * 2, 1)
    kept = gms_filter(f0, f1, matches)
    is_in = kept[:, 0] < n_in
    recall = is_in.sum() / n_in
    precision = is_in.mean()
    # measured with this seed: 2885 kept, recall 0.96, precision 0.998
    assert recall > 0.8, recall
    assert precision > 0.97, precision
    assert gms_filter(f0, f1, matches[:0]).shape == (0, 2)


@pytest.mark.parametrize("binary", [True, False])
def test_guided_ratio_with_cells_larger_than_the_image_is_the_ratio_test(binary: bool) -> None:
    rng = np.random.default_rng(11)
    if binary:
        d0, d1 = random_binary(300, seed=1), random_binary(280, seed=2)
        d1[:100] = d0[:100] ^ (rng.random((100, 32)) < 0.05) * np.uint8(1)  # near copies
    else:
        d0, d1 = random_float(300, seed=1), random_float(280, seed=2)
        d1[:100] = unit(d0[:100] + 0.1 * rng.standard_normal((100, 64)))
    kp0 = rng.uniform(0, 640, (300, 2))
    kp1 = rng.uniform(0, 640, (280, 2))
    f0, f1 = as_features(d0, kp0), as_features(d1, kp1)
    for mutual in (False, True):
        ref, r_ref = match(f0, f1, "ratio", ratio=0.85, mutual=mutual, return_scores=True)
        m, r = match_ratio_guided(f0, f1, kp0, 1e9, ratio=0.85, mutual=mutual, return_scores=True)
        np.testing.assert_array_equal(m, ref)
        np.testing.assert_allclose(r, r_ref, rtol=1e-6)


def test_guided_ratio_only_looks_near_the_prediction() -> None:
    d = random_binary(3, seed=4)
    # candidate 0 is the exact copy of row 0 but far from its prediction; 1 is near and
    # 2 bits off; 2 is near and random
    d1 = np.stack([d[0], d[0] ^ np.uint8(3), d[2]])
    kp1 = np.array([[600.0, 400.0], [50.0, 50.0], [60.0, 40.0]])
    f0 = as_features(d[:1], np.array([[0.0, 0.0]]))
    f1 = as_features(d1, kp1)
    np.testing.assert_array_equal(match(f0, f1, "ratio", ratio=0.8), [[0, 0]])
    # cells of 32 px: the prediction (52, 48) sees kp1[1] and kp1[2], not kp1[0]
    m = match_ratio_guided(f0, f1, np.array([[52.0, 48.0]]), 32, ratio=0.8, mutual=True)
    np.testing.assert_array_equal(m, [[0, 1]])
    # no prediction: no match
    assert len(match_ratio_guided(f0, f1, np.array([[np.nan, np.nan]]), 32, ratio=0.8)) == 0


def test_bad_matcher_arguments_are_input_errors() -> None:
    """Input-caused errors are InputErrors (the CLI's one-line message, exit 2), and still
    ValueErrors for callers that caught those."""
    from ride_vo.errors import InputError

    a, b = random_float(5), random_binary(5)
    with pytest.raises(InputError, match="sizes differ: 64 vs 32") as e:
        match(a, random_float(5, d=32))
    assert isinstance(e.value, ValueError)
    with pytest.raises(InputError, match="choose from mnn, ratio"):
        match(a, a, method=None)
    with pytest.raises(InputError, match="bogus"):
        match(a, a, "mnn", bogus=1)
    with pytest.raises(InputError, match="ratio: must be a number > 0, got 'a'"):
        match(a, a, "ratio", ratio="a")
    with pytest.raises(InputError, match="ratio"):
        match(b, b, "ratio", ratio=float("nan"))
    with pytest.raises(InputError, match="temperature"):
        match(a, a, "dual_softmax", temperature=0)
    with pytest.raises(InputError, match="descriptor_scale"):
        match(a[:0], a, "dual_softmax", descriptor_scale=-1)  # checked before the empty case
    with pytest.raises(InputError, match="max_distance"):
        match(a, a, max_distance="x")
    with pytest.raises(InputError, match="array of numbers, got NoneType"):
        match(None, a)
    with pytest.raises(InputError, match="complex"):
        match(a.astype(complex), a)


def test_gms_checks_matches_before_opencv() -> None:
    """An index outside the keypoints crashed OpenCV's matchGMS (segfault); negative ones
    quietly gave nothing. Both are refused, as are non-integer or mis-shaped matches and raw
    descriptor arrays (GMS needs keypoints and image sizes)."""
    from ride_vo.errors import InputError

    kp = np.random.default_rng(0).uniform(0, 100, (10, 2))
    f0 = as_features(random_binary(10), kp, size=(100, 100))
    f1 = as_features(random_binary(12), kp[:8], size=(100, 100))  # 8 keypoints
    ok = np.array([[0, 0], [9, 7]])
    assert gms_filter(f0, f1, ok).shape[1] == 2
    assert gms_filter(f0, f1, np.zeros((0, 2), np.int64)).shape == (0, 2)
    for bad, msg in [
        (ok + 100000, "index 100009 of f0 is outside its 10 keypoints"),
        (np.array([[0, 8]]), "index 8 of f1 is outside its 8 keypoints"),
        (-np.ones((5, 2), int), "index -1 of f0"),
        (ok.astype(float), "integer indices, got float64"),
        (np.arange(7), r"\(M, 2\) array of indices, got shape \(7,\)"),
    ]:
        with pytest.raises(InputError, match=msg):
            gms_filter(f0, f1, bad)
    with pytest.raises(InputError, match="gms_filter: f0 must be a Features"):
        gms_filter(f0.descriptors, f1, ok)
    with pytest.raises(InputError, match="threshold_factor"):
        gms_filter(f0, f1, ok, threshold_factor="x")


def test_guided_ratio_checks_pred0_and_cell_px() -> None:
    from ride_vo.errors import InputError

    kp = np.random.default_rng(1).uniform(0, 100, (6, 2))
    f0, f1 = as_features(random_binary(6), kp), as_features(random_binary(6, seed=1), kp)
    assert match_ratio_guided(f0, f1, kp, 16).shape[1] == 2
    for cell in (0, -5, float("nan"), "8"):
        with pytest.raises(InputError, match="cell_px: must be a number > 0"):
            match_ratio_guided(f0, f1, kp, cell)
    with pytest.raises(InputError, match=r"pred0 must be \(6, 2\).*shape \(3, 2\)"):
        match_ratio_guided(f0, f1, kp[:3], 16)
    with pytest.raises(InputError, match="pred0"):
        match_ratio_guided(f0, f1, kp.reshape(-1), 16)
    with pytest.raises(InputError, match="f1 must be a Features"):
        match_ratio_guided(f0, f1.descriptors, kp, 16)
    # keypoints of f1 at NaN are never candidates (and give no cast warning)
    nan1 = as_features(f1.descriptors, np.full((6, 2), np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(match_ratio_guided(f0, nan1, kp, 16, mutual=True)) == 0
