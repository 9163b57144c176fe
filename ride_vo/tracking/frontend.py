"""Front end: features of a frame -> matches against a keyframe -> a checked metric pose.

The pose is USAC PnP on the keyframe's 3D points (retried once with a larger budget when it
fails), checked against MAGSAC++'s essential matrix. After a failure against the current
keyframe the last few keyframes of the segment are tried (recovery).

The essential matrix does not depend on the PnP pose, so it is estimated on a worker thread
while PnP runs (OpenCV releases the GIL): the same results, in the time of the longer one.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ride_vo import geometry as geo
from ride_vo.features.base import Features
from ride_vo.tracking.config import TrackerConfig
from ride_vo.tracking.state import Keyframe, Tracked, add_ms


class FrontEnd:
    """Stateless but for counters: ``pnp_retries``, ``recoveries``."""

    def __init__(
        self, cfg: TrackerConfig, K: np.ndarray, match_method: str, match_opts: dict[str, Any]
    ) -> None:
        self.cfg, self.K = cfg, K
        self.match_method, self.match_opts = match_method, match_opts
        self.pnp_retries = 0
        self.recoveries = 0
        self._pool: ThreadPoolExecutor | None = None

    def close(self) -> None:
        """Stop the worker thread (a later call starts a new one)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def match(self, f0: Features, f1: Features, pred0: np.ndarray | None = None) -> np.ndarray:
        """Matches of f0's keypoints to f1's; with ``pred0`` (f0's keypoints predicted in
        f1's image) only near the predictions (``guided_cell_px``)."""
        from ride_vo.matching import gms_filter, match, match_ratio_guided

        if len(f0) == 0 or len(f1) == 0:
            return np.zeros((0, 2), np.int64)
        if pred0 is not None:
            m = match_ratio_guided(f0, f1, pred0, self.cfg.guided_cell_px, **self.match_opts)
        else:
            m = match(f0, f1, method=self.match_method, **self.match_opts)
        m = np.asarray(m, np.int64).reshape(-1, 2)
        if self.cfg.gms and len(m) > 0:
            m = gms_filter(f0, f1, m)
        return m

    def _guided(self, kf: Keyframe, f: Features) -> bool:
        return (
            self.cfg.guided_cell_px > 0
            and self.match_method == "ratio"
            and kf.features.descriptors.dtype == np.uint8
            and f.descriptors.dtype == np.uint8
        )

    def track(
        self,
        kf: Keyframe,
        f: Features,
        times: dict[str, float],
        T_wc_prior: np.ndarray | None = None,
    ) -> Tracked:
        """Match against ``kf`` and solve the pose. With ``T_wc_prior`` (the last known
        camera pose) and ``guided_cell_px``, matching looks near where that pose puts the
        keyframe's keypoints first, and globally where that fails."""
        if T_wc_prior is not None and self._guided(kf, f):
            pred = geo.predict_keypoints(
                self.K, kf.features.keypoints, kf.points_cam, geo.inv_se3(T_wc_prior) @ kf.T_wc
            )
            res = self._track(kf, f, times, pred)
            if res.ok:
                return res
        return self._track(kf, f, times, None)

    def _track(
        self, kf: Keyframe, f: Features, times: dict[str, float], pred: np.ndarray | None
    ) -> Tracked:
        t0 = time.perf_counter()
        m = self.match(kf.features, f, pred)
        t1 = time.perf_counter()
        add_ms(times, "matching", t0, t1)
        try:
            return self.pose_from_matches(kf, f, m)
        finally:
            add_ms(times, "pose", t1, time.perf_counter())

    def track_with_recovery(
        self,
        cur: Keyframe,
        older: list[Keyframe],
        f: Features,
        times: dict[str, float],
        T_wc_prior: np.ndarray | None = None,
    ) -> tuple[Tracked, Keyframe | None]:
        """Track against ``cur``, else against ``older`` (newest first, at most
        ``recover_keyframes``). Returns the result and the keyframe it recovered on (None
        when ``cur`` worked or nothing did); a failed result carries ``cur``'s reason."""
        tracked = self.track(cur, f, times, T_wc_prior)
        if tracked.ok:
            return tracked, None
        for k in older[: self.cfg.recover_keyframes]:
            alt = self.track(k, f, times, T_wc_prior)
            if alt.ok:
                self.recoveries += 1
                return alt, k
        return tracked, None

    def pose_from_matches(self, kf: Keyframe, f: Features, m: np.ndarray) -> Tracked:
        cfg = self.cfg
        res = Tracked(False, kf, matches=m, inlier_mask=np.zeros(len(m), bool))
        if len(m) < cfg.min_inliers:
            res.reason = f"{len(m)} matches"
            return res
        p_kf = kf.features.keypoints[m[:, 0]].astype(np.float64)
        p_c = f.keypoints[m[:, 1]].astype(np.float64)
        X = kf.points_cam[m[:, 0]]
        has3d = np.isfinite(X[:, 2])
        # the normal budget, then (where it failed) one retry with the larger one
        budgets = [cfg.pnp_max_iters]
        if cfg.pnp_retry_iters > cfg.pnp_max_iters and has3d.sum() >= cfg.min_inliers:
            budgets.append(cfg.pnp_retry_iters)
        X3, p3 = X[has3d], p_c[has3d]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="ride-vo-essential")
        rel_future = self._pool.submit(
            geo.essential_pose,
            p_kf,
            p_c,
            self.K,
            cfg.ransac_threshold_px,
            cfg.ransac_confidence,
            cfg.ransac_max_iters,
        )
        for attempt, iters in enumerate(budgets):
            if attempt:
                self.pnp_retries += 1
            pnp = geo.pnp_pose(
                X3,
                p3,
                self.K,
                cfg.pnp_threshold_px,
                cfg.ransac_confidence,
                iters,
                seed=cfg.ransac_seed,
                lo_iterations=cfg.pnp_lo_iterations,
                lo_method=cfg.pnp_lo_method,
                max_points=cfg.pnp_max_points,
            )
            if pnp.ok and pnp.n_inliers >= cfg.min_inliers:
                break
        rel = rel_future.result()
        if not pnp.ok or pnp.n_inliers < cfg.min_inliers:
            res.reason = f"PnP {pnp.n_inliers} inliers of {int(has3d.sum())} 3D matches"
            return res
        inl = np.zeros(len(m), bool)
        inl[np.flatnonzero(has3d)[pnp.inliers]] = True
        chk = geo.check_poses(
            pnp.T_cr,
            rel,
            p_kf,
            p_c,
            self.K,
            cfg.ransac_threshold_px,
            cfg.check_min_support,
            cfg.check_max_rotation_deg,
        )
        res.ok, res.T_c_kf, res.inlier_mask, res.n_inliers, res.check = (
            True,
            pnp.T_cr,
            inl,
            int(inl.sum()),
            chk,
        )
        return res
