"""The GTSAM window lowers reprojection error and recovers a perturbed keyframe pose."""

from __future__ import annotations

import numpy as np

from ride_vo import geometry as g
from ride_vo.graph import Observation, WindowConfig, mean_reprojection_error, refine_window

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


def test_window_without_observations_returns_input():
    truth, points, _ = _problem()
    res = refine_window(K, B, truth, points, [])
    assert not res.ok and res.poses[1] is truth[1]
