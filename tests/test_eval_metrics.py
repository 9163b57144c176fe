"""Known-answer tests of the pure evaluation metrics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ride_vo.eval import metrics as M


def _rot_h(deg: float, c=(50.0, 40.0)) -> np.ndarray:
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T = np.array([[1, 0, c[0]], [0, 1, c[1]], [0, 0, 1]])
    Ti = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1]])
    return T @ R @ Ti


def test_perfect_matcher_scores_one_and_shifted_matcher_scores_by_eps():
    rng = np.random.default_rng(0)
    kp0 = rng.uniform(0, 100, (200, 2))
    H = _rot_h(37.0)
    kp1 = M.apply_homography(H, kp0)
    assert M.matching_accuracy(kp0, kp1, H) == {3.0: 1.0, 5.0: 1.0, 10.0: 1.0}
    # half the matches 4 px off: correct at 5 and 10 px, wrong at 3 px
    kp1b = kp1.copy()
    kp1b[:100, 0] += 4.0
    acc = M.matching_accuracy(kp0, kp1b, H)
    assert acc == {3.0: 0.5, 5.0: 1.0, 10.0: 1.0}
    # no matches -> 0; the mean over pairs averages per-pair fractions
    empty = M.matching_accuracy(np.zeros((0, 2)), np.zeros((0, 2)), H)
    assert empty == {3.0: 0.0, 5.0: 0.0, 10.0: 0.0}
    assert M.mean_matching_accuracy([acc, empty])[3.0] == pytest.approx(0.25)


def test_pose_error_known_rotation_and_translation_sign():
    R_gt = Rotation.from_euler("xyz", [3, -5, 10], degrees=True).as_matrix()
    t_gt = np.array([1.0, 0.2, 0.1])
    assert M.pose_error(R_gt, t_gt, R_gt, 3 * t_gt) == pytest.approx(0, abs=1e-6)
    # the essential matrix gives t up to sign: -t is no error
    assert M.pose_error(R_gt, t_gt, R_gt, -t_gt) == pytest.approx(0, abs=1e-6)
    R_est = Rotation.from_rotvec([0, 0, np.radians(7.0)]).as_matrix() @ R_gt
    assert M.pose_error(R_gt, t_gt, R_est, t_gt) == pytest.approx(7.0, abs=1e-6)
    # translation 12 deg off, rotation 7 deg off: the max wins
    t_est = Rotation.from_rotvec([0, np.radians(12.0), 0]).as_matrix() @ np.array([1.0, 0, 0])
    e = M.pose_error(np.eye(3), np.array([1.0, 0, 0]), R_est @ R_gt.T, t_est)
    assert e == pytest.approx(12.0, abs=1e-6)
    assert M.pose_error(R_gt, t_gt, None, None) == np.inf


def test_pose_auc_known_values():
    # all perfect -> 1
    assert M.pose_auc([0.0] * 5) == {5.0: 1.0, 10.0: 1.0, 20.0: 1.0}
    # one pair of error e: the curve ramps 0 -> 1 on [0, e], then stays 1: (t - e/2) / t
    auc = M.pose_auc([4.0])
    assert auc[5.0] == pytest.approx((5 - 2) / 5)
    assert auc[10.0] == pytest.approx((10 - 2) / 10)
    # one success at 4 deg and one failure (inf or NaN): the curve ramps to 0.5 at 4 deg
    # and stays there: area 0.5 * 4 / 2 + 0.5 * (10 - 4) = 4 over t = 10
    assert M.pose_auc([4.0, np.inf])[10.0] == pytest.approx(0.4)
    assert M.pose_auc([4.0, float("nan")])[10.0] == pytest.approx(0.4)
    # errors above the threshold contribute nothing
    assert M.pose_auc([30.0])[20.0] == 0.0
    assert M.pose_auc([]) == {5.0: 0.0, 10.0: 0.0, 20.0: 0.0}


def _traj(n=30):
    stamps = np.arange(n) * 0.2
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = Rotation.from_euler("z", 3 * i, degrees=True).as_matrix()
        T[i, :3, 3] = [10 * np.cos(i / 5), 5 * np.sin(i / 5), 0.5 * i]  # mm
    return stamps, T


def test_ate_known_offset_and_alignment():
    stamps, gt = _traj()
    est = gt.copy()
    est[:, 0, 3] += 2.0  # 2 mm constant offset
    r = M.trajectory_errors(stamps, est, stamps, gt, align=False)
    assert r["ate_mm"]["rmse"] == pytest.approx(2.0, abs=1e-9)
    assert r["rpe_trans_mm"]["rmse"] == pytest.approx(0.0, abs=1e-9)
    # SE(3) alignment removes a rigid offset entirely
    r2 = M.trajectory_errors(stamps, est, stamps, gt, align=True)
    assert r2["ate_mm"]["rmse"] == pytest.approx(0.0, abs=1e-6)
    # a scaled estimate: SE(3) leaves an error, Sim(3) finds the scale
    est_s = gt.copy()
    est_s[:, :3, 3] *= 0.5
    r3 = M.trajectory_errors(stamps, est_s, stamps, gt, align=True, correct_scale=True)
    assert r3["scale"] == pytest.approx(2.0, rel=1e-6)
    assert r3["ate_mm"]["rmse"] == pytest.approx(0.0, abs=1e-6)
    r4 = M.trajectory_errors(stamps, est_s, stamps, gt, align=True)
    assert r4["ate_mm"]["rmse"] > 1.0
    assert r4["aligned_est_mm"].shape == (30, 4, 4)
