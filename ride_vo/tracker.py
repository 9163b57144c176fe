"""The stereo keyframe tracker: ``track(sequence, config, out_dir) -> TrackResult``.

Per frame: rectify; check the image (black, blurred, unreadable); extract features on the
rectified LEFT image only; match against the current keyframe; relative pose by MAGSAC++
(essential matrix on pixels with K) and a metric, robust pose by USAC PnP on the
keyframe's 3D points; the two are checked against each other. A new keyframe is made when
the inliers fall under ``kf_inlier_ratio`` x the keyframe's reference count (ORB-SLAM's
rule), when rotation or translation (relative to scene depth) passes a bound, or when
tracking degrades. Keyframe depth comes from the dataset's depth maps when the sequence
has them, else from dense SGBM on the rectified pair (or sparse left-right matching).
Each new keyframe triggers a GTSAM sliding-window bundle adjustment; frames between
keyframes are stored relative to their keyframe, so refinement moves them too.

Lost tracking: after a failure against the current keyframe the last few keyframes are
tried; else a new segment starts at the frame (a keyframe from its stereo depth, placed at
the last known pose) and the break is recorded. Frames already solved are never dropped.

Frames and units: internally the world is the rectified left camera of the first keyframe,
poses ``T_wc`` mm. The written trajectory is the RAW left camera (the one ground truth
describes), with the world = the raw left camera of the first keyframe.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride_vo import geometry as geo
from ride_vo import outputs
from ride_vo.errors import InputError
from ride_vo.features import LEARNED
from ride_vo.features.base import Features

log = logging.getLogger(__name__)

STAGES = ("read", "rectify", "features", "matching", "pose", "depth", "refine", "record")


# ---- configuration ------------------------------------------------------------------------


@dataclass
class TrackerConfig:
    """Every setting of the tracker, with defaults (see :data:`PRESETS`)."""

    # features
    features: str = "auto"  # auto: ride-t if model/ride-t.onnx exists, else sift
    max_keypoints: int = 2000
    input_size: int | None = None  # extractor's longest side; None: auto (320 learned), 0: native
    # learned features only: max-pool NMS radius in network-input px (0: none). Measured with
    # ride-t (2,100 it) at 320 px: synth_gentle 0:40 SE(3) ATE 0.656 mm at 0 -> 0.256 at 2;
    # SCARED d9 0:100 Sim(3) 0.254 -> 0.188 (4: 0.353, too few points), SE(3) 0.343 -> 0.441
    nms_radius: int = 2
    # learned features: parabola refinement of keypoints on the score map. Off: with ride-t
    # (2,100 it, 320 px, NMS 2) it helped synth_gentle 0:40 (SE(3) 0.256 -> 0.129 mm) but not
    # SCARED d9 0:100 (Sim(3) 0.188 -> 0.231 mm, SE(3) 0.441 -> 0.482)
    subpixel: bool = False
    matcher: str = "auto"  # mnn | ratio | dual_softmax | auto (learned: mnn, else ratio)
    ratio: float = 0.85
    dual_softmax_threshold: float = 0.5
    gms: bool = False
    # two-view and PnP
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 1000
    pnp_threshold_px: float = 2.0
    pnp_max_iters: int = 1000
    # a PnP that fails within pnp_max_iters is tried once more with this many iterations
    # (0: no retry). SCARED d9 frame 98 against the keyframe at frame 92 (a third of the frame
    # rate, ride-t at full size) has 60 PnP inliers of 572: 1,000 iterations missed them for
    # one of six seeds, and the run lost track; 5,000 found them for all six
    pnp_retry_iters: int = 10000
    # USAC's random state for PnP: runs are deterministic for a seed; other seeds measure
    # how much an accuracy figure owes to RANSAC's sampling
    ransac_seed: int = 0
    check_max_rotation_deg: float = 5.0
    check_min_support: float = 0.8  # PnP's epipolar inliers / MAGSAC++'s
    # depth
    depth: str = "auto"  # auto (dataset depth, else sgbm) | dataset | sgbm | sparse
    min_depth_mm: float = 20.0
    max_depth_mm: float = 300.0
    sgbm_block_size: int = 5
    sgbm_lr_check: str = "internal"  # internal (one SGBM pass) | mirror (second pass, stricter)
    # keyframes and tracking loss
    kf_inlier_ratio: float = (
        0.75  # ORB-SLAM's stereo rule (0.5 measured: fewer keyframes, mixed ATE)
    )
    kf_max_rotation_deg: float = 10.0
    kf_max_translation_ratio: float = 0.08  # translation / median keyframe depth
    kf_max_frames: int = 40
    min_inliers: int = 20
    min_keyframe_points: int = 40
    recover_keyframes: int = 3
    # image checks
    black_max_mean: float = 12.0
    black_max_std: float = 4.0
    blur_min_laplacian_var: float = 2.0
    # refinement
    refine: bool = True
    window_keyframes: int = 8
    ba_iterations: int = 10
    ba_max_landmarks: int = 800
    ba_update_points: bool = False  # True: keyframe 3D points for PnP follow the refined landmarks
    pixel_sigma: float = 1.0
    stereo_sigma: float = 4.0  # px on the right-image coordinate (carries the SGBM depth error)
    # outputs
    record: bool = True
    record_every: int = 1  # log images every N frames
    write_every: int = 5  # rewrite trajectory/summary every N frames

    @classmethod
    def from_dict(cls, d: dict[str, Any], base: TrackerConfig | None = None) -> TrackerConfig:
        """Override ``base`` (default: defaults) with a dict; unknown keys are an InputError."""
        base = base or cls()
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"tracker config: unknown key(s) {', '.join(unknown)}")
        return replace(base, **d)


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # fewer points, no window refinement: fastest
    "fast": {"max_keypoints": 1000, "refine": False, "ransac_max_iters": 500, "record_every": 5},
    # more points and a longer window
    "accurate": {
        "max_keypoints": 4000,
        "window_keyframes": 12,
        "ba_iterations": 20,
        "ransac_max_iters": 3000,
    },
    # learned features at the image's native size, as on a GPU, instead of the CPU's 320 px:
    # ~4x the network time; on SCARED d9 (nine samples of frames 1-100, shipped ride-t) the
    # Sim(3) ATE pools to 0.79x SIFT's, against 0.91x at 320 px (docs/benchmarks/tracker.md)
    "native": {"input_size": 0},
}


def preset(name: str) -> TrackerConfig:
    if name not in PRESETS:
        raise InputError(f"unknown tracker preset {name!r}; choose from {', '.join(PRESETS)}")
    return TrackerConfig.from_dict(PRESETS[name])


def load_config(path: str | Path) -> TrackerConfig:
    """A JSON or YAML file of TrackerConfig keys; ``preset: NAME`` picks the base."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: config file not found")
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore[import-untyped]
            except ImportError:
                raise InputError(
                    f"{p}: YAML configs need PyYAML; write the config as JSON"
                ) from None
            d = yaml.safe_load(text) or {}
        else:
            import json

            d = json.loads(text)
    except Exception as e:  # parse errors of either library
        raise InputError(f"{p}: cannot parse config: {str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise InputError(f"{p}: config must be a mapping of settings")
    base = preset(d.pop("preset", "default"))
    return TrackerConfig.from_dict(d, base)


# ---- state --------------------------------------------------------------------------------


@dataclass
class Keyframe:
    id: int
    frame_index: int
    segment: int
    T_wc: np.ndarray  # internal world, mm
    features: Features
    depth: np.ndarray  # (N,) mm, NaN = unknown (own measurement)
    points_cam: np.ndarray  # (N,3) mm in this keyframe's camera, NaN rows = unknown
    landmark: np.ndarray  # (N,) landmark id, -1 none
    colors: np.ndarray  # (N,3) uint8 RGB
    ref_inliers: int | None = None

    @property
    def n_points(self) -> int:
        return int(np.isfinite(self.points_cam[:, 2]).sum())


@dataclass
class FrameRecord:
    index: int
    timestamp: float
    status: str  # keyframe | tracked | lost | skipped
    reason: str = ""
    kf: int = -1
    T_kf_c: np.ndarray | None = None
    segment: int = -1
    matches: int = 0
    inliers: int = 0
    times_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Tracked:
    ok: bool
    kf: Keyframe
    T_c_kf: np.ndarray = field(default_factory=lambda: np.eye(4))
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    n_inliers: int = 0
    check: geo.PoseCheck | None = None
    reason: str = ""


@dataclass
class TrackResult:
    out_dir: Path
    summary: dict[str, Any]
    frames: list[FrameRecord]
    keyframes: list[Keyframe]

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(timestamps, T_wc (N,4,4) mm) of the posed frames, as written."""
        return self._poses  # type: ignore[attr-defined]


# ---- feature selection ----------------------------------------------------------------------


def resolve_features(cfg: TrackerConfig) -> tuple[str, int | None, str]:
    """(extractor name, input size, note) for ``cfg.features`` ('auto' picks the default)."""
    from ride_vo.features import default_model_path

    name = cfg.features.lower()
    note = ""
    gpu = _onnx_gpu()
    if name == "auto":
        if gpu and default_model_path("ride").is_file():
            name = "ride"
            note = f"auto: ride ({default_model_path('ride')})"
        elif default_model_path("ride-t").is_file():
            name = "ride-t"
            note = f"auto: ride-t ({default_model_path('ride-t')})"
        else:
            name = "sift"
            note = f"auto: {default_model_path('ride-t')} not found, fell back to sift"
    size = cfg.input_size
    if size is None and name in LEARNED and not gpu:
        size = 320  # ride-t at 320 px: ~1.8 s/frame on the 2-core CPU (400 px: ~3.6 s)
    if size == 0:  # asked for the native size
        size = None
    if name in LEARNED and note.startswith("auto: "):
        where = "full size" if size is None else f"{size} px input"
        note += f" at {where} on the {'GPU' if gpu else 'CPU'}"
    return name, size, note


def _onnx_gpu() -> bool:
    """True when onnxruntime can run on CUDA here (learned features then run at full size)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return False
    return "CUDAExecutionProvider" in ort.get_available_providers()


def _matcher_for(cfg: TrackerConfig, name: str) -> tuple[str, dict[str, Any]]:
    m = cfg.matcher
    learned = name in LEARNED
    if m == "auto":
        # measured: dual-softmax (temperature 0.1) keeps no ride-t match at 0.1-0.5, MNN keeps ~1000
        m = "mnn" if learned else "ratio"
    if m == "ratio":
        return m, {"ratio": cfg.ratio, "mutual": True}
    if m == "dual_softmax":
        return m, {"threshold": cfg.dual_softmax_threshold}
    return m, {}


# ---- image checks -------------------------------------------------------------------------


def image_problem(gray: np.ndarray, cfg: TrackerConfig) -> str:
    """'' for a usable image, else why not ('black frame', 'blurred frame')."""
    small = cv2.resize(
        gray, (max(8, gray.shape[1] // 4), max(8, gray.shape[0] // 4)), interpolation=cv2.INTER_AREA
    )
    mean, std = float(small.mean()), float(small.std())
    if mean <= cfg.black_max_mean and std <= cfg.black_max_std * 2 or std <= cfg.black_max_std:
        return "black frame" if mean <= cfg.black_max_mean else "flat frame"
    if cfg.blur_min_laplacian_var > 0:
        lv = float(cv2.Laplacian(small, cv2.CV_64F).var())
        if lv < cfg.blur_min_laplacian_var:
            return "blurred frame"
    return ""


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def _rgb_at(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    p = np.clip(np.rint(pts).astype(int), 0, [w - 1, h - 1]) if len(pts) else np.zeros((0, 2), int)
    if img.ndim == 2:
        g = img[p[:, 1], p[:, 0]]
        return np.stack([g, g, g], 1).astype(np.uint8)
    return img[p[:, 1], p[:, 0]][:, ::-1].astype(np.uint8)  # BGR -> RGB


# ---- the tracker --------------------------------------------------------------------------


class Tracker:
    """Stateful tracker over one sequence (use :func:`track`)."""

    def __init__(
        self, sequence: Any, cfg: TrackerConfig, out_dir: Path, progress: bool = False
    ) -> None:
        from ride_vo.features import load_extractor

        self.seq = sequence
        self.cfg = cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.progress = progress
        rect = sequence.rectification
        if not getattr(rect, "is_stereo", True):
            raise InputError(
                f"{sequence.path}: the tracker needs a stereo sequence (calibration has no right camera)"
            )
        self.rect = rect
        self.K = np.asarray(rect.K, dtype=np.float64)
        self.baseline = float(rect.baseline_mm)
        self.size = tuple(int(v) for v in rect.size)
        S = np.eye(4)
        S[:3, :3] = rect.R1.T  # rectified -> raw left camera coordinates
        self.S, self.S_inv = S, geo.inv_se3(S)
        self.feat_name, self.input_size, self.feat_note = resolve_features(cfg)
        opts: dict[str, Any] = {"max_keypoints": cfg.max_keypoints}
        if self.input_size is not None:
            opts["input_size"] = self.input_size
        if self.feat_name in LEARNED:  # options only RideExtractor takes
            if cfg.nms_radius > 0:
                opts["nms_radius"] = int(cfg.nms_radius)
            if cfg.subpixel:
                opts["subpixel"] = True
        self.extractor = load_extractor(self.feat_name, **opts)
        self.match_method, self.match_opts = _matcher_for(cfg, self.feat_name)
        from ride_vo.stereo_depth import StereoConfig

        self.stereo_cfg = StereoConfig(
            min_depth_mm=cfg.min_depth_mm,
            max_depth_mm=cfg.max_depth_mm,
            block_size=cfg.sgbm_block_size,
            lr_check=cfg.sgbm_lr_check,
        )
        self.keyframes: list[Keyframe] = []
        self.frames: list[FrameRecord] = []
        self.landmarks: dict[int, np.ndarray] = {}
        self.lm_color: dict[int, np.ndarray] = {}
        self.observations: list[Any] = []
        self.cur: Keyframe | None = None
        self.segment = -1
        self.segments: list[dict[str, Any]] = []
        self.check_failures = 0
        self.recoveries = 0
        self.pnp_retries = 0
        self.depth_stats: list[dict[str, float]] = []
        self.ba_stats: list[dict[str, float]] = []
        self.last_T_wc: np.ndarray | None = None
        self.t_start = time.perf_counter()
        self.gt = None
        self.gt_G0: np.ndarray | None = None
        try:
            self.gt = sequence.ground_truth()
        except Exception as e:  # a reader's GT problem must not stop tracking
            log.warning("ground truth unavailable: %s", e)
        self.rec = None
        from ride_vo.recording import Recorder

        self.rec = Recorder(
            self.out / outputs.RECORDING if cfg.record else None,
            self.K,
            self.size,
            app_id="ride-vo",
        )
        self.status = "running"

    # -- helpers ---------------------------------------------------------------------------

    def _pose(self, r: FrameRecord) -> np.ndarray | None:
        if r.T_kf_c is None or r.kf < 0:
            return None
        return self.keyframes[r.kf].T_wc @ r.T_kf_c

    def _match(self, f0: Features, f1: Features) -> np.ndarray:
        from ride_vo.matching import gms_filter, match

        if len(f0) == 0 or len(f1) == 0:
            return np.zeros((0, 2), np.int64)
        m = np.asarray(
            match(f0, f1, method=self.match_method, **self.match_opts), np.int64
        ).reshape(-1, 2)
        if self.cfg.gms and len(m) > 0:
            m = gms_filter(f0, f1, m)
        return m

    def _track(self, kf: Keyframe, f: Features, times: dict[str, float] | None = None) -> Tracked:
        times = {} if times is None else times
        t0 = time.perf_counter()
        m = self._match(kf.features, f)
        times["matching"] = times.get("matching", 0.0) + (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        try:
            return self._pose_from_matches(kf, f, m)
        finally:
            times["pose"] = times.get("pose", 0.0) + (time.perf_counter() - t0) * 1e3

    def _pose_from_matches(self, kf: Keyframe, f: Features, m: np.ndarray) -> Tracked:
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
            )
            if pnp.ok and pnp.n_inliers >= cfg.min_inliers:
                break
        if not pnp.ok or pnp.n_inliers < cfg.min_inliers:
            res.reason = f"PnP {pnp.n_inliers} inliers of {int(has3d.sum())} 3D matches"
            return res
        inl = np.zeros(len(m), bool)
        inl[np.flatnonzero(has3d)[pnp.inliers]] = True
        rel = geo.essential_pose(
            p_kf, p_c, self.K, cfg.ransac_threshold_px, cfg.ransac_confidence, cfg.ransac_max_iters
        )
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

    def _keypoint_depth(
        self, frame: Any, left_r: np.ndarray, right_r: np.ndarray | None, f: Features
    ) -> tuple[np.ndarray, float]:
        """Z-depth (N,) mm at the keypoints, and the dense coverage used."""
        from ride_vo.stereo_depth import keypoint_depth_sgbm, keypoint_depth_sparse, sample_map

        src = self.cfg.depth
        pts = f.keypoints
        if src in ("auto", "dataset") and frame.depth_mm is not None:
            d = self.rect.rectify_depth(frame.depth_mm)
            return sample_map(d, pts), float(np.isfinite(d).mean())
        if src == "dataset":
            return np.full(len(f), np.nan), 0.0
        if right_r is None:
            return np.full(len(f), np.nan), 0.0
        if src == "sparse":
            fr = self.extractor(right_r)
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
            left_r, right_r, pts, self.K[0, 0], self.baseline, self.stereo_cfg
        )

    def _make_keyframe(
        self,
        frame: Any,
        left_r: np.ndarray,
        right_r: np.ndarray | None,
        f: Features,
        T_wc: np.ndarray,
        tracked: Tracked | None,
        times: dict[str, float],
    ) -> Keyframe | None:
        t0 = time.perf_counter()
        z, coverage = self._keypoint_depth(frame, left_r, right_r, f)
        times["depth"] = times.get("depth", 0.0) + (time.perf_counter() - t0) * 1e3
        z = np.where((z >= self.cfg.min_depth_mm) & (z <= self.cfg.max_depth_mm), z, np.nan)
        pts_cam = geo.backproject(self.K, f.keypoints, z)
        pts_cam[~np.isfinite(z)] = np.nan
        lm = np.full(len(f), -1, np.int64)
        kid = len(self.keyframes)
        # tracked keypoints continue the landmarks of the keyframe they were matched to
        if tracked is not None and tracked.ok:
            from ride_vo.graph import Observation

            m = tracked.matches[tracked.inlier_mask]
            for i_kf, i_c in m:
                lid = int(tracked.kf.landmark[i_kf])
                if lid < 0 or lm[i_c] >= 0:
                    continue
                lm[i_c] = lid
                if not np.isfinite(z[i_c]):
                    # no own depth: take the landmark's position (a mono observation)
                    pts_cam[i_c] = geo.transform_points(
                        geo.inv_se3(T_wc), self.landmarks[lid][None]
                    )[0]
        n_valid = int(np.isfinite(pts_cam[:, 2]).sum())
        self.depth_stats.append(
            {
                "frame": frame.index,
                "keypoints": len(f),
                "with_depth": int(np.isfinite(z).sum()),
                "coverage": coverage,
            }
        )
        if n_valid < self.cfg.min_keyframe_points:
            return None
        from ride_vo.graph import Observation

        colors = _rgb_at(left_r, f.keypoints)
        Xw = geo.transform_points(T_wc, np.nan_to_num(pts_cam))
        next_id = max(self.landmarks) + 1 if self.landmarks else 0
        for i in range(len(f)):
            if lm[i] < 0 and np.isfinite(z[i]):
                lm[i] = next_id
                self.landmarks[next_id] = Xw[i]
                self.lm_color[next_id] = colors[i]
                next_id += 1
            if lm[i] >= 0:
                self.observations.append(
                    Observation(kid, int(lm[i]), f.keypoints[i].astype(np.float64), float(z[i]))
                )
        kf = Keyframe(kid, frame.index, self.segment, T_wc.copy(), f, z, pts_cam, lm, colors)
        self.keyframes.append(kf)
        return kf

    def _refine(self, times: dict[str, float]) -> None:
        if not self.cfg.refine or self.cur is None:
            return
        from ride_vo.graph import WindowConfig, refine_window

        seg_kfs = [k for k in self.keyframes if k.segment == self.cur.segment]
        win = seg_kfs[-self.cfg.window_keyframes :]
        if len(win) < 2:
            return
        t0 = time.perf_counter()
        ids = {k.id for k in win}
        obs = [o for o in self.observations if o.kf in ids]
        # only landmarks seen by two or more keyframes of the window constrain the poses
        count: dict[int, int] = {}
        for o in obs:
            count[o.lm] = count.get(o.lm, 0) + 1
        shared = sorted(j for j, c in count.items() if c >= 2)
        if len(shared) > self.cfg.ba_max_landmarks:
            rng = np.random.default_rng(len(self.keyframes))
            shared = sorted(rng.choice(shared, self.cfg.ba_max_landmarks, replace=False).tolist())
        lms = set(shared)
        if len(lms) < 10:
            return
        obs = [o for o in obs if o.lm in lms]
        poses = {k.id: k.T_wc for k in win}
        pts = {j: self.landmarks[j] for j in lms}
        res = refine_window(
            self.K,
            self.baseline,
            poses,
            pts,
            obs,
            fixed=[win[0].id],
            cfg=WindowConfig(
                pixel_sigma=self.cfg.pixel_sigma,
                right_sigma=self.cfg.stereo_sigma,
                max_iterations=self.cfg.ba_iterations,
            ),
        )
        if res.ok:
            for k in win:
                k.T_wc = res.poses[k.id]
            self.landmarks.update(res.points)
            if self.cfg.ba_update_points:  # keyframe 3D points follow the refined landmarks
                for k in win:
                    sel = k.landmark >= 0
                    if sel.any():
                        Xw = np.array([self.landmarks[int(j)] for j in k.landmark[sel]])
                        k.points_cam[sel] = geo.transform_points(geo.inv_se3(k.T_wc), Xw)
        times["refine"] = (time.perf_counter() - t0) * 1e3
        self.ba_stats.append(
            {
                "keyframe": win[-1].id,
                "before_px": res.error_before_px,
                "after_px": res.error_after_px,
                "ok": res.ok,
            }
        )

    def _start_segment(self, frame, left_r, right_r, f, times) -> Keyframe | None:
        T = np.eye(4) if self.last_T_wc is None else self.last_T_wc.copy()
        prev = self.segment
        self.segment += 1
        kf = self._make_keyframe(frame, left_r, right_r, f, T, None, times)
        if kf is None:
            self.segment = prev
            return None
        self.segments.append(
            {"segment": self.segment, "start_frame": frame.index, "start_keyframe": kf.id}
        )
        if self.gt_G0 is None:
            self.gt_G0 = self._gt_pose_of(frame)
            self._log_gt()
        return kf

    def _gt_pose_of(self, frame) -> np.ndarray | None:
        if frame.T_wc is not None:
            return np.asarray(frame.T_wc, dtype=np.float64)
        if self.gt is not None and len(self.gt[0]):
            stamps, poses = self.gt
            i = int(np.argmin(np.abs(stamps - frame.timestamp)))
            if abs(stamps[i] - frame.timestamp) < 1e-3:
                return poses[i]
        return None

    def _log_gt(self) -> None:
        if self.gt is None or self.gt_G0 is None or not len(self.gt[0]):
            return
        # ground truth (raw-left T_wc) in the tracker's internal world
        A = self.S_inv @ geo.inv_se3(self.gt_G0)
        P = np.array([(A @ G @ self.S)[:3, 3] for G in self.gt[1]])
        self.rec.log_ground_truth(P)

    # -- the per-frame step ---------------------------------------------------------------

    def step(self, i: int) -> FrameRecord:
        cfg = self.cfg
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        try:
            frame = self.seq[i]
            err = frame.meta.get("error") if frame.left is None or "error" in frame.meta else None
        except InputError:
            raise
        except Exception as e:  # a broken file must not stop the run
            frame, err = None, f"unreadable: {e}"
        times["read"] = (time.perf_counter() - t0) * 1e3
        if frame is None or err or frame.left is None:
            stamp = float(frame.timestamp) if frame is not None else float("nan")
            rec = FrameRecord(i, stamp, "skipped", str(err or "no image"), times_ms=times)
            self.rec.set_frame(i)
            self.rec.log_event(f"frame {i}: skipped ({rec.reason})")
            return rec
        t = time.perf_counter()
        if frame.right is not None:
            left_r, right_r = self.rect.rectify_pair(frame.left, frame.right)
        else:
            left_r, right_r = self.rect.rectify_left(frame.left), None
        gray = _gray(left_r)
        times["rectify"] = (time.perf_counter() - t) * 1e3
        rec = FrameRecord(i, float(frame.timestamp), "lost", times_ms=times)
        self.rec.set_frame(i)
        problem = image_problem(gray, cfg)
        if problem:
            rec.reason = problem
            self.rec.log_event(f"frame {i}: {problem}")
            if i % cfg.record_every == 0:
                self.rec.log_image(left_r)
            return rec
        t = time.perf_counter()
        f = self.extractor(gray)
        times["features"] = (time.perf_counter() - t) * 1e3

        tracked: Tracked | None = None
        if self.cur is None:
            kf = self._start_segment(frame, left_r, right_r, f, times)
            if kf is None:
                rec.reason = "too few depth points to start"
            else:
                self.cur = kf
                rec.status, rec.kf, rec.T_kf_c, rec.segment = (
                    "keyframe",
                    kf.id,
                    np.eye(4),
                    kf.segment,
                )
        else:
            tracked = self._track(self.cur, f, times)
            if not tracked.ok:
                reason = tracked.reason
                cands = [
                    k
                    for k in reversed(self.keyframes)
                    if k.segment == self.segment and k is not self.cur
                ]
                for k in cands[: cfg.recover_keyframes]:
                    alt = self._track(k, f, times)
                    if alt.ok:
                        tracked = alt
                        self.cur = k
                        self.recoveries += 1
                        self.rec.log_event(f"frame {i}: recovered on keyframe {k.id}")
                        break
                if not tracked.ok:
                    kf = self._start_segment(frame, left_r, right_r, f, times)
                    if kf is None:
                        rec.reason = f"lost ({reason}); no depth for a new segment"
                    else:
                        self.rec.log_event(f"frame {i}: lost ({reason}), new segment {kf.segment}")
                        self.cur = kf
                        rec.status, rec.kf, rec.T_kf_c, rec.segment = (
                            "keyframe",
                            kf.id,
                            np.eye(4),
                            kf.segment,
                        )
                        rec.reason = f"new segment after loss ({reason})"
            if tracked is not None and tracked.ok:
                kf = tracked.kf
                T_kf_c = geo.inv_se3(tracked.T_c_kf)
                T_wc = kf.T_wc @ T_kf_c
                rec.status, rec.kf, rec.T_kf_c, rec.segment = "tracked", kf.id, T_kf_c, kf.segment
                rec.matches, rec.inliers = len(tracked.matches), tracked.n_inliers
                if tracked.check is not None and not tracked.check.consistent:
                    self.check_failures += 1
                if kf.ref_inliers is None:
                    kf.ref_inliers = tracked.n_inliers
                if self._need_keyframe(kf, tracked, i):
                    new = self._make_keyframe(frame, left_r, right_r, f, T_wc, tracked, times)
                    if new is not None:
                        self.cur = new
                        rec.status, rec.kf, rec.T_kf_c = "keyframe", new.id, np.eye(4)
                        self._refine(times)
        # record
        t = time.perf_counter()
        T_wc = self._pose(rec)
        if T_wc is not None:
            self.last_T_wc = T_wc
        if i % cfg.record_every == 0:
            self.rec.log_image(left_r)
        if tracked is not None and len(tracked.matches):
            mm = tracked.matches
            self.rec.log_features(
                f.keypoints,
                tracked.kf.features.keypoints[mm[:, 0]],
                f.keypoints[mm[:, 1]],
                tracked.inlier_mask,
            )
        else:
            self.rec.log_features(f.keypoints)
        self.rec.log_pose(T_wc, rec.status == "keyframe")
        if rec.status == "keyframe":
            ids = sorted(self.landmarks)[-30000:]
            self.rec.log_map(
                np.array([self.landmarks[j] for j in ids]),
                np.array([self.lm_color[j] for j in ids]),
            )
            if len(self.ba_stats) and cfg.refine:
                self.rec.replace_trajectory(
                    np.array(
                        [
                            p[:3, 3]
                            for p in (self._pose(r) for r in self.frames + [rec])
                            if p is not None
                        ]
                    )
                )
        times["record"] = (time.perf_counter() - t) * 1e3
        self.rec.log_scalars(rec.inliers, rec.matches, times)
        return rec

    def _need_keyframe(self, kf: Keyframe, tr: Tracked, i: int) -> bool:
        cfg = self.cfg
        T = tr.T_c_kf
        if tr.n_inliers < cfg.kf_inlier_ratio * (kf.ref_inliers or tr.n_inliers):
            return True
        if tr.n_inliers < 2 * cfg.min_inliers:
            return True
        if geo.rotation_angle_deg(T[:3, :3]) > cfg.kf_max_rotation_deg:
            return True
        zmed = float(np.nanmedian(kf.points_cam[:, 2])) if kf.n_points else 50.0
        if np.linalg.norm(T[:3, 3]) > cfg.kf_max_translation_ratio * zmed:
            return True
        if i - kf.frame_index >= cfg.kf_max_frames:
            return True
        if tr.check is not None and not tr.check.consistent:
            return True
        return False

    # -- outputs ---------------------------------------------------------------------------

    def posed(self) -> tuple[list[float], list[np.ndarray]]:
        """Timestamps and raw-left ``T_wc`` (mm, world = raw left camera of keyframe 0)."""
        stamps, poses = [], []
        for r in self.frames:
            T = self._pose(r)
            if T is not None:
                stamps.append(r.timestamp)
                poses.append(self.S @ T @ self.S_inv)
        return stamps, poses

    def write_outputs(self, final: bool = False) -> dict[str, Any]:
        stamps, poses = self.posed()
        hdr = f"ride-vo run {self.seq.name}: left camera-to-world, metres, world = left camera of the first keyframe"
        outputs.write_trajectory(self.out / outputs.TRAJECTORY, stamps, poses, header=hdr)
        kst = [
            self.frames_by_index[k.frame_index].timestamp
            for k in self.keyframes
            if k.frame_index in self.frames_by_index
        ]
        kps = [
            self.S @ k.T_wc @ self.S_inv
            for k in self.keyframes
            if k.frame_index in self.frames_by_index
        ]
        outputs.write_trajectory(
            self.out / outputs.KEYFRAMES, kst, kps, header=hdr.replace("run", "keyframes of")
        )
        if final or self.frames and self.frames[-1].status == "keyframe":
            ids = sorted(self.landmarks)
            P = np.array([self.S[:3, :3] @ self.landmarks[j] for j in ids]).reshape(-1, 3)
            C = np.array([self.lm_color[j] for j in ids]).reshape(-1, 3)
            outputs.write_ply(self.out / outputs.POINTS, P, C)
        summary = self.summary(stamps, poses, final)
        outputs.write_summary(self.out / outputs.SUMMARY, summary)
        return summary

    def summary(self, stamps: list[float], poses: list[np.ndarray], final: bool) -> dict[str, Any]:
        from ride_vo import __version__

        fr = self.frames
        n = len(fr)
        elapsed = time.perf_counter() - self.t_start
        inl = np.array(
            [
                r.inliers
                for r in fr
                if r.status == "tracked" or (r.status == "keyframe" and r.inliers)
            ]
        )
        stage_ms: dict[str, float] = {}
        for r in fr:
            for k, v in r.times_ms.items():
                stage_ms[k] = stage_ms.get(k, 0.0) + v
        stage_ms = {k: v / max(n, 1) for k, v in stage_ms.items()}
        segs = []
        for s in self.segments:
            seg_frames = [r.index for r in fr if r.segment == s["segment"]]
            segs.append(
                {
                    **s,
                    "end_frame": max(seg_frames) if seg_frames else s["start_frame"],
                    "frames": len(seg_frames),
                }
            )
        depth_cov = [d["with_depth"] / max(d["keypoints"], 1) for d in self.depth_stats]
        dense_cov = [d["coverage"] for d in self.depth_stats]
        out: dict[str, Any] = {
            "ride_vo_version": __version__,
            "status": self.status
            if not final
            else ("finished" if self.status == "running" else self.status),
            "sequence": {
                "name": self.seq.name,
                "path": str(self.seq.path),
                "frames": len(self.seq),
            },
            "features": {
                "name": self.feat_name,
                "requested": self.cfg.features,
                "input_size": self.input_size,
                "max_keypoints": self.cfg.max_keypoints,
                "matcher": self.match_method,
                "note": self.feat_note,
            },
            "frames_processed": n,
            "frames_posed": len(stamps),
            "keyframes": len(self.keyframes),
            "segments": segs,
            "n_segments": len(segs),
            "tracking_losses": max(0, len(segs) - 1),
            "lost_frames": [
                {"frame": r.index, "reason": r.reason} for r in fr if r.status == "lost"
            ],
            "skipped_frames": [
                {"frame": r.index, "reason": r.reason} for r in fr if r.status == "skipped"
            ],
            "recoveries_on_older_keyframes": self.recoveries,
            "pnp_retries": self.pnp_retries,
            "pose_check_failures": self.check_failures,
            "inliers": {
                "mean": float(inl.mean()) if inl.size else 0.0,
                "median": float(np.median(inl)) if inl.size else 0.0,
                "min": int(inl.min()) if inl.size else 0,
                "max": int(inl.max()) if inl.size else 0,
            },
            "matches_mean": float(np.mean([r.matches for r in fr if r.matches]))
            if any(r.matches for r in fr)
            else 0.0,
            "depth": {
                "source": self.cfg.depth,
                "keypoints_with_depth_mean": float(np.mean(depth_cov)) if depth_cov else 0.0,
                "dense_coverage_mean": float(np.mean(dense_cov)) if dense_cov else 0.0,
            },
            "refinement": {
                "windows": len(self.ba_stats),
                "mean_error_before_px": float(np.mean([b["before_px"] for b in self.ba_stats]))
                if self.ba_stats
                else None,
                "mean_error_after_px": float(np.mean([b["after_px"] for b in self.ba_stats]))
                if self.ba_stats
                else None,
            },
            "map_points": len(self.landmarks),
            "ms_per_frame": stage_ms,
            "elapsed_s": elapsed,
            "fps": n / elapsed if elapsed > 0 else 0.0,
            "config": asdict(self.cfg),
        }
        if final:
            out["accuracy"] = self.accuracy(stamps, poses)
        return out

    def accuracy(self, stamps: list[float], poses: list[np.ndarray]) -> dict[str, Any] | None:
        if self.gt is None or len(stamps) < 3:
            return None
        return trajectory_accuracy(np.array(stamps), np.array(poses), self.gt[0], self.gt[1])

    def run(self, indices: range) -> None:
        from tqdm import tqdm

        self.frames_by_index: dict[int, FrameRecord] = {}
        bar = tqdm(indices, disable=not self.progress, unit="frame", dynamic_ncols=True, leave=True)
        try:
            for k, i in enumerate(bar):
                try:
                    rec = self.step(i)
                except (KeyboardInterrupt, InputError):
                    raise
                except Exception as e:  # never crash mid-run: record the frame as lost
                    log.warning(
                        "frame %d: %s: %s",
                        i,
                        type(e).__name__,
                        e,
                        exc_info=log.isEnabledFor(logging.DEBUG),
                    )
                    rec = FrameRecord(
                        i, float("nan"), "lost", f"internal error: {type(e).__name__}: {e}"
                    )
                self.frames.append(rec)
                self.frames_by_index[i] = rec
                if self.progress:
                    el = time.perf_counter() - self.t_start
                    bar.set_postfix(
                        fps=f"{(k + 1) / el:.1f}",
                        inliers=rec.inliers,
                        kf=len(self.keyframes),
                        seg=len(self.segments),
                    )
                if (k + 1) % self.cfg.write_every == 0 or rec.status == "keyframe":
                    self.write_outputs()
        except KeyboardInterrupt:
            self.status = "interrupted"
            raise
        finally:
            bar.close()
            try:
                self.write_outputs(final=True)
            finally:
                self.rec.close()


def trajectory_accuracy(
    stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray
) -> dict[str, Any] | None:
    """ATE (SE(3) and Sim(3) alignment) and RPE of T_wc (mm) against ground truth, via evo.

    RPE translation is also given as % of the distance travelled (per frame pair)."""
    from ride_vo.eval.metrics import trajectory_errors

    out: dict[str, Any] = {}
    try:
        se3 = trajectory_errors(stamps, poses, gt_stamps, gt_poses, align=True, correct_scale=False)
        sim3 = trajectory_errors(stamps, poses, gt_stamps, gt_poses, align=True, correct_scale=True)
    except Exception as e:  # evo's GeometryException on degenerate paths, association errors
        return {"error": f"{type(e).__name__}: {e}"}
    gt = se3["gt_mm"]
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    path = float(steps.sum())
    out["n_poses"] = se3["n_poses"]
    out["path_length_mm"] = path
    out["ate_se3_rmse_mm"] = se3["ate_mm"]["rmse"]
    out["ate_sim3_rmse_mm"] = sim3["ate_mm"]["rmse"]
    out["sim3_scale"] = sim3["scale"]
    out["ate_se3_pct_of_path"] = 100.0 * se3["ate_mm"]["rmse"] / path if path > 0 else None
    if "rpe_trans_mm" in se3:
        out["rpe_trans_mm_mean"] = se3["rpe_trans_mm"]["mean"]
        out["rpe_trans_pct"] = (
            100.0 * se3["rpe_trans_mm"]["mean"] / float(steps.mean()) if steps.mean() > 0 else None
        )
        out["rpe_rot_deg_per_frame"] = se3["rpe_rot_deg"]["mean"]
    return out


def parse_frames(spec: str | None, n: int) -> range:
    """'START:END[:STEP]' (0-based, END exclusive, either may be empty) -> range over [0, n).

    STEP (default 1) keeps every STEP-th frame, e.g. ``0:100:2`` for frames 0, 2, ..., 98:
    the same video at half the frame rate, with twice the motion between frames.
    """
    if not spec:
        return range(n)
    parts = spec.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        start = int(parts[0]) if parts[0].strip() else 0
        end = int(parts[1]) if parts[1].strip() else n
        step = int(parts[2]) if len(parts) == 3 and parts[2].strip() else 1
    except ValueError:
        raise InputError(
            f"--frames {spec!r}: expected START:END or START:END:STEP (integers)"
        ) from None
    if step < 1:
        raise InputError(f"--frames {spec!r}: STEP must be a positive integer")
    start, end = max(0, start), min(n, end)
    if start >= end:
        raise InputError(f"--frames {spec!r}: empty range for a sequence of {n} frames")
    return range(start, end, step)


def track(
    sequence: Any,
    config: TrackerConfig | None = None,
    out_dir: str | Path = "runs/out",
    frames: range | None = None,
    progress: bool = False,
) -> TrackResult:
    """Track ``sequence`` (a :class:`ride_vo.datasets.base.Sequence`) into ``out_dir``.

    Writes trajectory.txt, keyframes.txt, points.ply, summary.json (and run.rrd when
    ``config.record``) as it goes; returns the summary and per-frame records.
    """
    cfg = config or TrackerConfig()
    tr = Tracker(sequence, cfg, Path(out_dir), progress=progress)
    tr.run(frames if frames is not None else range(len(sequence)))
    stamps, poses = tr.posed()
    summary = json_roundtrip(Path(out_dir) / outputs.SUMMARY)
    res = TrackResult(Path(out_dir), summary, tr.frames, tr.keyframes)
    res._poses = (np.array(stamps), np.array(poses).reshape(-1, 4, 4))  # type: ignore[attr-defined]
    return res


def json_roundtrip(path: Path) -> dict[str, Any]:
    import json

    return json.loads(path.read_text())
