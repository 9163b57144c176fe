"""Known-answer tests for ride_vo.geometry: MAGSAC++ essential pose, PnP, helpers."""

from __future__ import annotations

import numpy as np
import pytest

from ride_vo import geometry as g

K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])


def _scene(n: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # points 40-90 mm in front of camera 0, inside its view
    z = rng.uniform(40, 90, n)
    uv = np.c_[rng.uniform(20, 620, n), rng.uniform(20, 490, n)]
    return g.backproject(K, uv, z)


def _motion() -> np.ndarray:
    R = g.rodrigues_to_matrix(np.radians([2.0, -3.0, 4.0]))
    return g.se3(R, [1.5, -0.8, 0.6])  # T_10 (camera 0 -> camera 1), mm


def _views(noise: float = 0.3, outliers: float = 0.2, seed: int = 1):
    rng = np.random.default_rng(seed)
    X0 = _scene()
    T10 = _motion()
    p0, _ = g.project(K, X0)
    p1, _ = g.project(K, g.transform_points(T10, X0))
    p0 = p0 + rng.normal(0, noise, p0.shape)
    p1 = p1 + rng.normal(0, noise, p1.shape)
    bad = rng.random(len(p0)) < outliers
    p1[bad] = rng.uniform([0, 0], [640, 512], (bad.sum(), 2))
    return X0, T10, p0, p1, bad


def test_se3_helpers_round_trip():
    T = _motion()
    assert np.allclose(T @ g.inv_se3(T), np.eye(4), atol=1e-12)
    R = g.rodrigues_to_matrix([0, 0, np.radians(30)])
    assert g.rotation_angle_deg(R) == pytest.approx(30.0)
    X = _scene(10)
    uv, z = g.project(K, X)
    assert np.allclose(g.backproject(K, uv, z), X)
    depth = g.disparity_to_depth(np.array([10.0, 0.0, -1.0]), 500.0, 4.0)
    assert depth[0] == pytest.approx(200.0) and np.isnan(depth[1:]).all()


def test_essential_pose_magsac_recovers_known_motion():
    _, T10, p0, p1, bad = _views()
    rel = g.essential_pose(p0, p1, K, threshold_px=1.0)
    assert rel.ok
    assert g.rotation_angle_deg(rel.R @ T10[:3, :3].T) < 0.3
    t_true = T10[:3, 3] / np.linalg.norm(T10[:3, 3])
    assert g.angle_between_deg(rel.t_dir, t_true) < 3.0
    # outliers are rejected, most inliers kept
    assert rel.inliers[bad].mean() < 0.1
    assert rel.inliers[~bad].mean() > 0.8


@pytest.mark.parametrize("seed", range(4))
def test_essential_pose_is_recover_pose_on_all_points(seed: int):
    """essential_pose hands recoverPose only MAGSAC++'s inliers: the same motion and the
    same in-front points as recoverPose on every correspondence with the inlier mask."""
    import cv2

    _, _, p0, p1, _ = _views(noise=0.5, outliers=0.3, seed=seed)
    rel = g.essential_pose(p0, p1, K, threshold_px=1.0, confidence=0.999, max_iters=1000)
    E, mask = cv2.findEssentialMat(
        p0, p1, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=1.0, maxIters=1000
    )
    _, R, t, m, _ = cv2.recoverPose(E[:3], p0, p1, K, distanceThresh=1e6, mask=mask.copy())
    assert rel.ok and rel.n_inliers > 100
    assert np.allclose(rel.R, R, atol=1e-12)
    assert np.allclose(rel.t_dir, t.reshape(3) / np.linalg.norm(t), atol=1e-12)
    assert np.array_equal(rel.inliers, m.reshape(-1) > 0)
    assert (mask.reshape(-1) == 0).sum() > 30  # MAGSAC++ rejected points: the subset differs


def test_essential_pose_fails_cleanly_on_too_few_points():
    rel = g.essential_pose(np.zeros((4, 2)), np.zeros((4, 2)), K)
    assert not rel.ok and rel.n_inliers == 0


def test_pnp_recovers_metric_pose_and_agrees_with_essential():
    X0, T10, p0, p1, bad = _views()
    res = g.pnp_pose(X0, p1, K, threshold_px=2.0)
    assert res.ok
    assert g.rotation_angle_deg(res.T_cr[:3, :3] @ T10[:3, :3].T) < 0.2
    assert np.linalg.norm(res.T_cr[:3, 3] - T10[:3, 3]) < 0.1  # mm
    assert res.inliers[bad].mean() < 0.1 and res.inliers[~bad].mean() > 0.9
    rel = g.essential_pose(p0, p1, K)
    chk = g.check_poses(res.T_cr, rel, p0, p1, K)
    assert chk.consistent and chk.rotation_diff_deg < 0.5 and chk.support_ratio > 0.95
    # a wrong rotation is flagged
    wrong = g.se3(g.rodrigues_to_matrix(np.radians([0, 0, 10])) @ res.T_cr[:3, :3], res.T_cr[:3, 3])
    assert not g.check_poses(wrong, rel).consistent
    bad = g.check_poses(wrong, rel, p0, p1, K)
    assert not bad.consistent and bad.support_ratio < 0.5
    # a small rotation error passes the angle test but not the epipolar support
    slight = g.se3(
        g.rodrigues_to_matrix(np.radians([0, 1.5, 0])) @ res.T_cr[:3, :3], res.T_cr[:3, 3]
    )
    assert not g.check_poses(slight, rel, p0, p1, K).consistent


def test_pnp_seed_is_deterministic_and_every_seed_recovers_the_pose():
    X0, T10, _, p1, _ = _views()
    runs = {
        seed: g.pnp_pose(X0, p1, K, threshold_px=2.0, refine=False, seed=seed) for seed in (0, 1, 7)
    }
    again = g.pnp_pose(X0, p1, K, threshold_px=2.0, refine=False, seed=7)
    assert np.array_equal(again.T_cr, runs[7].T_cr)
    assert np.array_equal(again.inliers, runs[7].inliers)
    for res in runs.values():
        assert res.ok
        assert np.linalg.norm(res.T_cr[:3, 3] - T10[:3, 3]) < 0.1  # mm


@pytest.mark.parametrize("method", sorted(g.LO_METHODS))
def test_pnp_every_local_optimisation_recovers_the_pose(method: str):
    X0, T10, _, p1, bad = _views()
    res = g.pnp_pose(X0, p1, K, threshold_px=2.0, lo_iterations=3, lo_method=method)
    assert res.ok
    assert g.rotation_angle_deg(res.T_cr[:3, :3] @ T10[:3, :3].T) < 0.2
    assert np.linalg.norm(res.T_cr[:3, 3] - T10[:3, 3]) < 0.1  # mm
    assert res.inliers[bad].mean() < 0.1 and res.inliers[~bad].mean() > 0.9


def test_even_subset_spreads_over_the_items_and_keeps_all_when_few():
    assert np.array_equal(g.even_subset(5, 0), np.arange(5))
    assert np.array_equal(g.even_subset(5, 8), np.arange(5))
    sub = g.even_subset(1000, 100)
    assert len(sub) == 100 and sub[0] == 0 and sub[-1] == 999
    assert np.all(np.diff(sub) > 0) and np.diff(sub).max() - np.diff(sub).min() <= 1


def test_pnp_on_a_subset_scores_every_correspondence():
    X0, T10, _, p1, bad = _views()
    full = g.pnp_pose(X0, p1, K, threshold_px=2.0)
    n = len(X0)
    res = g.pnp_pose(X0, p1, K, threshold_px=2.0, max_points=n // 3)
    assert res.ok and len(res.inliers) == n
    assert g.rotation_angle_deg(res.T_cr[:3, :3] @ T10[:3, :3].T) < 0.2
    assert np.linalg.norm(res.T_cr[:3, 3] - T10[:3, 3]) < 0.1  # mm
    # inliers among the correspondences RANSAC never saw, too
    unseen = np.ones(n, bool)
    unseen[g.even_subset(n, n // 3)] = False
    assert res.inliers[unseen & ~bad].mean() > 0.9 and res.inliers[unseen & bad].mean() < 0.1
    assert abs(int(res.inliers.sum()) - int(full.inliers.sum())) <= 0.02 * n
    # a budget at least the count is the plain call, exactly
    same = g.pnp_pose(X0, p1, K, threshold_px=2.0, max_points=n)
    assert np.array_equal(same.T_cr, full.T_cr) and np.array_equal(same.inliers, full.inliers)


def test_pnp_rejects_an_unknown_local_optimisation():
    X0, _, _, p1, _ = _views()
    with pytest.raises(ValueError, match="choose from"):
        g.pnp_pose(X0, p1, K, lo_method="newton")


def test_reprojection_and_parallax():
    X0, T10, p0, p1, _ = _views(noise=0.0, outliers=0.0)
    assert g.reprojection_errors(K, T10, X0, p1).max() < 1e-6
    # a pure rotation leaves no parallax after compensation
    R = T10[:3, :3]
    p1r, _ = g.project(K, X0 @ R.T)
    assert g.median_parallax_px(p0, p1r, K, R) < 1e-6
    assert g.median_parallax_px(p0, p1, K, R) > 1.0


def test_umeyama_recovers_similarity():
    X = _scene(50)
    T = _motion()
    Y = 2.0 * g.transform_points(g.se3(T[:3, :3], [0, 0, 0]), X) + T[:3, 3]
    A, s = g.umeyama_alignment(X, Y, with_scale=True)
    assert s == pytest.approx(2.0)
    assert np.allclose(A[:3, :3], T[:3, :3], atol=1e-9)


def test_stereo_depth_sgbm_and_sparse_match_rendered_truth(tmp_path):
    from tracker_scene import make_sequence

    from ride_vo.datasets import open_sequence
    from ride_vo.features import load_extractor
    from ride_vo.stereo_depth import keypoint_depth_sgbm, keypoint_depth_sparse, sample_map

    root, _ = make_sequence(tmp_path / "s", n_frames=1, depth=True)
    seq = open_sequence(root)
    r = seq.rectification
    fr = seq[0]
    L, R = r.rectify_pair(fr.left, fr.right)
    ex = load_extractor("sift", max_keypoints=800)
    fl = ex(L)
    truth = sample_map(r.rectify_depth(fr.depth_mm), fl.keypoints)
    z, coverage = keypoint_depth_sgbm(L, R, fl.keypoints, r.K[0, 0], r.baseline_mm)
    ok = np.isfinite(z) & np.isfinite(truth)
    assert ok.mean() > 0.5 and 0.3 < coverage <= 1.0
    rel = np.abs(z[ok] - truth[ok]) / truth[ok]
    assert np.median(rel) < 0.02  # measured ~0.007
    zs = keypoint_depth_sparse(fl, ex(R), r.K[0, 0], r.baseline_mm)
    ok = np.isfinite(zs) & np.isfinite(truth)
    assert ok.sum() > 100
    assert np.median(np.abs(zs[ok] - truth[ok]) / truth[ok]) < 0.03


def test_predict_keypoints_projects_3d_points_and_shifts_the_rest():
    K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    pts = np.array([[320.0, 256.0], [420.0, 256.0], [100.0, 100.0]])
    X = g.backproject(K, pts, np.array([50.0, 50.0, np.nan]))
    T = g.se3(np.eye(3), [1.0, 0.0, 0.0])  # the points move 1 mm right: 10 px at 50 mm
    pred = g.predict_keypoints(K, pts, X, T)
    np.testing.assert_allclose(pred[:2], pts[:2] + [10.0, 0.0])
    np.testing.assert_allclose(pred[2], pts[2] + [10.0, 0.0])  # no 3D: the median shift
    np.testing.assert_allclose(g.predict_keypoints(K, pts, np.full((3, 3), np.nan), T), pts)


def test_stereo_depth_sgbm_at_half_size_matches_rendered_truth(tmp_path):
    from tracker_scene import make_sequence

    from ride_vo.datasets import open_sequence
    from ride_vo.features import load_extractor
    from ride_vo.stereo_depth import (
        StereoConfig,
        keypoint_depth_sgbm,
        sample_map,
        sgbm_disparity,
    )

    root, _ = make_sequence(tmp_path / "s", n_frames=1, depth=True)
    seq = open_sequence(root)
    r = seq.rectification
    fr = seq[0]
    L, R = r.rectify_pair(fr.left, fr.right)
    fx, b = r.K[0, 0], r.baseline_mm
    half = StereoConfig(scale=0.5)
    d_full, d_half = sgbm_disparity(L, R, fx, b), sgbm_disparity(L, R, fx, b, half)
    assert d_half.shape == d_full.shape == L.shape[:2] and d_half.dtype == np.float32
    both = np.isfinite(d_full) & np.isfinite(d_half)
    assert both.mean() > 0.3
    # the same disparities in full-size pixels, to the half-size map's precision
    assert np.median(np.abs(d_half[both] - d_full[both])) < 0.5
    fl = load_extractor("sift", max_keypoints=800)(L)
    truth = sample_map(r.rectify_depth(fr.depth_mm), fl.keypoints)
    z, coverage = keypoint_depth_sgbm(L, R, fl.keypoints, fx, b, half)
    ok = np.isfinite(z) & np.isfinite(truth)
    assert ok.mean() > 0.5 and 0.3 < coverage <= 1.0
    # this scene is 256 x 200 px, so SGBM sees 128 x 100: measured ~0.021 (full size ~0.007)
    assert np.median(np.abs(z[ok] - truth[ok]) / truth[ok]) < 0.035
    with pytest.raises(ValueError, match="scale"):
        sgbm_disparity(L, R, fx, b, StereoConfig(scale=0.0))
