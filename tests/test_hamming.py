"""Exact Hamming nearest neighbours on onnxruntime (ride_vo.hamming) against brute force."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ride_vo import hamming


def _dense(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x = np.unpackbits(a, axis=1).astype(np.int64)
    y = np.unpackbits(b, axis=1).astype(np.int64)
    return (x[:, None, :] != y[None, :, :]).sum(2)


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("rows_per_block", [1, 7, 4096])
def test_knn_equals_brute_force_with_ties(k: int, rows_per_block: int) -> None:
    rng = np.random.default_rng(3)
    # 2-byte strings: 300 x 200 pairs over 17 possible distances, so ties are everywhere
    a = rng.integers(0, 256, (300, 2), dtype=np.uint8)
    b = rng.integers(0, 256, (200, 2), dtype=np.uint8)
    h = _dense(a, b)
    idx, dist, col = hamming.knn(a, b, k, columns=True, rows_per_block=rows_per_block)
    order = np.argsort(h, axis=1, kind="stable")[:, :k]  # ascending, lower index on ties
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_array_equal(dist, np.take_along_axis(h, order, 1).astype(np.float32))
    np.testing.assert_array_equal(col, h.argmin(0))  # first row on ties
    assert (np.sort(h, 1)[:, 0] == np.sort(h, 1)[:, 1]).mean() > 0.3  # ties were tested
    idx2, dist2 = hamming.knn(a, b, k, rows_per_block=rows_per_block)
    np.testing.assert_array_equal(idx2, idx)
    np.testing.assert_array_equal(dist2, dist)


def test_knn_pads_when_fewer_columns_than_k_and_handles_empty_sets() -> None:
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (1, 32), dtype=np.uint8)
    idx, dist = hamming.knn(a, b, 2)
    assert idx.shape == (5, 2) and np.all(idx[:, 0] == 0)
    np.testing.assert_array_equal(dist[:, 0], _dense(a, b)[:, 0].astype(np.float32))
    assert np.all(np.isinf(dist[:, 1]))
    idx, dist, col = hamming.knn(a[:0], b, 2, columns=True)
    assert idx.shape == (0, 2) and col.shape == (1,)


def test_knn_matches_opencv_popcount_on_orb_descriptors(tmp_path) -> None:
    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (5, 5), 1.5)
    orb = cv2.ORB_create(1500)
    _, d0 = orb.detectAndCompute(img, None)
    _, d1 = orb.detectAndCompute(
        cv2.warpAffine(img, np.float32([[1, 0.02, 3], [-0.02, 1, 2]]), (320, 240)), None
    )
    assert d0 is not None and len(d0) > 500 and len(d1) > 500
    dist, idx = cv2.batchDistance(d0, d1, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    I, D = hamming.knn(d0, d1, 2)
    np.testing.assert_array_equal(I, idx.reshape(-1, 2))
    np.testing.assert_array_equal(D, dist.reshape(-1, 2).astype(np.float32))


def test_shipped_graphs_are_what_build_graph_makes() -> None:
    pytest.importorskip("onnx")
    from importlib import resources

    shipped = resources.files("ride_vo").joinpath("graphs", hamming.GRAPH_FILE).read_bytes()
    assert shipped == hamming.build_graph(), "rebuild with tools/build_graphs.py"


def test_a_missing_packaged_graph_is_a_clear_error(monkeypatch, tmp_path) -> None:
    from ride_vo.errors import NotAvailableError

    monkeypatch.setattr(hamming, "_SESSIONS", {})
    monkeypatch.setattr(hamming, "GRAPH_FILE", "no_such_graph.onnx")
    a = np.zeros((3, 32), np.uint8)
    with pytest.raises(NotAvailableError, match="no_such_graph.onnx"):
        hamming.knn(a, a, 1)


def test_knn_on_wide_strings_and_the_int64_key() -> None:
    rng = np.random.default_rng(6)
    # 61-byte strings (AKAZE's width), a near copy of a so that distances span a wide range
    a = rng.integers(0, 256, (120, 61), dtype=np.uint8)
    b = np.concatenate([a[:40] ^ rng.integers(0, 2, (40, 61), dtype=np.uint8), a[40:90]])
    h = _dense(a, b)
    idx, dist, col = hamming.knn(a, b, 2, columns=True, rows_per_block=50)
    order = np.argsort(h, axis=1, kind="stable")[:, :2]
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_array_equal(dist, np.take_along_axis(h, order, 1).astype(np.float32))
    np.testing.assert_array_equal(col, h.argmin(0))
    # a width so large that the packed key of the column pass needs int64
    bits = 1 << 30
    prod = (bits - 2 * h).astype(np.int32)
    start = np.full(len(b), np.iinfo(np.int64).max, np.int64)
    _, arg = hamming._nearest_rows(prod, bits, 0, start, np.zeros(len(b), np.int64))
    np.testing.assert_array_equal(arg, h.argmin(0))
