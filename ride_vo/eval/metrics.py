"""Pure evaluation metrics: matching accuracy, relative-pose error and AUC, trajectory error.

Units: pixels for image measures, degrees for angles, millimetres for trajectories (the
package unit; evo is fed metres and its results are converted back to mm).
Relative poses ``(R, t)`` map points of camera 0 into camera 1: ``x1 = R @ x0 + t``
(the convention of ``cv2.recoverPose``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

DEFAULT_MMA_EPS = (3.0, 5.0, 10.0)
DEFAULT_AUC_THRESHOLDS = (5.0, 10.0, 20.0)


# ---- matching accuracy ------------------------------------------------------------------


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) pixel points (x, y) through a 3x3 homography; returns (N, 2) float64."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    h = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :2] / h[:, 2:3]


def match_errors_homography(kp0: np.ndarray, kp1: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Reprojection error (px) of matched keypoints: ``|H kp0 - kp1|`` per match, (M,)."""
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    if len(kp0) != len(kp1):
        raise ValueError(f"matched keypoint arrays differ in length: {len(kp0)} vs {len(kp1)}")
    if len(kp0) == 0:
        return np.zeros((0,), np.float64)
    err = np.linalg.norm(apply_homography(H, kp0) - kp1, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def matching_accuracy(
    kp0: np.ndarray,
    kp1: np.ndarray,
    H: np.ndarray,
    eps: Iterable[float] = DEFAULT_MMA_EPS,
) -> dict[float, float]:
    """Fraction of matches (kp0[i] <-> kp1[i]) that ``H`` maps within ``eps`` px.

    A pair without matches scores 0 at every threshold (RELF's Roto-360 convention).
    """
    err = match_errors_homography(kp0, kp1, H)
    if len(err) == 0:
        return {float(e): 0.0 for e in eps}
    return {float(e): float(np.mean(err <= e)) for e in eps}


def mean_matching_accuracy(per_pair: Sequence[dict[float, float]]) -> dict[float, float]:
    """Average per-pair accuracies (from :func:`matching_accuracy`) over pairs."""
    if not per_pair:
        return {}
    keys = per_pair[0].keys()
    return {k: float(np.mean([p[k] for p in per_pair])) for k in keys}


# ---- relative pose ----------------------------------------------------------------------


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a 3x3 rotation matrix."""
    R = np.asarray(R, np.float64)
    c = (np.trace(R) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(s, c)))  # atan2: accurate near 0 and 180


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) between two 3-vectors; NaN if either is zero."""
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return float("nan")
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def relative_pose_errors(
    R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray, t_est: np.ndarray
) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees.

    The translation error is ``min(e, 180 - e)``: the essential matrix fixes the
    translation only up to sign (SuperGlue / LoFTR convention).
    """
    err_R = rotation_angle_deg(np.asarray(R_est).T @ np.asarray(R_gt))
    e_t = angle_between_deg(t_gt, t_est)
    err_t = min(e_t, 180.0 - e_t) if np.isfinite(e_t) else float("inf")
    return err_R, err_t


def pose_error(
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R_est: np.ndarray | None,
    t_est: np.ndarray | None,
) -> float:
    """``max(rotation error, translation-direction error)`` in degrees; inf on failure."""
    if R_est is None or t_est is None:
        return float("inf")
    return float(max(relative_pose_errors(R_gt, t_gt, R_est, t_est)))


def pose_auc(
    errors: Iterable[float], thresholds: Iterable[float] = DEFAULT_AUC_THRESHOLDS
) -> dict[float, float]:
    """Area under the cumulative recall curve of pose errors, normalised by each threshold.

    Failures (inf / NaN) count as infinitely wrong: they stay in the denominator but never
    reach the curve. The curve starts at (0, 0) and is integrated with the trapezoid rule
    (SuperGlue's ``pose_auc``): ``n`` errors all equal to ``e <= t`` give
    ``(t - e / 2) / t``; all zero errors give 1.
    """
    errs = np.asarray(list(errors), dtype=np.float64)
    errs = np.where(np.isfinite(errs), errs, np.inf)
    thresholds = [float(t) for t in thresholds]
    if len(errs) == 0:
        return {t: 0.0 for t in thresholds}
    errs = np.sort(errs)
    recall = (np.arange(len(errs)) + 1) / len(errs)
    errs = np.concatenate([[0.0], errs])
    recall = np.concatenate([[0.0], recall])
    out = {}
    for t in thresholds:
        last = int(np.searchsorted(errs, t, side="right"))
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errs[:last], [t]])
        out[t] = float(np.trapezoid(r, x=e) / t)
    return out


# ---- trajectories (evo) -----------------------------------------------------------------


def _to_evo(stamps: np.ndarray, T_wc_mm: np.ndarray, name: str):
    from evo.core.trajectory import PoseTrajectory3D

    poses = []
    for T in np.asarray(T_wc_mm, np.float64).reshape(-1, 4, 4):
        P = T.copy()
        P[:3, 3] *= 1e-3  # evo works in metres
        poses.append(P)
    return PoseTrajectory3D(
        timestamps=np.asarray(stamps, np.float64), poses_se3=poses, meta={"name": name}
    )


def trajectory_errors(
    stamps_est: np.ndarray,
    T_est_mm: np.ndarray,
    stamps_gt: np.ndarray,
    T_gt_mm: np.ndarray,
    *,
    align: bool = True,
    correct_scale: bool = False,
    max_diff_s: float = 0.01,
    rpe_delta: int = 1,
) -> dict:
    """ATE and RPE of an estimated trajectory against ground truth, with evo.

    Poses are camera-to-world ``T_wc`` (N, 4, 4) in mm, timestamps in seconds; they are
    associated by nearest timestamp within ``max_diff_s``. ``align``: Umeyama alignment of
    the estimate onto the ground truth, SE(3), or Sim(3) when ``correct_scale`` (monocular).
    Returns ATE translation statistics (mm), RPE translation (mm) and rotation (deg) over
    ``rpe_delta`` frames, the number of associated poses and the Sim(3) scale; an
    InputError (naming both time ranges) when fewer than two poses associate, or when no
    two associated poses are ``rpe_delta`` apart.
    Also returns the aligned estimate (``aligned_est_mm``) and the associated ground
    truth (``gt_mm``) and their timestamps for plotting.
    """
    import copy

    from evo.core import metrics, sync

    from ride_vo.errors import InputError

    est = _to_evo(stamps_est, T_est_mm, "estimate")
    gt = _to_evo(stamps_gt, T_gt_mm, "ground truth")
    try:
        gt_a, est_a = sync.associate_trajectories(gt, est, max_diff=max_diff_s)
        n = gt_a.num_poses
    except sync.SyncException:  # not one timestamp in common
        n = 0
    if n < 2:
        raise InputError(
            f"only {n} poses share timestamps (within {max_diff_s} s) between estimate "
            f"({_time_range(stamps_est)}) and ground truth ({_time_range(stamps_gt)})"
        )
    if n <= rpe_delta:
        raise InputError(
            f"RPE step {rpe_delta} frames (--rpe-delta): only {n} poses are associated, so "
            f"no two are {rpe_delta} apart; the step must be {n - 1} or less"
        )
    est_aligned = copy.deepcopy(est_a)
    scale = 1.0
    if align:
        from evo.core.geometry import GeometryException

        try:
            _, _, scale = est_aligned.align(gt_a, correct_scale=correct_scale)
        except GeometryException as e:
            raise InputError(
                f"cannot align the trajectories ({e}): positions are degenerate "
                "(too few or collinear); `ride-vo eval traj --align none` scores them unaligned"
            ) from None
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt_a, est_aligned))
    ate = {k: float(v) * 1e3 for k, v in ape.get_all_statistics().items()}
    out = {
        "n_poses": int(n),
        "align": "Sim(3)" if (align and correct_scale) else ("SE(3)" if align else "none"),
        "scale": float(scale),
        "ate_mm": ate,
    }
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=rpe_delta)
    rpe_t.process_data((gt_a, est_aligned))
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=rpe_delta)
    rpe_r.process_data((gt_a, est_aligned))
    out["rpe_delta_frames"] = int(rpe_delta)
    out["rpe_trans_mm"] = {k: float(v) * 1e3 for k, v in rpe_t.get_all_statistics().items()}
    out["rpe_rot_deg"] = {k: float(v) for k, v in rpe_r.get_all_statistics().items()}
    out["stamps"] = np.asarray(gt_a.timestamps)
    out["gt_mm"] = np.array([P * _mm_scale() for P in gt_a.poses_se3])
    out["aligned_est_mm"] = np.array([P * _mm_scale() for P in est_aligned.poses_se3])
    return out


def _time_range(stamps: np.ndarray) -> str:
    """``"12 poses, 0.000..2.200 s"`` of a trajectory's timestamps."""
    t = np.asarray(stamps, np.float64)
    return f"{len(t)} poses, {t.min():.3f}..{t.max():.3f} s" if len(t) else "no poses"


def _mm_scale() -> np.ndarray:
    s = np.ones((4, 4))
    s[:3, 3] = 1e3
    return s
