"""Rectification: known-answer checks on a made-up distorted, slightly rotated rig."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.rectify import Rectification
from ride_vo.errors import InputError

W, H = 160, 120


def rig(dist: bool = True) -> StereoCalibration:
    K1 = np.array([[150.0, 0, 78.0], [0, 151.0, 61.0], [0, 0, 1]])
    K2 = np.array([[149.0, 0, 84.0], [0, 150.0, 58.0], [0, 0, 1]])
    D1 = np.array([-0.05, 0.01, 0.001, -0.0005, 0.0]) if dist else np.zeros(5)
    D2 = np.array([-0.04, 0.008, -0.0008, 0.0004, 0.0]) if dist else np.zeros(5)
    R = cv2.Rodrigues(np.array([0.004, -0.01, 0.006]))[0]
    T = np.array([-4.2, 0.08, -0.05])
    return StereoCalibration(K1, D1, (W, H), K2, D2, R, T)


def points(n: int = 200, seed: int = 1) -> np.ndarray:
    """3-D points (mm) in the raw left camera, in view of both cameras."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(30, 120, n)
    x = rng.uniform(-0.3, 0.3, n) * z
    y = rng.uniform(-0.25, 0.25, n) * z
    return np.stack([x, y, z], 1)


def project(P: np.ndarray, K, D, R=None, T=None) -> np.ndarray:
    R = np.eye(3) if R is None else R
    T = np.zeros(3) if T is None else T
    uv, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], np.asarray(T, float), K, D)
    return uv.reshape(-1, 2)


def test_stereo_rectification_rows_disparity_and_baseline():
    c = rig()
    rect = Rectification(c)
    assert rect.baseline_mm == pytest.approx(np.linalg.norm(c.T), rel=1e-9)
    assert rect.K[0, 0] == rect.K[1, 1] and rect.P2[0, 3] == pytest.approx(
        -rect.K[0, 0] * rect.baseline_mm
    )
    np.testing.assert_allclose(rect.R1 @ rect.R1.T, np.eye(3), atol=1e-12)
    (mlx, mly), (mrx, mry) = rect.maps
    assert mlx.shape == (H, W) and mlx.dtype == np.float32 and mry.shape == (H, W)
    P = points()
    uvl = project(P, c.K_left, c.D_left)
    uvr = project(P, c.K_right, c.D_right, c.R, c.T)
    rl = rect.rectify_points_left(uvl)
    rr = rect.rectify_points_right(uvr)
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-6)  # same row
    z_rect = (P @ rect.R1.T)[:, 2]
    np.testing.assert_allclose(
        rl[:, 0] - rr[:, 0], rect.K[0, 0] * rect.baseline_mm / z_rect, rtol=1e-6
    )
    # rectified left pixel = K (R1 X) projected
    Xr = P @ rect.R1.T
    np.testing.assert_allclose(
        rl, (Xr[:, :2] / Xr[:, 2:]) * np.diag(rect.K)[:2] + rect.K[:2, 2], atol=1e-6
    )


def test_rectified_images_put_matching_dots_on_one_row():
    c = rig()
    rect = Rectification(c)
    P = np.array([[-3.0, -2.0, 50.0], [4.0, 3.0, 80.0], [0.5, 4.0, 40.0]])
    for X in P:
        ul = project(X[None], c.K_left, c.D_left)[0]
        ur = project(X[None], c.K_right, c.D_right, c.R, c.T)[0]
        L = np.zeros((H, W), np.float32)
        Rm = np.zeros((H, W), np.float32)
        cv2.circle(
            L, (int(round(ul[0] * 16)), int(round(ul[1] * 16))), 3 * 16, 255, -1, cv2.LINE_AA, 4
        )
        cv2.circle(
            Rm, (int(round(ur[0] * 16)), int(round(ur[1] * 16))), 3 * 16, 255, -1, cv2.LINE_AA, 4
        )
        lr, rr = rect.rectify_pair(L, Rm)
        ys = np.arange(H)[:, None]
        yl = (lr * ys).sum() / lr.sum()
        yr = (rr * ys).sum() / rr.sum()
        assert abs(yl - yr) < 0.2  # centroids of anti-aliased dots


def test_rectify_depth_of_a_plane():
    c = rig()
    rect = Rectification(c)
    n = np.array([0.1, -0.15, 1.0])
    d = 60.0  # plane n . X = d in the raw left camera (mm)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    raw = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(raw, c.K_left, c.D_left, criteria=(3, 100, 1e-12)).reshape(-1, 2)
    rays = np.hstack([xy, np.ones((len(xy), 1))])
    depth_raw = (d / (rays @ n)).reshape(H, W).astype(np.float32)  # z-depth, raw left
    depth_raw[:20, :20] = 0.0  # unknown
    out = rect.rectify_depth(depth_raw)
    assert out.shape == (H, W) and out.dtype == np.float32
    # expected: intersect each rectified pixel's ray with the plane, z in rectified frame
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(rect.K).T
    r_raw = r @ rect.R1  # R1^T r
    expected = d / (r_raw @ n)  # r has z = 1 so s = z_rect
    ok = np.isfinite(out)
    assert ok.mean() > 0.9  # alpha=0: nearly every rectified pixel sees the raw image
    rel = np.abs(out[ok] - expected[ok]) / expected[ok]
    assert np.median(rel) < 2e-3 and rel.max() < 1e-2  # nearest-neighbour lookup error only
    # the unknown corner stays unknown
    src_x, src_y = rect.maps_left
    in_hole = (src_x < 19.5) & (src_y < 19.5) & (src_x >= 0) & (src_y >= 0)
    assert in_hole.any() and np.isnan(out[in_hole]).all()


def test_pose_to_rectified():
    rect = Rectification(rig())
    T_wc = np.eye(4)
    T_wc[:3, :3] = cv2.Rodrigues(np.array([0.2, -0.1, 0.3]))[0]
    T_wc[:3, 3] = [5.0, -3.0, 2.0]
    X_w = np.array([1.0, 2.0, 70.0, 1.0])
    X_raw = np.linalg.inv(T_wc) @ X_w
    X_rect = np.linalg.inv(rect.pose_to_rectified(T_wc)) @ X_w
    np.testing.assert_allclose(X_rect[:3], rect.R1 @ X_raw[:3], atol=1e-12)
    np.testing.assert_allclose(
        rect.pose_from_rectified(rect.pose_to_rectified(T_wc)), T_wc, atol=1e-12
    )


def test_monocular_undistort_only():
    c = rig(dist=False)
    mono = StereoCalibration(c.K_left, c.D_left, (W, H))
    rect = Rectification(mono)
    assert not rect.is_stereo and rect.baseline_mm == 0.0 and rect.P2 is None
    np.testing.assert_array_equal(rect.K, c.K_left)
    img = np.random.default_rng(0).integers(0, 255, (H, W), dtype=np.uint8)
    np.testing.assert_array_equal(rect.rectify_left(img), img)
    with pytest.raises(InputError, match="no right camera"):
        rect.rectify_right(img)
    c2 = rig(dist=True)
    rect2 = Rectification(StereoCalibration(c2.K_left, c2.D_left, (W, H)))
    np.testing.assert_array_equal(rect2.R1, np.eye(3))
    uv = project(points(20), c2.K_left, c2.D_left)
    und = rect2.rectify_points_left(uv)
    P = points(20)
    np.testing.assert_allclose(
        und, P[:, :2] / P[:, 2:] * np.diag(rect2.K)[:2] + rect2.K[:2, 2], atol=1e-6
    )


def test_rectification_input_checks():
    c = rig()
    rect = Rectification(c)
    with pytest.raises(InputError, match="left image is 80x60, calibration is 160x120"):
        rect.rectify_left(np.zeros((60, 80), np.uint8))
    v = rig()
    v.T = np.array([0.05, -4.0, 0.0])
    with pytest.raises(InputError, match="vertical"):
        Rectification(v)
    v = rig()
    v.image_size = (0, 0)
    with pytest.raises(InputError, match="no image size"):
        Rectification(v)
