"""Sliding-window refinement of keyframe poses and map points with GTSAM.

Keyframe poses are camera-to-world ``T_wc`` (mm) — GTSAM's camera pose convention, with
the camera looking along +z, x right, y down — and map points are world points (mm).
An observation with a z-depth becomes a ``GenericStereoFactor3D`` on the rectified rig
(``u_right = u_left - fx * baseline / z``); one without depth becomes a
``GenericProjectionFactorCal3_S2``. All image factors use a Huber loss; the oldest
keyframe of the window gets a tight prior (the gauge), and Levenberg-Marquardt solves it.
gtsam is imported inside the functions so the module imports cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ride_vo.geometry import inv_se3, reprojection_errors


@dataclass
class Observation:
    """Keyframe ``kf`` sees landmark ``lm`` at rectified left pixel ``uv``; ``depth_mm``
    is its stereo/dataset z-depth, NaN when unknown."""

    kf: int
    lm: int
    uv: np.ndarray
    depth_mm: float = float("nan")


@dataclass
class WindowConfig:
    pixel_sigma: float = 1.0
    right_sigma: float = 1.0  # px, u_right (carries the stereo depth's error)
    huber_k: float = 1.345
    prior_rot_sigma_rad: float = 1e-4
    prior_trans_sigma_mm: float = 1e-3
    max_iterations: int = 15
    min_depth_mm: float = 1.0


@dataclass
class WindowResult:
    poses: dict[int, np.ndarray]
    points: dict[int, np.ndarray]
    error_before_px: float  # mean reprojection error over observations, before
    error_after_px: float
    iterations: int
    ok: bool = True
    outliers: set[tuple[int, int]] = field(default_factory=set)


def observation_errors(
    K: np.ndarray,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation],
) -> tuple[np.ndarray, list[int]]:
    """Left-image reprojection error (px) of each usable observation, and their indices."""
    idx = [i for i, o in enumerate(observations) if o.kf in poses and o.lm in points]
    if not idx:
        return np.zeros(0), idx
    errs = np.empty(len(idx))
    by_kf: dict[int, list[int]] = {}
    for n, i in enumerate(idx):
        by_kf.setdefault(observations[i].kf, []).append(n)
    for kf, ns in by_kf.items():
        X = np.array([points[observations[idx[n]].lm] for n in ns])
        uv = np.array([observations[idx[n]].uv for n in ns])
        errs[ns] = reprojection_errors(K, inv_se3(poses[kf]), X, uv)
    return errs, idx


def mean_reprojection_error(
    K: np.ndarray,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation],
    cap_px: float = 50.0,
) -> float:
    """Mean left-image reprojection error (px, each capped at ``cap_px``)."""
    errs, _ = observation_errors(K, poses, points, observations)
    return float(np.minimum(errs, cap_px).mean()) if len(errs) else 0.0


def refine_window(
    K: np.ndarray,
    baseline_mm: float,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation],
    fixed: list[int] | None = None,
    cfg: WindowConfig | None = None,
) -> WindowResult:
    """Jointly refine keyframe poses ``T_wc`` and map points by robust bundle adjustment.

    ``fixed``: keyframe ids with a tight prior (default: the smallest id). Returns the
    refined values (unchanged input on failure) and the mean reprojection error before and
    after.
    """
    import gtsam

    cfg = cfg or WindowConfig()
    before = mean_reprojection_error(K, poses, points, observations)
    if not poses or not observations:
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)
    fixed = fixed if fixed is not None else [min(poses)]

    def X(i: int) -> int:
        return gtsam.symbol("x", i)

    def L(j: int) -> int:
        return gtsam.symbol("l", j)

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    cal_st = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, float(baseline_mm))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
    mono_noise = gtsam.noiseModel.Robust.Create(
        huber, gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma)
    )
    st_noise = gtsam.noiseModel.Robust.Create(
        huber,
        gtsam.noiseModel.Diagonal.Sigmas(
            np.array([cfg.pixel_sigma, cfg.right_sigma, cfg.pixel_sigma])
        ),
    )

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    used_lm: set[int] = set()
    n_obs_lm: dict[int, int] = {}
    stereo_lm: set[int] = set()
    for o in observations:
        if o.kf in poses and o.lm in points:
            n_obs_lm[o.lm] = n_obs_lm.get(o.lm, 0) + 1
            if np.isfinite(o.depth_mm) and o.depth_mm > cfg.min_depth_mm:
                stereo_lm.add(o.lm)
    for o in observations:
        if o.kf not in poses or o.lm not in points:
            continue
        # a landmark needs depth or two views to be determined
        if o.lm not in stereo_lm and n_obs_lm[o.lm] < 2:
            continue
        u, v = float(o.uv[0]), float(o.uv[1])
        if np.isfinite(o.depth_mm) and o.depth_mm > cfg.min_depth_mm:
            ur = u - fx * baseline_mm / o.depth_mm
            graph.add(
                gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(u, ur, v), st_noise, X(o.kf), L(o.lm), cal_st
                )
            )
        else:
            graph.add(
                gtsam.GenericProjectionFactorCal3_S2(
                    gtsam.Point2(u, v), mono_noise, X(o.kf), L(o.lm), cal
                )
            )
        used_lm.add(o.lm)
    if not used_lm:
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)
    prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, cfg.prior_rot_sigma_rad), np.full(3, cfg.prior_trans_sigma_mm)]
    )
    for i, T in poses.items():
        values.insert(X(i), gtsam.Pose3(np.asarray(T, dtype=np.float64)))
    for i in fixed:
        if i in poses:
            graph.add(
                gtsam.PriorFactorPose3(
                    X(i), gtsam.Pose3(np.asarray(poses[i], dtype=np.float64)), prior
                )
            )
    for j in used_lm:
        values.insert(L(j), gtsam.Point3(*np.asarray(points[j], dtype=np.float64)))
    # a keyframe without any observation would make the system singular: pin it softly
    seen = {o.kf for o in observations if o.lm in used_lm}
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 1e3)
    for i in poses:
        if i not in seen and i not in fixed:
            graph.add(
                gtsam.PriorFactorPose3(
                    X(i), gtsam.Pose3(np.asarray(poses[i], dtype=np.float64)), weak
                )
            )
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setVerbosityLM("SILENT")
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = opt.optimize()
        iters = int(opt.iterations())
    except RuntimeError:
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)
    new_poses = {i: result.atPose3(X(i)).matrix() for i in poses}
    new_points = dict(points)
    for j in used_lm:
        new_points[j] = np.asarray(result.atPoint3(L(j)), dtype=np.float64).reshape(3)
    after = mean_reprojection_error(K, new_poses, new_points, observations)
    if not np.isfinite(after) or after > before * 1.5 + 1.0:
        return WindowResult(dict(poses), dict(points), before, before, iters, ok=False)
    errs, idx = observation_errors(K, new_poses, {j: new_points[j] for j in used_lm}, observations)
    limit = 3.0 * cfg.pixel_sigma * cfg.huber_k * 2
    outl = {(observations[i].kf, observations[i].lm) for e, i in zip(errs, idx) if e > limit}
    return WindowResult(new_poses, new_points, before, after, iters, ok=True, outliers=outl)
