"""Small pure geometry functions for the tracker: SE(3), projection, two-view and PnP poses.

Conventions: pixel coordinates (x, y) with integer values at pixel centres (OpenCV's);
camera frame x right, y down, z forward; lengths in millimetres. ``T_ab`` is the 4x4
rigid transform that maps points from frame ``b`` into frame ``a``
(``X_a = T_ab @ X_b``); ``T_wc`` is camera-to-world. Images are assumed rectified and
undistorted (no distortion coefficients anywhere here).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# ---- SE(3) ------------------------------------------------------------------------------


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 rigid transform from a 3x3 rotation and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, without a general matrix inverse."""
    R = T[:3, :3]
    t = T[:3, 3]
    return se3(R.T, -R.T @ t)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply ``T`` (4x4) to points ``X`` (N,3) -> (N,3)."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    return X @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (0..180)."""
    c = (np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """Axis-angle (radians) -> 3x3 rotation."""
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def pose_from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV (rvec, tvec) -> 4x4 transform (object -> camera)."""
    return se3(rodrigues_to_matrix(rvec), np.asarray(tvec).reshape(3))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two vectors in degrees; 0 if either is zero."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))))


# ---- projection -------------------------------------------------------------------------


def project(K: np.ndarray, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points (N,3) mm -> (pixels (N,2), z-depth (N,) mm).

    Points with z <= 0 get NaN pixels.
    """
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def backproject(K: np.ndarray, pts: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Pixels (N,2) with z-depth (N,) mm -> camera-frame points (N,3) mm."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth, dtype=np.float64).reshape(-1)
    x = (pts[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (pts[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def predict_keypoints(
    K: np.ndarray, pts: np.ndarray, X_ref: np.ndarray, T_cr: np.ndarray
) -> np.ndarray:
    """Where a reference view's keypoints ``pts`` (N,2) appear in a camera at ``T_cr``
    (reference -> camera): those with a 3D point ``X_ref`` (N,3 mm, NaN rows unknown) are
    projected; the others (and points behind the camera) move by the median shift of the
    projected ones (no shift when none projects)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(X_ref, dtype=np.float64).reshape(-1, 3)
    has = np.isfinite(X).all(1)
    out = pts.copy()
    if has.any():
        uv, z = project(K, transform_points(T_cr, X[has]))
        good = np.isfinite(uv).all(1) & (z > 0)
        idx = np.flatnonzero(has)[good]
        out[idx] = uv[good]
        if len(idx):
            shift = np.median(uv[good] - pts[idx], axis=0)
            rest = np.ones(len(pts), bool)
            rest[idx] = False
            out[rest] += shift
    return out


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Rectified disparity (px, left minus right x) -> z-depth (mm); NaN where d <= 0."""
    d = np.asarray(disparity, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = fx * baseline_mm / d
    z[~(d > 0)] = np.nan
    return z


def reprojection_errors(
    K: np.ndarray, T_cw: np.ndarray, X_w: np.ndarray, pts: np.ndarray
) -> np.ndarray:
    """Pixel distance between ``pts`` (N,2) and world points ``X_w`` (N,3) seen by ``T_cw``."""
    uv, z = project(K, transform_points(T_cw, X_w))
    err = np.linalg.norm(uv - np.asarray(pts, dtype=np.float64).reshape(-1, 2), axis=1)
    err[~np.isfinite(err)] = np.inf
    return err


# ---- two-view and PnP -------------------------------------------------------------------


@dataclass
class RelativePose:
    """Result of :func:`essential_pose`: ``x1 = R @ x0 + t_dir * s`` for an unknown s > 0.

    ``t_dir`` is a unit vector (zero when the estimate failed); ``inliers`` is a boolean
    mask over the input correspondences (those passing MAGSAC++ and the cheirality check).
    """

    ok: bool
    R: np.ndarray
    t_dir: np.ndarray
    inliers: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


# USAC's local optimisations by name: MAGSAC++'s sigma consensus, LO-RANSAC's inner
# least-squares loop, graph-cut RANSAC's
LO_METHODS = {
    "sigma": cv2.LOCAL_OPTIM_SIGMA,
    "inner": cv2.LOCAL_OPTIM_INNER_LO,
    "gc": cv2.LOCAL_OPTIM_GC,
}


def _usac_params(
    threshold_px: float,
    confidence: float,
    max_iters: int,
    seed: int = 0,
    lo_iterations: int = 10,
    lo_method: str = "sigma",
) -> cv2.UsacParams:
    p = cv2.UsacParams()
    p.threshold = float(threshold_px)
    p.confidence = float(confidence)
    p.maxIterations = int(max_iters)
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_MAGSAC
    # local optimisation of each new best model (LO_METHODS); 0 iterations: none
    if lo_method not in LO_METHODS:
        raise ValueError(f"lo_method {lo_method!r}: choose from {', '.join(LO_METHODS)}")
    p.loMethod = LO_METHODS[lo_method] if lo_iterations > 0 else cv2.LOCAL_OPTIM_NULL
    p.loIterations = max(int(lo_iterations), 1)
    p.loSampleSize = 14
    p.final_polisher = cv2.MAGSAC
    p.final_polisher_iterations = 10
    p.randomGeneratorState = int(seed)  # deterministic for a given seed
    return p


def essential_pose(
    pts0: np.ndarray,
    pts1: np.ndarray,
    K: np.ndarray,
    threshold_px: float = 1.0,
    confidence: float = 0.999,
    max_iters: int = 1000,
) -> RelativePose:
    """Relative pose of view 1 w.r.t. view 0 from pixel correspondences, MAGSAC++.

    ``cv2.findEssentialMat(method=USAC_MAGSAC)`` on pixel coordinates with ``K`` (the
    threshold is in pixels), then ``cv2.recoverPose`` for R and the unit translation.
    Points map as ``x1 = R @ x0 + t``: R, t are ``T_10``'s rotation and direction.
    """
    p0 = np.ascontiguousarray(np.asarray(pts0, dtype=np.float64).reshape(-1, 2))
    p1 = np.ascontiguousarray(np.asarray(pts1, dtype=np.float64).reshape(-1, 2))
    n = len(p0)
    fail = RelativePose(False, np.eye(3), np.zeros(3), np.zeros(n, bool))
    if n < 8:
        return fail
    K = np.asarray(K, dtype=np.float64)
    try:
        E, mask = cv2.findEssentialMat(
            p0,
            p1,
            K,
            method=cv2.USAC_MAGSAC,
            prob=confidence,
            threshold=threshold_px,
            maxIters=max_iters,
        )
    except cv2.error:
        return fail
    if E is None or mask is None or E.shape != (3, 3):
        # several solutions stacked, or none: take the first 3x3 if any
        if E is None or E.shape[0] < 3:
            return fail
        E = E[:3]
    mask = mask.reshape(-1).astype(np.uint8)
    if mask.sum() < 5:
        return fail
    try:
        # distanceThresh: OpenCV's default (50 x the unit baseline) drops every point of a
        # short-baseline pair (endoscope frames move ~1 mm at ~50 mm depth)
        # only MAGSAC++'s inliers: recoverPose triangulates every point it is given and
        # then drops the masked ones, so the outliers' triangulation is wasted work
        sel = np.flatnonzero(mask)
        _, R, t, mask2, _ = cv2.recoverPose(
            E, p0[sel], p1[sel], K, distanceThresh=1e6, mask=mask[sel].reshape(-1, 1).copy()
        )
    except cv2.error:
        return fail
    inl = np.zeros(n, bool)
    inl[sel[mask2.reshape(-1) > 0]] = True
    t = t.reshape(3)
    nt = np.linalg.norm(t)
    if nt < 1e-12 or inl.sum() < 5:
        return fail
    return RelativePose(True, R, t / nt, inl)


@dataclass
class PnPResult:
    """Result of :func:`pnp_pose`: ``T_cr`` maps reference-frame points (mm) into the camera.

    ``inliers`` is a boolean mask over the input correspondences.
    """

    ok: bool
    T_cr: np.ndarray
    inliers: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def even_subset(n: int, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` items, evenly spaced (all when ``max_points``
    is 0 or at least ``n``)."""
    if max_points <= 0 or n <= max_points:
        return np.arange(n)
    # steps of (n - 1) / (max_points - 1) > 1: the rounded indices are distinct
    return np.linspace(0, n - 1, max_points).round().astype(np.int64)


def pnp_pose(
    X_ref: np.ndarray,
    pts: np.ndarray,
    K: np.ndarray,
    threshold_px: float = 2.0,
    confidence: float = 0.999,
    max_iters: int = 1000,
    refine: bool = True,
    seed: int = 0,
    lo_iterations: int = 10,
    lo_method: str = "sigma",
    max_points: int = 0,
) -> PnPResult:
    """Camera pose from 3D points (N,3, mm, reference frame) and their pixels (N,2).

    ``cv2.solvePnPRansac`` with USAC (MAGSAC scoring; ``lo_iterations`` of local
    optimisation per new best model, 0 for none, of the kind ``lo_method`` names in
    ``LO_METHODS``), then a Levenberg-Marquardt refinement on the inliers. Returns ``T_cr`` (reference -> camera). ``seed`` is
    USAC's random state: the result is deterministic for a given seed. ``max_points`` > 0
    runs RANSAC on at most that many correspondences, evenly spaced in the given order; the
    inliers are then those of all correspondences under its pose, and the refinement uses them.
    """
    X = np.ascontiguousarray(np.asarray(X_ref, dtype=np.float64).reshape(-1, 3))
    p = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
    n = len(X)
    fail = PnPResult(False, np.eye(4), np.zeros(n, bool))
    if n < 6:
        return fail
    K = np.asarray(K, dtype=np.float64)
    params = _usac_params(threshold_px, confidence, max_iters, seed, lo_iterations, lo_method)
    sub = even_subset(n, max_points)
    try:
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(X[sub], p[sub], K, None, params=params)
    except cv2.error:
        return fail
    if not ok or inl is None or len(inl) < 6:
        return fail
    if len(sub) == n:
        mask = np.zeros(n, bool)
        mask[np.asarray(inl).reshape(-1)] = True
    else:
        mask = reprojection_errors(K, pose_from_rvec_tvec(rvec, tvec), X, p) < threshold_px
        if mask.sum() < 6:
            return fail
    if refine:
        try:
            rvec, tvec = cv2.solvePnPRefineLM(X[mask], p[mask], K, None, rvec, tvec)
        except cv2.error:
            pass
    T = pose_from_rvec_tvec(rvec, tvec)
    # re-score all correspondences with the refined pose
    err = reprojection_errors(K, T, X, p)
    mask2 = err < threshold_px
    if mask2.sum() >= 6:
        mask = mask2
    return PnPResult(True, T, mask)


def sampson_errors_px(
    pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Sampson epipolar distance (px) of pixel pairs under the motion ``x1 = R x0 + t``."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    x0 = np.c_[np.asarray(pts0, np.float64).reshape(-1, 2), np.ones(len(pts0))]
    x1 = np.c_[np.asarray(pts1, np.float64).reshape(-1, 2), np.ones(len(pts1))]
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(num / den)


@dataclass
class PoseCheck:
    """Agreement between a metric PnP pose and the MAGSAC++ essential-matrix estimate.

    ``support_ratio``: matches that PnP's motion explains epipolarly (Sampson distance under
    the threshold) divided by those the essential matrix explains; the angles are reported
    for information (at short baselines the essential matrix's direction is ill-posed:
    the rotation/translation ambiguity), the decision uses the ratio and the rotation.
    """

    rotation_diff_deg: float
    direction_diff_deg: float  # NaN when the translation is too short to have a direction
    support_ratio: float
    consistent: bool


def check_poses(
    T_cr_pnp: np.ndarray,
    rel: RelativePose,
    pts0: np.ndarray | None = None,
    pts1: np.ndarray | None = None,
    K: np.ndarray | None = None,
    threshold_px: float = 1.0,
    min_support_ratio: float = 0.8,
    max_rotation_deg: float = 5.0,
    min_translation_mm: float = 0.5,
) -> PoseCheck:
    """Compare PnP's ``T_cr`` (view 0 = reference -> view 1) with the essential estimate.

    With the correspondences (``pts0``, ``pts1``, ``K``) the check is epipolar support;
    without them only the rotation difference is tested.
    """
    if not rel.ok:
        return PoseCheck(float("nan"), float("nan"), float("nan"), False)
    dR = rotation_angle_deg(T_cr_pnp[:3, :3] @ rel.R.T)
    t = T_cr_pnp[:3, 3]
    dt = (
        angle_between_deg(t, rel.t_dir) if np.linalg.norm(t) >= min_translation_mm else float("nan")
    )
    ratio = float("nan")
    ok = dR <= max_rotation_deg
    if pts0 is not None and pts1 is not None and K is not None and np.linalg.norm(t) > 1e-9:
        e_pnp = sampson_errors_px(pts0, pts1, K, T_cr_pnp[:3, :3], t / np.linalg.norm(t))
        n_ess = max(rel.n_inliers, 1)
        ratio = float(np.sum(e_pnp < threshold_px)) / n_ess
        ok = ok and ratio >= min_support_ratio
    return PoseCheck(dR, dt, ratio, bool(ok))


def median_parallax_px(
    pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, R_10: np.ndarray
) -> float:
    """Median image motion (px) left after removing the rotation ``R_10`` (view 0 -> 1).

    Rotation-compensated parallax: the part of the flow that translation causes.
    """
    p0 = np.asarray(pts0, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(pts1, dtype=np.float64).reshape(-1, 2)
    if len(p0) == 0:
        return 0.0
    H = K @ R_10 @ np.linalg.inv(K)
    h = np.c_[p0, np.ones(len(p0))] @ H.T
    warped = h[:, :2] / h[:, 2:3]
    return float(np.median(np.linalg.norm(warped - p1, axis=1)))


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, float]:
    """Least-squares ``dst ~ s * R @ src + t`` (points (N,3)); returns (4x4 [R|t], s)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return se3(R, t), s
