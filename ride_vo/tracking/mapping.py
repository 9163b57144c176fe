"""The map: keyframes, landmarks and their observations; keyframe creation (keypoint depth,
landmarks continued from the tracked keyframe) and sliding-window refinement (GTSAM), which
runs on keyframes only.

Internal world = the rectified left camera of the first keyframe; poses ``T_wc`` mm.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ride_vo import geometry as geo
from ride_vo.errors import InputError
from ride_vo.features.base import Features
from ride_vo.graph import ObservationArrays
from ride_vo.tracking.config import TrackerConfig
from ride_vo.tracking.landmarks import Landmarks
from ride_vo.tracking.state import FrameInput, FrameRecord, Keyframe, Tracked, add_ms


def rgb_at(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    p = np.clip(np.rint(pts).astype(int), 0, [w - 1, h - 1]) if len(pts) else np.zeros((0, 2), int)
    if img.ndim == 2:
        g = img[p[:, 1], p[:, 0]]
        return np.stack([g, g, g], 1).astype(np.uint8)
    return img[p[:, 1], p[:, 0]][:, ::-1].astype(np.uint8)  # BGR -> RGB


def stereo_config(cfg: TrackerConfig) -> Any:
    """The :class:`ride_vo.stereo_depth.StereoConfig` of the tracker's settings (the SGBM
    that gives keyframes their depth)."""
    from ride_vo.stereo_depth import StereoConfig

    return StereoConfig(
        min_depth_mm=cfg.min_depth_mm,
        max_depth_mm=cfg.max_depth_mm,
        block_size=cfg.sgbm_block_size,
        lr_check=cfg.sgbm_lr_check,
        scale=cfg.sgbm_scale,
    )


class Map:
    """Keyframes, landmarks (:class:`Landmarks`: world points, mm, and colours) and
    observations, with their stats."""

    def __init__(
        self,
        cfg: TrackerConfig,
        K: np.ndarray,
        baseline_mm: float,
        rect: Any,
        right_extractor: Callable[[], Callable[[np.ndarray], Features]],
    ) -> None:
        from ride_vo.stereo_depth import size_problem

        self.cfg, self.K, self.baseline, self.rect = cfg, K, baseline_mm, rect
        self._right_extractor_factory = right_extractor
        self._right_extractor: Callable[[np.ndarray], Features] | None = None
        self.stereo_cfg = stereo_config(cfg)
        # why SGBM cannot run at this calibration's size (None: it can); raised at the
        # first keyframe that needs it, since every one would fail
        self._sgbm_problem = size_problem(rect.size, K[0, 0], baseline_mm, self.stereo_cfg)
        self.keyframes: list[Keyframe] = []
        self.landmarks = Landmarks()
        self.obs_by_kf: dict[int, Any] = {}  # keyframe id -> its graph.ObservationArrays
        self.segment = -1
        self.segments: list[dict[str, Any]] = []
        self.depth_stats: list[dict[str, float]] = []
        self.ba_stats: list[dict[str, float]] = []

    def pose(self, r: FrameRecord) -> np.ndarray | None:
        """World pose of a frame record (its keyframe's pose @ the relative pose)."""
        if r.T_kf_c is None or r.kf < 0:
            return None
        return self.keyframes[r.kf].T_wc @ r.T_kf_c

    def recovery_candidates(self, cur: Keyframe) -> list[Keyframe]:
        """Older keyframes of the current segment, newest first."""
        return [
            k
            for k in reversed(self.keyframes)
            if k.segment == self.segment and k is not cur and not k.retired
        ]

    def retire_old_keyframes(self) -> None:
        """Drop the descriptors of keyframes older than the newest ``recover_keyframes +
        1``: tracking matches the current keyframe and recovery the newest
        ``recover_keyframes`` before it, so those are never matched again, and their
        descriptors are most of a keyframe's memory (ride-t: 2,000 x 64 float32 = 512 kB;
        SIFT twice that). Poses, keypoints, depths, landmark ids and observations stay."""
        keep = max(1, self.cfg.recover_keyframes + 1)
        for k in reversed(self.keyframes[:-keep]):
            if k.retired:
                break
            d = k.features.descriptors
            k.features = dataclasses.replace(
                k.features, descriptors=np.zeros((0,) + d.shape[1:], d.dtype)
            )
            k.retired = True

    # -- keyframes -------------------------------------------------------------------------

    def keypoint_depth(
        self, inp: FrameInput, f: Features, times: dict[str, float] | None = None
    ) -> tuple[np.ndarray, float]:
        """Z-depth (N,) mm at the keypoints, and the dense coverage used. The right image
        is decoded and rectified here, on demand (their times go to ``times["read"]`` and
        ``times["rectify"]``); one that does not decode gives no depth, as a monocular
        frame, with the reason in ``inp.right_error``."""
        from ride_vo.stereo_depth import keypoint_depth_sgbm, keypoint_depth_sparse, sample_map

        src = self.cfg.depth
        pts = f.keypoints
        frame = inp.frame
        if src in ("auto", "dataset") and frame.depth_mm is not None:
            d = self.rect.rectify_depth(frame.depth_mm)
            return sample_map(d, pts), float(np.isfinite(d).mean())
        if src == "dataset":
            return np.full(len(f), np.nan), 0.0
        if src != "sparse" and self._sgbm_problem:
            raise InputError(self._sgbm_problem)
        t0 = time.perf_counter()
        inp.raw_right()
        t1 = time.perf_counter()
        right_r = inp.rectified_right()
        if times is not None:
            add_ms(times, "read", t0, t1)
            add_ms(times, "rectify", t1, time.perf_counter())
        if right_r is None:
            return np.full(len(f), np.nan), 0.0
        if src == "sparse":
            if self._right_extractor is None:  # its own instance: intake may run in a thread
                self._right_extractor = self._right_extractor_factory()
            fr = self._right_extractor(right_r)
            z = keypoint_depth_sparse(
                f,
                fr,
                self.K[0, 0],
                self.baseline,
                min_depth_mm=self.cfg.min_depth_mm,
                max_depth_mm=self.cfg.max_depth_mm,
            )
            return z, float(np.isfinite(z).mean())
        return keypoint_depth_sgbm(
            inp.left_r, right_r, pts, self.K[0, 0], self.baseline, self.stereo_cfg
        )

    def make_keyframe(
        self,
        inp: FrameInput,
        T_wc: np.ndarray,
        tracked: Tracked | None,
        times: dict[str, float],
    ) -> Keyframe | None:
        """A keyframe at ``T_wc`` from the frame's features and stereo depth (None when too
        few keypoints have a 3D point). Times: depth, keyframe (the rest)."""
        f = inp.features
        assert f is not None and inp.left_r is not None
        t0 = time.perf_counter()
        sub: dict[str, float] = {}
        z, coverage = self.keypoint_depth(inp, f, sub)
        t1 = time.perf_counter()
        add_ms(times, "depth", t0, t1)
        for stage, ms in sub.items():  # the right image's decode and rectification, not depth
            times[stage] = times.get(stage, 0.0) + ms
            times["depth"] -= ms
        try:
            return self._keyframe_from_depth(inp, f, z, coverage, T_wc, tracked)
        finally:
            add_ms(times, "keyframe", t1, time.perf_counter())

    def _keyframe_from_depth(
        self,
        inp: FrameInput,
        f: Features,
        z: np.ndarray,
        coverage: float,
        T_wc: np.ndarray,
        tracked: Tracked | None,
    ) -> Keyframe | None:
        cfg = self.cfg
        z = np.where((z >= cfg.min_depth_mm) & (z <= cfg.max_depth_mm), z, np.nan)
        pts_cam = geo.backproject(self.K, f.keypoints, z)
        pts_cam[~np.isfinite(z)] = np.nan
        lm = np.full(len(f), -1, np.int64)
        kid = len(self.keyframes)
        # tracked keypoints continue the landmarks of the keyframe they were matched to
        if tracked is not None and tracked.ok:
            m = tracked.matches[tracked.inlier_mask]
            T_cw = geo.inv_se3(T_wc)
            for i_kf, i_c in m:
                lid = int(tracked.kf.landmark[i_kf])
                if lid < 0 or lm[i_c] >= 0:
                    continue
                lm[i_c] = lid
                if not np.isfinite(z[i_c]):
                    # no own depth: take the landmark's position (a mono observation)
                    pts_cam[i_c] = geo.transform_points(T_cw, self.landmarks[lid][None])[0]
        n_valid = int(np.isfinite(pts_cam[:, 2]).sum())
        self.depth_stats.append(
            {
                "frame": inp.index,
                "keypoints": len(f),
                "with_depth": int(np.isfinite(z).sum()),
                "coverage": coverage,
            }
        )
        if n_valid < cfg.min_keyframe_points:
            return None
        colors = rgb_at(inp.left_r, f.keypoints)
        Xw = geo.transform_points(T_wc, np.nan_to_num(pts_cam))
        kp = f.keypoints.astype(np.float64)
        new = np.flatnonzero((lm < 0) & np.isfinite(z))
        lm[new] = self.landmarks.add(Xw[new], colors[new])
        seen = np.flatnonzero(lm >= 0)
        self.obs_by_kf[kid] = ObservationArrays(
            np.full(len(seen), kid, np.int64), lm[seen].copy(), kp[seen], z[seen].astype(np.float64)
        )
        kf = Keyframe(kid, inp.index, self.segment, T_wc.copy(), f, z, pts_cam, lm, colors)
        self.keyframes.append(kf)
        self.retire_old_keyframes()
        return kf

    def start_segment(
        self, inp: FrameInput, T_wc: np.ndarray, times: dict[str, float]
    ) -> Keyframe | None:
        """A new segment whose first keyframe is this frame at ``T_wc`` (None: no depth)."""
        prev = self.segment
        self.segment += 1
        kf = self.make_keyframe(inp, T_wc, None, times)
        if kf is None:
            self.segment = prev
            return None
        self.segments.append(
            {"segment": self.segment, "start_frame": inp.index, "start_keyframe": kf.id}
        )
        return kf

    # -- refinement ------------------------------------------------------------------------

    def refine(self, cur: Keyframe, times: dict[str, float]) -> bool:
        """Sliding-window bundle adjustment over the last ``window_keyframes`` keyframes of
        ``cur``'s segment (the oldest fixed). True when poses moved."""
        if not self.cfg.refine:
            return False
        t0 = time.perf_counter()
        try:
            return self._refine(cur)
        finally:
            add_ms(times, "refine", t0, time.perf_counter())

    def _refine(self, cur: Keyframe) -> bool:
        from ride_vo.graph import WindowConfig, refine_window

        cfg = self.cfg
        seg_kfs = [k for k in self.keyframes if k.segment == cur.segment]
        win = seg_kfs[-cfg.window_keyframes :]
        if len(win) < 2:
            return False
        obs = ObservationArrays.concat(
            [self.obs_by_kf[k] for k in sorted(k.id for k in win) if k in self.obs_by_kf]
        )
        # only landmarks seen by two or more keyframes of the window constrain the poses
        ids_seen, count = np.unique(obs.lm, return_counts=True)
        shared = ids_seen[count >= 2].tolist()
        if len(shared) > cfg.ba_max_landmarks:
            rng = np.random.default_rng(len(self.keyframes))
            shared = sorted(rng.choice(shared, cfg.ba_max_landmarks, replace=False).tolist())
        lms = set(shared)
        if len(lms) < 10:
            return False
        obs = obs.take(np.flatnonzero(np.isin(obs.lm, shared)))
        poses = {k.id: k.T_wc for k in win}
        ids = list(lms)
        pts = dict(zip(ids, self.landmarks.xyz(np.array(ids, np.int64))))
        res = refine_window(
            self.K,
            self.baseline,
            poses,
            pts,
            obs,
            fixed=[win[0].id],
            cfg=WindowConfig(
                pixel_sigma=cfg.pixel_sigma,
                right_sigma=cfg.stereo_sigma,
                max_iterations=cfg.ba_iterations,
                relative_error_tol=cfg.ba_relative_error_tol,
            ),
        )
        if res.ok:
            for k in win:
                k.T_wc = res.poses[k.id]
            self.landmarks.update(res.points)
            if cfg.ba_update_points:  # keyframe 3D points follow the refined landmarks
                for k in win:
                    sel = k.landmark >= 0
                    if sel.any():
                        Xw = self.landmarks.xyz(k.landmark[sel])
                        k.points_cam[sel] = geo.transform_points(geo.inv_se3(k.T_wc), Xw)
        self.ba_stats.append(
            {
                "keyframe": win[-1].id,
                "before_px": res.error_before_px,
                "after_px": res.error_after_px,
                "iterations": res.iterations,
                "ok": res.ok,
            }
        )
        return True
