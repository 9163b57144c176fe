"""Depth for keypoints from a rectified stereo pair: dense SGBM or sparse left-right matching.

Inputs are rectified images (row-aligned epipolar lines, the left camera's ``K``); disparity
is ``x_left - x_right`` in pixels and depth is z-depth in mm: ``z = fx * baseline / d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ride_vo.features.base import Features
from ride_vo.geometry import disparity_to_depth


@dataclass
class StereoConfig:
    """SGBM settings. ``min_depth_mm`` sets the disparity search range."""

    min_depth_mm: float = 20.0
    max_depth_mm: float = 300.0
    block_size: int = 5
    uniqueness: int = 10
    lr_max_diff_px: float = 1.0
    lr_check: str = "internal"  # internal: SGBM's own disp12MaxDiff; mirror: a second full pass
    speckle_window: int = 50
    speckle_range: int = 2
    max_disparities: int = 256
    # SGBM on the pair resized by this factor (INTER_AREA); the disparity map comes back to
    # full size (nearest neighbour) in full-size pixels. 0.5: ~5x less time, depth within
    # ~1 % of full size (docs/benchmarks/tracker.md, "Stereo depth at half size")
    scale: float = 1.0


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def num_disparities(fx: float, baseline_mm: float, min_depth_mm: float, cap: int = 256) -> int:
    """Disparity search range (multiple of 16) that reaches ``min_depth_mm``."""
    d = fx * baseline_mm / max(min_depth_mm, 1e-3)
    return int(min(cap, max(16, 16 * int(np.ceil(d / 16.0)))))


def size_problem(
    size: tuple[int, int], fx: float, baseline_mm: float, cfg: StereoConfig
) -> str | None:
    """Why SGBM cannot run on a rectified pair of ``size`` (w, h) px, or None: the
    (``cfg.scale``-resized) pair must be wider than the disparity search plus a block."""
    w, h = int(size[0]), int(size[1])
    ws, hs = int(round(w * cfg.scale)), int(round(h * cfg.scale))
    n = num_disparities(fx * cfg.scale, baseline_mm, cfg.min_depth_mm, cfg.max_disparities)
    if ws > n + cfg.block_size and hs > cfg.block_size:
        return None
    at = f" ({ws}x{hs} at sgbm_scale {cfg.scale})" if cfg.scale != 1 else ""
    return (
        f"{w}x{h} images{at} are too small for stereo depth: SGBM searches {n} disparities "
        f"(depths down to min_depth_mm {cfg.min_depth_mm:g}) with {cfg.block_size} px blocks, "
        f"so it needs more than {n + cfg.block_size} px of width"
    )


def _sgbm(n_disp: int, cfg: StereoConfig, disp12_max_diff: int = -1) -> cv2.StereoSGBM:
    b = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=n_disp,
        blockSize=b,
        P1=8 * b * b,
        P2=32 * b * b,
        disp12MaxDiff=disp12_max_diff,
        uniquenessRatio=cfg.uniqueness,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    fx: float,
    baseline_mm: float,
    cfg: StereoConfig | None = None,
) -> np.ndarray:
    """Dense left disparity (px, float32, NaN = unknown) with a left-right consistency check.

    ``lr_check="mirror"``: the right disparity comes from SGBM on the mirrored pair; a left
    pixel keeps its value when the right image's disparity at ``x - d`` agrees within
    ``lr_max_diff_px``. ``"internal"``: OpenCV's own check (``disp12MaxDiff``) inside one
    pass, about half the time. ``cfg.scale < 1``: the same on the resized pair (thresholds
    in its pixels), the map brought back to the input's size and pixels.
    """
    cfg = cfg or StereoConfig()
    L, R = _gray(left), _gray(right)
    if not 0 < cfg.scale <= 1:
        raise ValueError(f"SGBM scale {cfg.scale!r} must be in (0, 1]")
    if cfg.scale != 1:
        h, w = L.shape[:2]
        Ls = cv2.resize(L, None, fx=cfg.scale, fy=cfg.scale, interpolation=cv2.INTER_AREA)
        Rs = cv2.resize(R, None, fx=cfg.scale, fy=cfg.scale, interpolation=cv2.INTER_AREA)
        # the resized pair's focal length is fx * (its width / the full width)
        d = _disparity(Ls, Rs, fx * Ls.shape[1] / w, baseline_mm, cfg)
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
        return d * np.float32(w / Ls.shape[1])  # float32, as the map
    return _disparity(L, R, fx, baseline_mm, cfg)


def _disparity(
    L: np.ndarray, R: np.ndarray, fx: float, baseline_mm: float, cfg: StereoConfig
) -> np.ndarray:
    """:func:`sgbm_disparity` on a gray pair at its own size."""
    n = num_disparities(fx, baseline_mm, cfg.min_depth_mm, cfg.max_disparities)
    if cfg.lr_check == "internal":
        m = _sgbm(n, cfg, max(1, int(round(cfg.lr_max_diff_px))))
        dl = m.compute(L, R).astype(np.float32) / 16.0
        ok = dl > 0
        z = disparity_to_depth(np.where(ok, dl, 0.0), fx, baseline_mm)
        ok &= np.isfinite(z) & (z >= cfg.min_depth_mm) & (z <= cfg.max_depth_mm)
        return np.where(ok, dl, np.nan).astype(np.float32)
    m = _sgbm(n, cfg)
    dl = m.compute(L, R).astype(np.float32) / 16.0
    dr = np.fliplr(m.compute(np.fliplr(R).copy(), np.fliplr(L).copy())).astype(np.float32) / 16.0
    h, w = dl.shape
    valid = dl > 0
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    xr = np.rint(xs - dl).astype(np.int64)
    inside = valid & (xr >= 0) & (xr < w)
    rows = np.arange(h)[:, None].repeat(w, 1)
    dr_at = np.full_like(dl, np.nan)
    dr_at[inside] = dr[rows[inside], xr[inside]]
    ok = inside & (dr_at > 0) & (np.abs(dl - dr_at) <= cfg.lr_max_diff_px)
    # depth range gate
    z = disparity_to_depth(np.where(ok, dl, 0.0), fx, baseline_mm)
    ok &= np.isfinite(z) & (z >= cfg.min_depth_mm) & (z <= cfg.max_depth_mm)
    out = np.where(ok, dl, np.nan).astype(np.float32)
    return out


def sample_map(values: np.ndarray, pts: np.ndarray, radius: int = 1) -> np.ndarray:
    """Sample a map with NaN holes at pixels (N,2): median of finite values in a window.

    Returns NaN where the window has no finite value or its spread exceeds 10 % of the
    median (a depth edge).
    """
    h, w = values.shape[:2]
    p = np.rint(np.asarray(pts, dtype=np.float64).reshape(-1, 2)).astype(np.int64)
    out = np.full(len(p), np.nan, np.float64)
    if len(p) == 0:
        return out
    inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
    offs = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(offs, offs)
    xs = np.clip(p[:, 0, None] + dx.reshape(1, -1), 0, w - 1)
    ys = np.clip(p[:, 1, None] + dy.reshape(1, -1), 0, h - 1)
    win = values[ys, xs].astype(np.float64)  # (N, (2r+1)^2)
    win[~(win > 0)] = np.nan
    ok = inside & np.isfinite(win).any(axis=1)
    if not ok.any():
        return out
    wv = win[ok]
    med = np.nanmedian(wv, axis=1)
    spread = np.nanmax(wv, axis=1) - np.nanmin(wv, axis=1)
    good = spread <= 0.1 * np.abs(med)
    vals = np.where(good, med, np.nan)
    out[np.flatnonzero(ok)] = vals
    return out


def keypoint_depth_sgbm(
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    fx: float,
    baseline_mm: float,
    cfg: StereoConfig | None = None,
) -> tuple[np.ndarray, float]:
    """Z-depth (mm, NaN = unknown) at left keypoints ``pts`` (N,2) from dense SGBM.

    Also returns the dense coverage (fraction of pixels with a consistent disparity).
    """
    disp = sgbm_disparity(left, right, fx, baseline_mm, cfg)
    coverage = float(np.isfinite(disp).mean())
    return keypoint_depth_from_disparity(disp, pts, fx, baseline_mm), coverage


def keypoint_depth_from_disparity(
    disp: np.ndarray, pts: np.ndarray, fx: float, baseline_mm: float
) -> np.ndarray:
    """Z-depth (mm, NaN = unknown) at pixels ``pts`` (N,2) of a disparity map (px, NaN
    holes), sampled as :func:`sample_map` does: one dense map, any number of point sets."""
    d = sample_map(disp, pts)
    return disparity_to_depth(np.nan_to_num(d, nan=0.0), fx, baseline_mm)


def keypoint_depth_sparse(
    f_left: Features,
    f_right: Features,
    fx: float,
    baseline_mm: float,
    max_row_diff_px: float = 1.5,
    min_depth_mm: float = 20.0,
    max_depth_mm: float = 300.0,
    ratio: float = 0.85,
) -> np.ndarray:
    """Z-depth (mm, NaN = unknown) per left keypoint by sparse left-right matching.

    For each left keypoint, candidates are right keypoints on the same rectified row
    (within ``max_row_diff_px``) with a disparity in the depth range; the best descriptor
    match is kept if it passes a ratio test and is mutual.
    """
    n = len(f_left)
    out = np.full(n, np.nan)
    if n == 0 or len(f_right) == 0:
        return out
    kl, kr = f_left.keypoints.astype(np.float64), f_right.keypoints.astype(np.float64)
    if f_left.is_binary:
        a = np.unpackbits(f_left.descriptors, axis=1).astype(np.float32)
        b = np.unpackbits(f_right.descriptors, axis=1).astype(np.float32)
        D = a @ (1 - b).T + (1 - a) @ b.T  # Hamming
    else:
        D = 2.0 - 2.0 * (f_left.descriptors @ f_right.descriptors.T)
    dmin = fx * baseline_mm / max_depth_mm
    dmax = fx * baseline_mm / min_depth_mm
    disp = kl[:, None, 0] - kr[None, :, 0]
    gate = (
        (np.abs(kl[:, None, 1] - kr[None, :, 1]) <= max_row_diff_px)
        & (disp >= dmin)
        & (disp <= dmax)
    )
    D = np.where(gate, D, np.inf)
    best = np.argmin(D, axis=1)
    best_d = D[np.arange(n), best]
    D2 = D.copy()
    D2[np.arange(n), best] = np.inf
    second = D2.min(axis=1)
    back = np.argmin(D, axis=0)
    for i in range(n):
        j = best[i]
        if not np.isfinite(best_d[i]) or back[j] != i:
            continue
        if np.isfinite(second[i]) and best_d[i] > ratio * second[i]:
            continue
        out[i] = fx * baseline_mm / disp[i, j]
    return out
