"""Sliding-window refinement of keyframe poses and map points with GTSAM.

Keyframe poses are camera-to-world ``T_wc`` (mm) — GTSAM's camera pose convention, with
the camera looking along +z, x right, y down — and map points are world points (mm).
An observation with a z-depth becomes a ``GenericStereoFactor3D`` on the rectified rig
(``u_right = u_left - fx * baseline / z``); one without depth becomes a
``GenericProjectionFactorCal3_S2``. All image factors use a Huber loss; the oldest
keyframe of the window gets a tight prior (the gauge), and Levenberg-Marquardt solves it.
gtsam is imported inside the functions so the module imports cheaply.

The observation list becomes arrays once (:class:`ObservationArrays`): the window checks,
the GTSAM keys and the reprojection errors are numpy over them, and the only Python loop
left per observation hands its factor to GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ride_vo.geometry import inv_se3, reprojection_errors

SYMBOL_INDEX_BITS = 56  # gtsam.Symbol(c, j).key() == ord(c) << 56 | j, 0 <= j < 2**56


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
    # Levenberg-Marquardt stops when an iteration lowers the error by less than this share
    # (GTSAM's default: 1e-5; the last iterations move poses by micrometres)
    relative_error_tol: float = 1e-3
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


@dataclass
class ObservationArrays:
    """A list of :class:`Observation` as arrays, in the list's order: ``kf``, ``lm``
    (N,) int64, ``uv`` (N,2) px, ``depth_mm`` (N,) mm (NaN: no depth)."""

    kf: np.ndarray
    lm: np.ndarray
    uv: np.ndarray
    depth_mm: np.ndarray

    @classmethod
    def of(cls, observations: list[Observation]) -> ObservationArrays:
        n = len(observations)
        return cls(
            np.fromiter((o.kf for o in observations), np.int64, n),
            np.fromiter((o.lm for o in observations), np.int64, n),
            np.array([o.uv for o in observations], dtype=np.float64).reshape(n, 2),
            np.fromiter((o.depth_mm for o in observations), np.float64, n),
        )

    @classmethod
    def as_arrays(cls, observations: list[Observation] | ObservationArrays) -> ObservationArrays:
        return observations if isinstance(observations, cls) else cls.of(observations)

    @classmethod
    def concat(cls, parts: list[ObservationArrays]) -> ObservationArrays:
        """The observations of ``parts``, one after the other."""
        if not parts:
            return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS))

    def take(self, idx: np.ndarray) -> ObservationArrays:
        """The observations ``idx``, in that order."""
        return ObservationArrays(*(getattr(self, f)[idx] for f in FIELDS))

    def __len__(self) -> int:
        return len(self.kf)


FIELDS = ("kf", "lm", "uv", "depth_mm")


def symbol_keys(char: str, ids: np.ndarray) -> list[int]:
    """``gtsam.symbol(char, j)`` of every id ``j`` (the 64-bit key ``ord(char) << 56 | j``),
    as Python ints."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids.size and (ids.min() < 0 or ids.max() >= 1 << SYMBOL_INDEX_BITS):
        raise ValueError(f"gtsam symbol index outside [0, 2**{SYMBOL_INDEX_BITS})")
    return ((ord(char) << SYMBOL_INDEX_BITS) | ids.astype(np.uint64)).tolist()


def lookup(ids: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row in ``table`` (unique ids) of each of ``ids``, and whether it is there at all
    (absent ids get row 0)."""
    ids = np.asarray(ids, dtype=np.int64)
    if len(table) == 0:
        return np.zeros(len(ids), np.int64), np.zeros(len(ids), bool)
    order = np.argsort(table, kind="stable")
    pos = np.minimum(np.searchsorted(table[order], ids), len(table) - 1)
    found = table[order[pos]] == ids
    return np.where(found, order[pos], 0), found


def point_table(points: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Landmark ids (M,) and world points (M,3) mm of ``points``, in its order."""
    ids = np.fromiter(points.keys(), np.int64, len(points))
    X = np.array(list(points.values()), dtype=np.float64).reshape(len(points), 3)
    return ids, X


def usable_observations(
    obs: ObservationArrays, poses: dict[int, np.ndarray], lm_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Which observations have their keyframe in ``poses`` and their landmark in
    ``lm_ids`` (N,) bool, and the landmark's row in ``lm_ids`` (N,)."""
    row, has_point = lookup(obs.lm, lm_ids)
    has_pose = np.isin(obs.kf, np.fromiter(poses.keys(), np.int64, len(poses)))
    return has_point & has_pose, row


def errors_by_keyframe(
    K: np.ndarray, poses: dict[int, np.ndarray], kf: np.ndarray, X: np.ndarray, uv: np.ndarray
) -> np.ndarray:
    """Left-image reprojection error (px; inf behind the camera) of world points ``X``
    (N,3) seen at ``uv`` (N,2) by keyframes ``kf`` (N,): one :func:`reprojection_errors`
    per keyframe, over its observations in order."""
    errs = np.empty(len(kf))
    for k in dict.fromkeys(kf.tolist()):
        rows = np.flatnonzero(kf == k)
        errs[rows] = reprojection_errors(K, inv_se3(poses[k]), X[rows], uv[rows])
    return errs


def capped_mean(errs: np.ndarray, cap_px: float = 50.0) -> float:
    """Mean of ``errs`` each capped at ``cap_px`` (0 when empty)."""
    return float(np.minimum(errs, cap_px).mean()) if len(errs) else 0.0


def observation_errors(
    K: np.ndarray,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation] | ObservationArrays,
) -> tuple[np.ndarray, list[int]]:
    """Left-image reprojection error (px) of each usable observation (keyframe in
    ``poses``, landmark in ``points``), and their indices."""
    obs = ObservationArrays.as_arrays(observations)
    lm_ids, X = point_table(points)
    usable, row = usable_observations(obs, poses, lm_ids)
    idx = np.flatnonzero(usable)
    if not len(idx):
        return np.zeros(0), []
    return errors_by_keyframe(K, poses, obs.kf[idx], X[row[idx]], obs.uv[idx]), idx.tolist()


def mean_reprojection_error(
    K: np.ndarray,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation] | ObservationArrays,
    cap_px: float = 50.0,
) -> float:
    """Mean left-image reprojection error (px, each capped at ``cap_px``)."""
    errs, _ = observation_errors(K, poses, points, observations)
    return capped_mean(errs, cap_px)


def graph_observations(
    obs: ObservationArrays, usable: np.ndarray, min_depth_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which observations enter the graph (N,) bool, and which are stereo (N,) bool.

    Of the ``usable`` ones, a stereo observation has a finite depth above
    ``min_depth_mm``; a landmark needs a stereo observation or two views to be
    determined, else its observations stay out.
    """
    with np.errstate(invalid="ignore"):
        stereo = np.isfinite(obs.depth_mm) & (obs.depth_mm > min_depth_mm)
    _, inv, count = np.unique(obs.lm[usable], return_inverse=True, return_counts=True)
    determined = count >= 2
    determined[inv[stereo[usable]]] = True
    used = usable.copy()
    used[usable] = determined[inv]
    return used, stereo & used


def add_image_factors(
    graph,
    K: np.ndarray,
    baseline_mm: float,
    obs: ObservationArrays,
    idx: np.ndarray,
    stereo: np.ndarray,
    stereo_noise,
    mono_noise,
) -> None:
    """Append one image factor per observation ``idx`` (in order) to the GTSAM ``graph``:
    stereo where ``stereo[idx]``, else a monocular projection. Keys ``x<kf>``, ``l<lm>``."""
    import gtsam

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    cal_st = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, float(baseline_mm))
    u, v = obs.uv[idx, 0], obs.uv[idx, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ur = u - fx * baseline_mm / obs.depth_mm[idx]
    add, stereo_factor, mono_factor = (
        graph.add,
        gtsam.GenericStereoFactor3D,
        gtsam.GenericProjectionFactorCal3_S2,
    )
    point, stereo_point = gtsam.Point2, gtsam.StereoPoint2
    # Python floats and ints cross into C++ fastest
    for st, xk, lk, ui, vi, uri in zip(
        stereo[idx].tolist(),
        symbol_keys("x", obs.kf[idx]),
        symbol_keys("l", obs.lm[idx]),
        u.tolist(),
        v.tolist(),
        ur.tolist(),
    ):
        if st:
            add(stereo_factor(stereo_point(ui, uri, vi), stereo_noise, xk, lk, cal_st))
        else:
            add(mono_factor(point(ui, vi), mono_noise, xk, lk, cal))


def refine_window(
    K: np.ndarray,
    baseline_mm: float,
    poses: dict[int, np.ndarray],
    points: dict[int, np.ndarray],
    observations: list[Observation] | ObservationArrays,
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
    obs = ObservationArrays.as_arrays(observations)
    if not poses or not len(obs):
        before = mean_reprojection_error(K, poses, points, obs)
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)
    fixed = fixed if fixed is not None else [min(poses)]
    lm_ids, X0 = point_table(points)
    usable, row = usable_observations(obs, poses, lm_ids)
    iu = np.flatnonzero(usable)
    before = capped_mean(errors_by_keyframe(K, poses, obs.kf[iu], X0[row[iu]], obs.uv[iu]))
    used, stereo = graph_observations(obs, usable, cfg.min_depth_mm)
    ig = np.flatnonzero(used)
    if not len(ig):
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)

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
    add_image_factors(graph, K, baseline_mm, obs, ig, stereo, st_noise, mono_noise)

    pose_ids = list(poses)
    pose_key = dict(zip(pose_ids, symbol_keys("x", pose_ids)))
    pose3 = {i: gtsam.Pose3(np.asarray(T, dtype=np.float64)) for i, T in poses.items()}
    values = gtsam.Values()
    for i, key in pose_key.items():
        values.insert(key, pose3[i])
    prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, cfg.prior_rot_sigma_rad), np.full(3, cfg.prior_trans_sigma_mm)]
    )
    for i in fixed:
        if i in poses:
            graph.add(gtsam.PriorFactorPose3(pose_key[i], pose3[i], prior))
    lm_rows = np.unique(row[ig])  # the graph's landmarks, as rows of lm_ids / X0
    for key, X in zip(symbol_keys("l", lm_ids[lm_rows]), X0[lm_rows]):
        values.insertPoint3(key, X)
    # a keyframe without any observation would make the system singular: pin it softly
    seen = set(obs.kf[ig].tolist())
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 1e3)
    for i, key in pose_key.items():
        if i not in seen and i not in fixed:
            graph.add(gtsam.PriorFactorPose3(key, pose3[i], weak))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    params.setVerbosityLM("SILENT")
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = opt.optimize()
        iters = int(opt.iterations())
    except RuntimeError:
        return WindowResult(dict(poses), dict(points), before, before, 0, ok=False)

    new_poses = {i: result.atPose3(key).matrix() for i, key in pose_key.items()}
    # extractPoint3: every Point3 of the result in key order, i.e. by ascending landmark id
    X1 = X0.copy()
    X1[lm_rows[np.argsort(lm_ids[lm_rows])]] = gtsam.utilities.extractPoint3(result)
    new_points = dict(points)
    new_points.update(zip(lm_ids[lm_rows].tolist(), X1[lm_rows]))
    after = capped_mean(errors_by_keyframe(K, new_poses, obs.kf[iu], X1[row[iu]], obs.uv[iu]))
    if not np.isfinite(after) or after > before * 1.5 + 1.0:
        return WindowResult(dict(poses), dict(points), before, before, iters, ok=False)
    errs = errors_by_keyframe(K, new_poses, obs.kf[ig], X1[row[ig]], obs.uv[ig])
    limit = 3.0 * cfg.pixel_sigma * cfg.huber_k * 2
    out = ig[errs > limit]
    outl = set(zip(obs.kf[out].tolist(), obs.lm[out].tolist()))
    return WindowResult(new_poses, new_points, before, after, iters, ok=True, outliers=outl)
