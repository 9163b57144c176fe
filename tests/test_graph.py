"""The GTSAM window lowers reprojection error and recovers a perturbed keyframe pose."""

from __future__ import annotations

import numpy as np
import pytest

from ride_vo import geometry as g
from ride_vo.graph import (
    Observation,
    WindowConfig,
    mean_reprojection_error,
    observation_errors,
    refine_window,
    symbol_keys,
)

K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
B = 4.0  # mm


def _problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 120
    X = g.backproject(
        K, np.c_[rng.uniform(40, 600, n), rng.uniform(40, 470, n)], rng.uniform(40, 80, n)
    )
    poses = {}
    for i in range(4):
        R = g.rodrigues_to_matrix(np.radians([0.5 * i, -0.7 * i, 1.5 * i]))
        poses[i] = g.se3(R, [1.0 * i, 0.4 * i, 0.3 * i])  # T_wc
    obs = []
    for i, T in poses.items():
        uv, z = g.project(K, g.transform_points(g.inv_se3(T), X))
        for j in range(n):
            if 0 <= uv[j, 0] < 640 and 0 <= uv[j, 1] < 512:
                noisy = uv[j] + rng.normal(0, 0.2, 2)
                # every other keyframe has depth (stereo), the others mono projections
                d = z[j] * (1 + rng.normal(0, 0.002)) if i % 2 == 0 else float("nan")
                obs.append(Observation(i, j, noisy, d))
    return poses, {j: X[j] for j in range(n)}, obs


def test_window_recovers_perturbed_pose_and_reduces_error():
    truth, points, obs = _problem()
    start = dict(truth)
    bad = truth[2].copy()
    bad[:3, :3] = g.rodrigues_to_matrix(np.radians([1.0, -1.0, 2.0])) @ bad[:3, :3]
    bad[:3, 3] += [0.8, -0.5, 0.6]
    start[2] = bad
    rng = np.random.default_rng(3)
    noisy_pts = {j: p + rng.normal(0, 0.3, 3) for j, p in points.items()}
    # an outlier observation that Huber must tolerate
    obs.append(Observation(1, 0, np.array([10.0, 10.0])))
    res = refine_window(K, B, start, noisy_pts, obs, fixed=[0], cfg=WindowConfig(max_iterations=30))
    assert res.ok
    assert res.error_after_px < 0.5 * res.error_before_px
    assert res.error_before_px == mean_reprojection_error(K, start, noisy_pts, obs)
    T = res.poses[2]
    assert g.rotation_angle_deg(T[:3, :3] @ truth[2][:3, :3].T) < 0.1
    assert np.linalg.norm(T[:3, 3] - truth[2][:3, 3]) < 0.1  # mm
    # the fixed keyframe stays put
    assert np.allclose(res.poses[0], truth[0], atol=1e-3)
    assert (1, 0) in res.outliers


def test_window_relative_error_tolerance_stops_earlier_at_the_same_solution():
    truth, points, obs = _problem()
    start = dict(truth)
    start[2] = truth[2].copy()
    start[2][:3, 3] += [0.8, -0.5, 0.6]
    rng = np.random.default_rng(3)
    noisy_pts = {j: p + rng.normal(0, 0.3, 3) for j, p in points.items()}
    runs = {
        tol: refine_window(
            K,
            B,
            start,
            noisy_pts,
            obs,
            fixed=[0],
            cfg=WindowConfig(max_iterations=30, relative_error_tol=tol),
        )
        for tol in (1e-5, 1e-3, 0.5)
    }
    tight, default, loose = runs[1e-5], runs[1e-3], runs[0.5]
    assert WindowConfig().relative_error_tol == 1e-3
    assert tight.ok and default.ok and loose.ok
    assert loose.iterations < default.iterations <= tight.iterations
    # the default's solution is the tight one's to well below the pixel noise
    assert default.error_after_px == pytest.approx(tight.error_after_px, rel=1e-3)
    assert np.abs(default.poses[2][:3, 3] - tight.poses[2][:3, 3]).max() < 0.01  # mm


def test_window_without_observations_returns_input():
    truth, points, _ = _problem()
    res = refine_window(K, B, truth, points, [])
    assert not res.ok and res.poses[1] is truth[1]


# ---- the array version against a per-observation reference ---------------------------


def _reference_refine(K, baseline_mm, poses, points, observations, fixed, cfg):
    """The per-observation loop refine_window replaced: same graph, same factor order."""
    import gtsam

    def ref_errors(poses, points):
        idx = [i for i, o in enumerate(observations) if o.kf in poses and o.lm in points]
        errs = np.empty(len(idx))
        for kf in dict.fromkeys(observations[i].kf for i in idx):
            ns = [n for n, i in enumerate(idx) if observations[i].kf == kf]
            X = np.array([points[observations[idx[n]].lm] for n in ns])
            uv = np.array([observations[idx[n]].uv for n in ns])
            errs[ns] = g.reprojection_errors(K, g.inv_se3(poses[kf]), X, uv)
        return errs, idx

    def mean(errs):
        return float(np.minimum(errs, 50.0).mean()) if len(errs) else 0.0

    def has_depth(o):
        return np.isfinite(o.depth_mm) and o.depth_mm > cfg.min_depth_mm

    before = mean(ref_errors(poses, points)[0])
    usable = [o for o in observations if o.kf in poses and o.lm in points]
    views = {j: sum(o.lm == j for o in usable) for j in {o.lm for o in usable}}
    stereo_lm = {o.lm for o in usable if has_depth(o)}
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    cal_st = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, baseline_mm)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
    mono = gtsam.noiseModel.Robust.Create(
        huber, gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma)
    )
    st = gtsam.noiseModel.Robust.Create(
        huber,
        gtsam.noiseModel.Diagonal.Sigmas(
            np.array([cfg.pixel_sigma, cfg.right_sigma, cfg.pixel_sigma])
        ),
    )
    graph, values, used_lm = gtsam.NonlinearFactorGraph(), gtsam.Values(), set()
    for o in usable:
        if o.lm not in stereo_lm and views[o.lm] < 2:
            continue
        x, lm = gtsam.symbol("x", o.kf), gtsam.symbol("l", o.lm)
        u, v = float(o.uv[0]), float(o.uv[1])
        if has_depth(o):
            z = gtsam.StereoPoint2(u, u - fx * baseline_mm / o.depth_mm, v)
            graph.add(gtsam.GenericStereoFactor3D(z, st, x, lm, cal_st))
        else:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(u, v), mono, x, lm, cal))
        used_lm.add(o.lm)
    prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, cfg.prior_rot_sigma_rad), np.full(3, cfg.prior_trans_sigma_mm)]
    )
    for i, T in poses.items():
        values.insert(gtsam.symbol("x", i), gtsam.Pose3(T))
    for i in fixed:
        graph.add(gtsam.PriorFactorPose3(gtsam.symbol("x", i), gtsam.Pose3(poses[i]), prior))
    for j in used_lm:
        values.insert(gtsam.symbol("l", j), gtsam.Point3(*points[j]))
    seen = {o.kf for o in usable if o.lm in used_lm}
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 1e3)
    for i in poses:
        if i not in seen and i not in fixed:
            graph.add(gtsam.PriorFactorPose3(gtsam.symbol("x", i), gtsam.Pose3(poses[i]), weak))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    new_poses = {i: result.atPose3(gtsam.symbol("x", i)).matrix() for i in poses}
    new_points = dict(points)
    for j in used_lm:
        new_points[j] = np.asarray(result.atPoint3(gtsam.symbol("l", j)), dtype=float)
    after = mean(ref_errors(new_poses, new_points)[0])
    errs, idx = ref_errors(new_poses, {j: new_points[j] for j in used_lm})
    limit = 3.0 * cfg.pixel_sigma * cfg.huber_k * 2
    outl = {(observations[i].kf, observations[i].lm) for e, i in zip(errs, idx) if e > limit}
    return new_poses, new_points, before, after, int(opt.iterations()), outl, used_lm


def _mixed_problem():
    """Stereo and mono observations in shuffled order, landmark ids out of order, a
    one-view mono landmark (left out), a keyframe outside the window, a landmark without
    a point, a keyframe without observations (soft prior) and an outlier."""
    truth, points, obs = _problem(seed=1)
    rng = np.random.default_rng(5)
    # landmark ids far apart and not ascending in the dict
    relabel = {j: int(v) for j, v in zip(points, rng.permutation(len(points)) * 1000 + 7)}
    pts = {relabel[j]: p + rng.normal(0, 0.3, 3) for j, p in reversed(points.items())}
    obs = [Observation(o.kf, relabel[o.lm], o.uv, o.depth_mm) for o in obs]
    obs = [obs[i] for i in rng.permutation(len(obs))]
    lone = max(pts) + 1
    pts[lone] = points[0] + 1.0
    obs.append(Observation(1, lone, np.array([300.0, 200.0])))  # one mono view: left out
    obs.append(Observation(9, relabel[3], np.array([100.0, 100.0]), 50.0))  # no such keyframe
    obs.append(Observation(0, 123456789, np.array([1.0, 2.0]), 60.0))  # no such point
    obs.append(Observation(3, relabel[0], np.array([10.0, 10.0])))  # an outlier
    start = {i: T.copy() for i, T in truth.items()}
    start[2][:3, 3] += [0.5, -0.4, 0.3]
    start[4] = truth[3].copy()  # no observation: the weak prior
    return start, pts, obs


def test_window_matches_per_observation_reference():
    poses, pts, obs = _mixed_problem()
    cfg = WindowConfig(right_sigma=4.0, max_iterations=10)
    res = refine_window(K, B, poses, pts, obs, fixed=[0], cfg=cfg)
    ref_poses, ref_pts, before, after, iters, outl, used = _reference_refine(
        K, B, poses, pts, obs, [0], cfg
    )
    assert res.ok and res.iterations == iters
    assert res.error_before_px == before and res.error_after_px == after
    assert res.outliers == outl and outl
    assert list(res.poses) == list(ref_poses) and list(res.points) == list(ref_pts)
    for i in poses:
        np.testing.assert_array_equal(res.poses[i], ref_poses[i])
    for j in pts:
        np.testing.assert_array_equal(res.points[j], ref_pts[j])
    assert max(pts) not in used  # the one-view landmark kept its point
    assert res.points[max(pts)] is pts[max(pts)]


def test_window_takes_observation_arrays_as_the_list_gives_them():
    from ride_vo.graph import ObservationArrays

    poses, pts, obs = _mixed_problem()
    cfg = WindowConfig(right_sigma=4.0, max_iterations=10)
    ref = refine_window(K, B, poses, pts, obs, fixed=[0], cfg=cfg)
    arr = ObservationArrays.of(obs)
    # split per keyframe and joined again, as the map keeps them
    parts = [arr.take(np.flatnonzero(arr.kf == k)) for k in dict.fromkeys(arr.kf.tolist())]
    joined = ObservationArrays.concat(parts)
    order = np.concatenate([np.flatnonzero(arr.kf == k) for k in dict.fromkeys(arr.kf.tolist())])
    res = refine_window(K, B, poses, pts, ObservationArrays.of([obs[i] for i in order]), [0], cfg)
    res2 = refine_window(K, B, poses, pts, joined, fixed=[0], cfg=cfg)
    assert len(joined) == len(obs) and len(ObservationArrays.concat([])) == 0
    assert res2.iterations == res.iterations and res2.error_after_px == res.error_after_px
    for i in poses:
        np.testing.assert_array_equal(res2.poses[i], res.poses[i])
    assert ref.ok and res.ok


def test_observation_errors_per_observation():
    poses, pts, obs = _mixed_problem()
    errs, idx = observation_errors(K, poses, pts, obs)
    want = [
        i for i, o in enumerate(obs) if o.kf in poses and o.lm in pts
    ]  # every usable observation, in order
    assert idx == want
    for e, i in zip(errs, idx):
        o = obs[i]
        one = g.reprojection_errors(K, g.inv_se3(poses[o.kf]), pts[o.lm][None], o.uv[None])[0]
        assert abs(e - one) < 1e-9
    assert mean_reprojection_error(K, poses, pts, obs) == float(np.minimum(errs, 50.0).mean())


def test_symbol_keys_are_gtsam_symbols():
    import gtsam

    ids = [0, 1, 42, 123456789, (1 << 56) - 1]
    assert symbol_keys("x", ids) == [gtsam.symbol("x", i) for i in ids]
    assert symbol_keys("l", np.array(ids)) == [gtsam.Symbol("l", i).key() for i in ids]
    with pytest.raises(ValueError):
        symbol_keys("l", [1 << 56])
    with pytest.raises(ValueError):
        symbol_keys("l", [-1])
