"""Relative pose estimation (the paper's Table I) and its stereo / temporal / rolled variants.

A :class:`PosePair` holds two raw (distorted) grayscale images, each with its intrinsics
``K`` and distortion ``D``, and the ground-truth relative pose ``(R, t)`` that maps points
of camera 0 into camera 1 (``x1 = R @ x0 + t``, t in mm; only its direction is scored).

- stereo pairs: left -> right of one frame, truth = the calibration (``x_r = R x_l + T``).
- temporal pairs: left images ``gap`` frames apart, truth from camera-to-world poses
  ``T_10 = inv(T_wc1) @ T_wc0``.
- rolled pairs: the second image undistorted, then warped by ``S K Rz K^-1`` onto a canvas
  that keeps all content (``S`` a shift); its camera becomes ``K' = S K`` rotated by Rz, so
  the truth becomes ``(Rz R, Rz t)``. A positive roll turns the image counter-clockwise as
  displayed.
- SCARED keyframe pairs: the paper's sampling (:func:`sample_keyframe_pairs`).

Pose from the essential matrix with OpenCV MAGSAC++ (:func:`ride_vo.geometry.essential_pose`)
on keypoints undistorted into camera 0's pinhole ``K`` (so two cameras with different
intrinsics share one essential-matrix model); error = max(rotation, translation-direction)
in degrees, AUC at 5/10/20 degrees with failures as infinite.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ride_vo.eval.metrics import DEFAULT_AUC_THRESHOLDS, pose_auc, pose_error
from ride_vo.eval.rotation import warp_on_background

DEFAULT_GAPS = (1, 3, 6)
DEFAULT_ROLLS = (0, 45, 90, 135, 180)


@dataclass
class PosePair:
    """Two raw grayscale views with intrinsics and the truth ``x1 = R @ x0 + t`` (mm)."""

    name: str
    image0: np.ndarray
    image1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    R: np.ndarray
    t: np.ndarray
    D0: np.ndarray = field(default_factory=lambda: np.zeros(5))
    D1: np.ndarray = field(default_factory=lambda: np.zeros(5))
    meta: dict = field(default_factory=dict)


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def relative_from_poses(T_wc0: np.ndarray, T_wc1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of ``T_10 = inv(T_wc1) @ T_wc0``: maps camera-0 points into camera 1 (mm)."""
    T = np.linalg.inv(np.asarray(T_wc1, np.float64)) @ np.asarray(T_wc0, np.float64)
    return T[:3, :3], T[:3, 3]


def roll_matrix(angle_deg: float) -> np.ndarray:
    """Rotation about the optical axis that turns the image CCW (as displayed) by angle."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_image(
    gray: np.ndarray, K: np.ndarray, D: np.ndarray | None, angle_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undistort, then roll about the optical axis onto a canvas that keeps all content.

    Returns (rolled uint8 image, its pinhole intrinsics K' (no distortion), Rz) with
    ``x_cam' = Rz @ x_cam``. Empty canvas areas get the image's mean gray.
    """
    gray = _gray(gray)
    K = np.asarray(K, np.float64)
    h, w = gray.shape
    und = gray if D is None or not np.any(D) else cv2.undistort(gray, K, np.asarray(D, float))
    Rz = roll_matrix(angle_deg)
    A = K @ Rz @ np.linalg.inv(K)
    A /= A[2, 2]
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    rc = corners @ A[:2, :2].T + A[:2, 2]
    lo = rc.min(0)
    span = rc.max(0) - lo
    W, Hh = int(np.ceil(np.round(span[0], 6))), int(np.ceil(np.round(span[1], 6)))
    S = np.array([[1.0, 0, -lo[0] - 0.5], [0, 1.0, -lo[1] - 0.5], [0, 0, 1.0]])
    M = S @ A
    out = warp_on_background(und, M, (W, Hh), float(gray.mean()))
    return out, S @ K, Rz


def rolled_pair(pair: PosePair, angle_deg: float) -> PosePair:
    """The pair with its second image rolled by ``angle_deg`` and the truth composed."""
    img1, K1, Rz = roll_image(pair.image1, pair.K1, pair.D1, angle_deg)
    return PosePair(
        f"{pair.name}@roll{angle_deg:g}",
        pair.image0,
        img1,
        pair.K0,
        K1,
        Rz @ pair.R,
        Rz @ pair.t,
        pair.D0,
        np.zeros(5),
        {**pair.meta, "roll": float(angle_deg)},
    )


# ---- pair builders ----------------------------------------------------------------------


def stereo_pairs(frames: Iterable, calibration) -> list[PosePair]:
    """Left/right pair of every frame; truth = the stereo calibration (R, T)."""
    c = calibration
    out = []
    for f in frames:
        if f.right is None:
            continue
        out.append(
            PosePair(
                f"stereo-{f.index}",
                _gray(f.left),
                _gray(f.right),
                c.K_left,
                c.K_right,
                np.asarray(c.R, float),
                np.asarray(c.T, float).reshape(3),
                np.asarray(c.D_left, float).ravel(),
                np.asarray(c.D_right, float).ravel(),
                {"frame": f.index, "kind": "stereo"},
            )
        )
    return out


def temporal_pairs(
    images: Sequence[np.ndarray],
    poses: Sequence[np.ndarray | None],
    K: np.ndarray,
    D: np.ndarray | None,
    gaps: Iterable[int] = DEFAULT_GAPS,
    names: Sequence[str] | None = None,
    step: int = 1,
    unreadable: list[str] | None = None,
) -> list[PosePair]:
    """Pairs (i, i + gap) of one camera with their truth from ``T_wc`` poses (mm).

    ``step``: take every ``step``-th start frame. Frames whose pose is None are skipped;
    so are those whose image is None (unreadable): the names of the pairs they cost are
    appended to ``unreadable`` when it is given.
    """
    D = np.zeros(5) if D is None else np.asarray(D, float).ravel()
    names = names or [str(i) for i in range(len(images))]
    out = []
    for g in gaps:
        for i in range(0, len(images) - g, step):
            j = i + g
            if poses[i] is None or poses[j] is None:
                continue
            if images[i] is None or images[j] is None:
                if unreadable is not None:
                    unreadable.append(f"gap{g}-{names[i]}-{names[j]}")
                continue
            R, t = relative_from_poses(poses[i], poses[j])
            out.append(
                PosePair(
                    f"gap{g}-{names[i]}-{names[j]}",
                    _gray(images[i]),
                    _gray(images[j]),
                    K,
                    K,
                    R,
                    t,
                    D,
                    D,
                    {"gap": int(g), "kind": "temporal"},
                )
            )
    return out


def sample_keyframe_pairs(
    n_frames: int,
    overlap: Callable[[int, int], float],
    every: int = 40,
    lo: float = 0.40,
    hi: float = 0.95,
    min_first: float = 0.50,
) -> list[tuple[int, int]]:
    """The paper's SCARED pair sampling over one keyframe sequence of ``n_frames``.

    For every ``every``-th labelled frame i, each later frame j is a pair when
    ``lo <= overlap(i, j) <= hi``; pairs where either frame overlaps frame 0 by less than
    ``min_first`` are discarded. ``overlap(i, j)`` in [0, 1] (see
    :func:`point_cloud_overlap`).
    """
    first = {}

    def ok_first(k: int) -> bool:
        if k not in first:
            first[k] = 1.0 if k == 0 else overlap(0, k)
        return first[k] >= min_first

    pairs = []
    for i in range(0, n_frames, every):
        if not ok_first(i):
            continue
        for j in range(i + 1, n_frames):
            o = overlap(i, j)
            if lo <= o <= hi and ok_first(j):
                pairs.append((i, j))
    return pairs


def point_cloud_overlap(
    points0_cam: np.ndarray,
    T_wc0: np.ndarray,
    T_wc1: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    points1_cam: np.ndarray | None = None,
) -> float:
    """Fraction of frame 0's 3D points (camera-0 frame, mm, (N, 3), NaN = unknown) that
    land inside frame 1's image in front of the camera; with ``points1_cam`` the
    symmetric minimum of both directions."""

    def one_way(P: np.ndarray, Ta: np.ndarray, Tb: np.ndarray) -> float:
        P = np.asarray(P, np.float64).reshape(-1, 3)
        P = P[np.all(np.isfinite(P), 1) & (P[:, 2] > 0)]
        if len(P) == 0:
            return 0.0
        T = np.linalg.inv(Tb) @ Ta
        Q = P @ T[:3, :3].T + T[:3, 3]
        z = Q[:, 2]
        front = z > 1e-6
        uv = (Q[front] / z[front, None]) @ np.asarray(K, float).T
        w, h = image_size
        inside = (
            (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        )
        return float(inside.sum() / len(P))

    o = one_way(points0_cam, T_wc0, T_wc1)
    if points1_cam is not None:
        o = min(o, one_way(points1_cam, T_wc1, T_wc0))
    return o


def resize_view(gray: np.ndarray, K: np.ndarray, size: tuple[int, int] | None):
    """Resize an image to ``size`` (w, h) and scale its intrinsics to match (pixel centres:
    ``x' = (x + 0.5) s - 0.5``); distortion coefficients are unchanged. None: as is."""
    gray = _gray(gray)
    K = np.asarray(K, np.float64)
    if size is None or (gray.shape[1], gray.shape[0]) == tuple(size):
        return gray, K
    w, h = size
    sx, sy = w / gray.shape[1], h / gray.shape[0]
    interp = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    img = cv2.resize(gray, (int(w), int(h)), interpolation=interp)
    K2 = K.copy()
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 1] *= sx
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return img, K2


def depth_points(depth_mm: np.ndarray, K: np.ndarray, step: int = 8) -> np.ndarray:
    """Camera-frame 3D points (mm, (N, 3)) of a z-depth map sampled every ``step`` px;
    unknown depth (NaN, <= 0) is dropped."""
    d = np.asarray(depth_mm, np.float64)
    ys, xs = np.mgrid[0 : d.shape[0] : step, 0 : d.shape[1] : step]
    z = d[ys, xs].ravel()
    ok = np.isfinite(z) & (z > 0)
    x = (xs.ravel()[ok] - K[0, 2]) / K[0, 0]
    y = (ys.ravel()[ok] - K[1, 2]) / K[1, 1]
    return np.c_[x * z[ok], y * z[ok], z[ok]]


def keyframe_pairs(
    load: Callable[[int], object],
    n_frames: int,
    K: np.ndarray,
    D: np.ndarray | None,
    every: int = 40,
    size: tuple[int, int] | None = (640, 512),
    step_px: int = 8,
    name: str = "",
    **sampling,
) -> list[PosePair]:
    """The paper's SCARED pairs over one keyframe sequence of ``n_frames``.

    ``load(i)`` gives frame i with ``left``, ``depth_mm`` (left z-depth, NaN/0 unknown)
    and ``T_wc`` (mm); frames without depth or pose are dropped (only their depth points
    and poses are kept in memory). Overlap of two frames = the smaller of the two fractions
    of one frame's depth points that project inside the other image
    (:func:`point_cloud_overlap`). Images are resized to ``size`` (640x512 in the paper)
    with K scaled; ``sampling`` goes to :func:`sample_keyframe_pairs` (``lo``, ``hi``,
    ``min_first``).
    """
    kept: list[tuple[int, np.ndarray, np.ndarray]] = []
    wh = None
    for i in range(n_frames):
        f = load(i)
        if getattr(f, "depth_mm", None) is None or getattr(f, "T_wc", None) is None:
            continue
        wh = (f.depth_mm.shape[1], f.depth_mm.shape[0])
        kept.append((i, np.asarray(f.T_wc, np.float64), depth_points(f.depth_mm, K, step_px)))
    if len(kept) < 2:
        return []

    def overlap(a: int, b: int) -> float:
        return point_cloud_overlap(kept[a][2], kept[a][1], kept[b][1], K, wh, kept[b][2])

    Dz = np.zeros(5) if D is None else np.asarray(D, float).ravel()
    out = []
    for a, b in sample_keyframe_pairs(len(kept), overlap, every=every, **sampling):
        (i, Ti, _), (j, Tj, _) = kept[a], kept[b]
        img0, K0 = resize_view(load(i).left, K, size)
        img1, K1 = resize_view(load(j).left, K, size)
        R, t = relative_from_poses(Ti, Tj)
        out.append(
            PosePair(
                f"{name}kf-{i}-{j}",
                img0,
                img1,
                K0,
                K1,
                R,
                t,
                Dz,
                Dz,
                {"kind": "keyframe", "frames": (i, j)},
            )
        )
    return out


# ---- estimation and benchmark -----------------------------------------------------------


def to_common_pinhole(
    pts: np.ndarray, K: np.ndarray, D: np.ndarray | None, K_ref: np.ndarray
) -> np.ndarray:
    """Undistort pixel points of a camera (K, D) and re-project them with ``K_ref``."""
    pts = np.asarray(pts, np.float64).reshape(-1, 1, 2)
    if len(pts) == 0:
        return pts.reshape(0, 2)
    D = np.zeros(5) if D is None else np.asarray(D, np.float64).ravel()
    out = cv2.undistortPoints(pts, np.asarray(K, np.float64), D, P=np.asarray(K_ref, np.float64))
    return out.reshape(-1, 2)


def estimate_pair(
    pair: PosePair,
    kp0: np.ndarray,
    kp1: np.ndarray,
    threshold_px: float = 1.0,
    confidence: float = 0.9999,
) -> tuple[np.ndarray | None, np.ndarray | None, int]:
    """Relative pose (R, t direction) from matched keypoints; (None, None, 0) on failure."""
    from ride_vo.geometry import essential_pose

    p0 = to_common_pinhole(kp0, pair.K0, pair.D0, pair.K0)
    p1 = to_common_pinhole(kp1, pair.K1, pair.D1, pair.K0)
    res = essential_pose(
        p0, p1, pair.K0, threshold_px=threshold_px, confidence=confidence, max_iters=10000
    )
    if not res.ok:
        return None, None, 0
    return res.R, res.t_dir, res.n_inliers


def pose_benchmark(
    pairs: Sequence[PosePair],
    methods: Sequence,
    thresholds: Iterable[float] = DEFAULT_AUC_THRESHOLDS,
    group: Callable[[PosePair], str] | None = None,
    progress: Callable[[int], None] | None = None,
    threshold_px: float = 1.0,
    results: dict | None = None,
) -> dict:
    """Pose AUC of every method over the pairs, optionally per group (e.g. roll angle).

    Returns ``{label: {"auc": {thr: v}, "groups": {g: {"auc":..,"n":..}}, "mean_detected",
    "mean_matched", "failures", "n_pairs", "complete", "pairs": [...]}}``.

    The methods run one after the other over all pairs (those that share features
    together, :func:`feature_groups`). ``results``, when given, is that dict filled in
    place: a method's entry lands when its last pair is done, so a caller that catches
    KeyboardInterrupt (Ctrl-C, SIGTERM) keeps the finished methods; the ones it stopped
    have an entry over the pairs they completed, with ``"complete": False``.
    """
    thresholds = [float(t) for t in thresholds]
    out = {} if results is None else results
    by_feature_group(
        methods,
        out,
        lambda ms, rows: _pose_rows(pairs, ms, rows, group, progress, threshold_px),
        lambda rs, complete: _pose_result(rs, thresholds, complete),
    )
    return out


def by_feature_group(methods: Sequence, out: dict, run, result) -> None:
    """Run ``methods`` one feature group at a time (:func:`feature_groups`): ``run(group,
    rows)`` fills ``rows`` (label -> per-pair entries) and ``result(entries, complete)``
    turns one method's entries into its entry of ``out``. A method's entry lands when its
    group is done; on KeyboardInterrupt (Ctrl-C, SIGTERM) the stopped group's methods get an
    entry over the pairs they completed (``complete`` False) before it propagates. ``out``
    ends in the order of ``methods``."""
    for ms in feature_groups(methods):
        rows: dict[str, list[dict]] = {m.label: [] for m in ms}
        try:
            run(ms, rows)
        except KeyboardInterrupt:
            out.update({k: result(rs, False) for k, rs in rows.items() if rs})
            raise
        out.update({k: result(rs, True) for k, rs in rows.items()})
    ordered = {m.label: out.pop(m.label) for m in methods}
    out.update(ordered)  # in the order given


def feature_groups(methods: Sequence) -> list[list]:
    """``methods`` in groups that share their features: one extractor (``sift:mnn`` and
    ``sift:ratio``), or the alignment modes of one learned extractor (one NetworkCache);
    groups in the order of their first method."""
    groups: dict[object, list] = {}
    for m in methods:
        cache = (getattr(m, "options", None) or {}).get("network_cache")
        key = ("network", id(cache)) if cache is not None else extractor_key(m)
        groups.setdefault(key, []).append(m)
    return list(groups.values())


def _pose_rows(pairs, methods, rows, group, progress, threshold_px) -> None:
    """Each pair's result for each of ``methods`` (one feature group) into ``rows``."""
    cache: dict[tuple, object] = {}
    for p in pairs:
        # features are shared by methods with the same extractor (sift:mnn / sift:ratio)
        # and by pairs with the same first image (rolls); only the current ones are kept
        keep = {id(p.image0), id(p.image1)}
        cache = {k: v for k, v in cache.items() if k[1] in keep}
        for m in methods:
            f0 = _cached(cache, m, p.image0)
            f1 = _cached(cache, m, p.image1)
            idx = m.match(f0, f1)
            R, t, n_in = estimate_pair(
                p, f0.keypoints[idx[:, 0]], f1.keypoints[idx[:, 1]], threshold_px=threshold_px
            )
            rows[m.label].append(
                {
                    "pair": p.name,
                    "group": group(p) if group else "all",
                    "detected": [len(f0), len(f1)],
                    "matched": int(len(idx)),
                    "inliers": int(n_in),
                    "error_deg": pose_error(p.R, p.t, R, t),
                }
            )
            if progress:
                progress(1)


def _pose_result(rows: list[dict], thresholds: list[float], complete: bool) -> dict:
    res = _summarise(rows, thresholds)
    res["groups"] = {
        g: _summarise([r for r in rows if r["group"] == g], thresholds)
        for g in dict.fromkeys(r["group"] for r in rows)
    }
    res["complete"] = complete
    res["pairs"] = rows
    return res


def _cached(cache: dict, m, image: np.ndarray):
    key = (extractor_key(m), id(image))
    if key not in cache:
        cache[key] = m.extract(image)
    return cache[key]


def extractor_key(m) -> str:
    """Methods with equal keys produce identical features."""
    opts = getattr(m, "options", {}) or {}
    return f"{getattr(m, 'name', m.label)}|{sorted(opts.items())}"


def _summarise(rows: list[dict], thresholds: list[float]) -> dict:
    errs = [r["error_deg"] for r in rows]
    return {
        "auc": pose_auc(errs, thresholds),
        "n_pairs": len(rows),
        "failures": int(sum(not np.isfinite(e) for e in errs)),
        "median_error_deg": float(np.median(errs)) if errs else float("nan"),
        "mean_detected": float(np.mean([np.mean(r["detected"]) for r in rows])) if rows else 0.0,
        "mean_matched": float(np.mean([r["matched"] for r in rows])) if rows else 0.0,
    }
