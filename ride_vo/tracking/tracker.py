"""The stereo keyframe tracker: ``track(sequence, config, out_dir) -> TrackResult``.

Data flows one way, a module per stage:

1. intake (:mod:`.intake`): read, rectify, check the image (black, blurred, unreadable),
   extract features on the rectified LEFT image; with ``prefetch_frames`` > 0 this runs
   for the next frames on a worker thread while the current one is tracked;
2. front end (:mod:`.frontend`): match against the current keyframe; a metric, robust
   pose by USAC PnP on the keyframe's 3D points, checked against MAGSAC++'s essential
   matrix; after a failure the last few keyframes are tried;
3. keyframe decision (:mod:`.keyframes`): ORB-SLAM's inlier rule, rotation/translation
   bounds, frame count, an inconsistent pose;
4. map (:mod:`.mapping`): keyframe depth (dataset depth maps, else dense SGBM on the
   rectified pair, or sparse left-right matching), landmarks, and a GTSAM sliding-window
   bundle adjustment on each new keyframe; frames between keyframes are stored relative
   to their keyframe, so refinement moves them too;
5. outputs (:mod:`.observers`): the rerun recording and the output files observe each
   frame's :class:`~.observers.FrameEvent` and read the rest through a narrow view.

Lost tracking: a new segment starts at the frame (a keyframe from its stereo depth, placed
at the last known pose) and the break is recorded. Frames already solved are never dropped.

Frames and units: internally the world is the rectified left camera of the first keyframe,
poses ``T_wc`` mm. The written trajectory is the RAW left camera (the one ground truth
describes), with the world = the raw left camera of the first keyframe.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from ride_vo import geometry as geo
from ride_vo import outputs
from ride_vo.errors import InputError
from ride_vo.tracking import extraction
from ride_vo.tracking.config import TrackerConfig
from ride_vo.tracking.frontend import FrontEnd
from ride_vo.tracking.intake import FrameSource, Prefetcher
from ride_vo.tracking.keyframes import need_keyframe
from ride_vo.tracking.landmarks import Landmarks
from ride_vo.tracking.mapping import Map
from ride_vo.tracking.observers import FrameEvent, OutputWriter, RecordingObserver
from ride_vo.tracking.report import build_summary
from ride_vo.tracking.state import (
    FrameInput,
    FrameRecord,
    Keyframe,
    Tracked,
    TrackResult,
    add_ms,
)

log = logging.getLogger(__name__)


def _starts_segment(rec, kf) -> None:
    """Record frame ``rec`` as the first keyframe ``kf`` of a new segment."""
    rec.status, rec.kf, rec.T_kf_c, rec.segment = "keyframe", kf.id, np.eye(4), kf.segment


class Tracker:
    """Stateful tracker over one sequence (use :func:`track`)."""

    def __init__(
        self, sequence: Any, cfg: TrackerConfig, out_dir: Path, progress: bool = False
    ) -> None:
        from ride_vo import features

        t0 = time.perf_counter()
        cfg.check()  # a setting out of range is an InputError before any frame is read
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
        self.feat_name, self.input_size, self.feat_note = extraction.resolve_features(cfg)
        self.device = "cuda" if extraction.use_gpu(cfg.device) else "cpu"
        self.precision = extraction.resolve_precision(cfg, self.feat_name)
        self.alignment = extraction.resolve_alignment(cfg, self.feat_name)
        # the learned extractor's onnxruntime intra-op threads (0: onnxruntime's default)
        learned = self.feat_name in features.LEARNED
        for key in ("precision", "alignment"):  # said, not silently ignored
            v = (getattr(cfg, key) or "auto").lower()
            if not learned and v != "auto":
                log.warning(
                    "%s %s has no effect on %s (learned features only)", key, v, self.feat_name
                )
        self.onnx_threads = extraction.onnx_threads(cfg) if learned else 0
        opts = extraction.extractor_options(cfg, self.feat_name, self.input_size)
        self.extractor = features.load_extractor(self.feat_name, **opts)
        # the file that runs (int8: <name>.int8.trunk.onnx, not the fp32 model the note names)
        self.model_file = str(getattr(self.extractor, "model_path", "") or "") or None
        if self.feat_note and self.model_file and self.precision == "int8":
            self.feat_note += f", int8 ({Path(self.model_file).name})"
        extraction.quiet_session(self.extractor, cfg)
        method, mopts = extraction.matcher_for(cfg, self.feat_name)
        self.frontend = FrontEnd(cfg, self.K, method, mopts)
        self.map = Map(
            cfg,
            self.K,
            self.baseline,
            rect,
            lambda: features.load_extractor(self.feat_name, **opts),
        )
        self.source = FrameSource(sequence, rect, self.extractor, cfg)
        self.pipeline_depth = max(0, int(cfg.prefetch_frames))
        self.frames: list[FrameRecord] = []
        self.frames_by_index: dict[int, FrameRecord] = {}
        self.cur: Keyframe | None = None
        self.check_failures = 0
        # frames whose right image a keyframe needed but that did not decode (frame, reason)
        self.right_image_errors: list[dict[str, Any]] = []
        self.last_T_wc: np.ndarray | None = None
        self.gt = None
        self.gt_G0: np.ndarray | None = None
        try:
            self.gt = sequence.ground_truth()
        except Exception as e:  # a reader's GT problem must not stop tracking
            log.warning("ground truth unavailable: %s", e)
        from ride_vo.recording import Recorder

        self.rec = Recorder(
            self.out / outputs.RECORDING if cfg.record else None,
            self.K,
            self.size,
            app_id="ride-vo",
        )
        self.observers: list[tuple[str, Any]] = [
            (
                "record",
                RecordingObserver(
                    self.rec, cfg.record_every, cfg.refine, background=cfg.record_background
                ),
            ),
            ("write", OutputWriter(self.out, sequence.name, cfg.write_every)),
        ]
        # import the stages' libraries now, so their import time counts as setup rather
        # than as the first keyframe's depth or refinement
        import evo.core.transformations  # noqa: F401  (the trajectory writer's quaternions)

        import ride_vo.matching  # noqa: F401
        import ride_vo.stereo_depth  # noqa: F401

        if cfg.refine:
            import ride_vo.graph  # noqa: F401
        self.status = "running"
        self.error: str | None = None  # why the run stopped, when status is "failed"
        self._feed: Any = None
        self._event: FrameEvent | None = None
        self._t_loop: float | None = None
        self._loop_s: float | None = None
        self.t_start = time.perf_counter()
        self.setup_s = self.t_start - t0

    # -- the view observers read (see observers.TrackerView) --------------------------------

    @property
    def keyframes(self) -> list[Keyframe]:
        return self.map.keyframes

    @property
    def landmarks(self) -> Landmarks:
        return self.map.landmarks

    def _pose(self, r: FrameRecord) -> np.ndarray | None:
        return self.map.pose(r)

    def positions(self) -> np.ndarray:
        P = [p[:3, 3] for p in (self.map.pose(r) for r in self.frames) if p is not None]
        return np.array(P).reshape(-1, 3)

    def map_size(self) -> int:
        return len(self.map.landmarks)

    def map_points(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        return self.map.landmarks.slice(start, stop)

    def posed(self) -> tuple[list[float], list[np.ndarray]]:
        """Timestamps and raw-left ``T_wc`` (mm, world = raw left camera of keyframe 0)."""
        stamps, poses = [], []
        for r in self.frames:
            T = self.map.pose(r)
            if T is not None:
                stamps.append(r.timestamp)
                poses.append(self.S @ T @ self.S_inv)
        return stamps, poses

    def keyframe_poses(self) -> tuple[list[float], list[np.ndarray]]:
        kfs = [k for k in self.map.keyframes if k.frame_index in self.frames_by_index]
        return (
            [self.frames_by_index[k.frame_index].timestamp for k in kfs],
            [self.S @ k.T_wc @ self.S_inv for k in kfs],
        )

    def raw_map(self) -> tuple[np.ndarray, np.ndarray]:
        P, C = self.map.landmarks.all()
        return P @ self.S[:3, :3].T, C

    @property
    def recording_error(self) -> str | None:
        """Why run.rrd stopped early (a recorder error; the run went on), else None."""
        return self.observers[0][1].failed

    def loop_seconds(self) -> float:
        if self._loop_s is not None:
            return self._loop_s
        return time.perf_counter() - (self._t_loop or self.t_start)

    def summary(self, final: bool) -> dict[str, Any]:
        return build_summary(self, final)

    def write_outputs(self, final: bool = False) -> dict[str, Any]:
        return self.observers[1][1].write(self, final=final, points=True)

    # -- ground truth ----------------------------------------------------------------------

    def _gt_pose_of(self, frame) -> np.ndarray | None:
        if frame.T_wc is not None:
            return np.asarray(frame.T_wc, dtype=np.float64)
        if self.gt is not None and len(self.gt[0]):
            stamps, poses = self.gt
            i = int(np.argmin(np.abs(stamps - frame.timestamp)))
            if abs(stamps[i] - frame.timestamp) < 1e-3:
                return poses[i]
        return None

    def _gt_positions(self) -> np.ndarray | None:
        """Ground-truth positions (raw-left T_wc) in the tracker's internal world."""
        if self.gt is None or self.gt_G0 is None or not len(self.gt[0]):
            return None
        A = self.S_inv @ geo.inv_se3(self.gt_G0)
        return np.array([(A @ G @ self.S)[:3, 3] for G in self.gt[1]])

    # -- the per-frame step -------------------------------------------------------------------

    def _input(self, i: int) -> tuple[FrameInput, float]:
        """Frame i's intake (from the prefetching worker when running), and the ms waited."""
        t0 = time.perf_counter()
        inp = None
        if self._feed is not None:
            for cand, _ in self._feed:
                if cand.index == i:
                    inp = cand
                    break
                if cand.index > i:  # pragma: no cover - indices only increase
                    break
        if inp is None:
            inp = self.source(i)
        return inp, (time.perf_counter() - t0) * 1e3

    def _start_segment(
        self, inp: FrameInput, times: dict[str, float], ev: FrameEvent
    ) -> Keyframe | None:
        T = np.eye(4) if self.last_T_wc is None else self.last_T_wc.copy()
        kf = self.map.start_segment(inp, T, times)
        if kf is not None and self.gt_G0 is None:
            self.gt_G0 = self._gt_pose_of(inp.frame)
            ev.ground_truth = self._gt_positions()
        return kf

    def step(self, i: int) -> FrameRecord:
        """Track frame ``i``: intake -> features -> matches -> pose -> keyframe decision ->
        refinement. Returns its record; the frame's event waits in ``_event`` for the
        observers (:meth:`run` hands it on)."""
        inp, wait_ms = self._input(i)
        times: dict[str, float] = {}
        rec = FrameRecord(i, inp.timestamp, "lost", times_ms=times)
        times.update(inp.times_ms)
        if self._feed is not None and self.pipeline_depth > 0:
            # intake ran on the worker; what of it did not overlap with tracking is the wait
            times["overlap"] = wait_ms - sum(inp.times_ms.values())
        ev = FrameEvent(rec, image=inp.left_r)
        self._event = ev
        if inp.error:
            rec.reason = inp.error
            log.warning("frame %d: %s", i, inp.error)
        elif inp.skip:
            rec.status, rec.reason = "skipped", inp.skip
            ev.messages.append(f"frame {i}: skipped ({rec.reason})")
        elif inp.problem:
            rec.reason = inp.problem
            ev.messages.append(f"frame {i}: {inp.problem}")
        else:
            self._track_frame(inp, rec, ev, times)
            if inp.right_error:
                self._right_image_failed(inp, rec, ev)
        return rec

    def _right_image_failed(self, inp: FrameInput, rec: FrameRecord, ev: FrameEvent) -> None:
        """Record that the frame's right image, decoded for a keyframe, was not usable: the
        frame went on without stereo depth (as a frame without a right image does)."""
        why = f"right image not usable, no stereo depth: {inp.right_error}"
        rec.reason = f"{rec.reason}; {why}" if rec.reason else why
        self.right_image_errors.append({"frame": inp.index, "reason": inp.right_error})
        ev.messages.append(f"frame {inp.index}: {why}")
        log.warning("frame %d: %s", inp.index, why)

    def _track_frame(
        self, inp: FrameInput, rec: FrameRecord, ev: FrameEvent, times: dict[str, float]
    ) -> None:
        cfg, i, f = self.cfg, inp.index, inp.features
        assert f is not None
        tracked: Tracked | None = None
        if self.cur is None:
            kf = self._start_segment(inp, times, ev)
            if kf is None:
                rec.reason = "too few depth points to start"
            else:
                self.cur = kf
                _starts_segment(rec, kf)
        else:
            older = self.map.recovery_candidates(self.cur)
            tracked, recovered_on = self.frontend.track_with_recovery(
                self.cur, older, f, times, self.last_T_wc
            )
            if recovered_on is not None:
                self.cur = recovered_on
                ev.messages.append(f"frame {i}: recovered on keyframe {recovered_on.id}")
            if not tracked.ok:
                reason = tracked.reason
                kf = self._start_segment(inp, times, ev)
                if kf is None:
                    rec.reason = f"lost ({reason}); no depth for a new segment"
                else:
                    ev.messages.append(f"frame {i}: lost ({reason}), new segment {kf.segment}")
                    self.cur = kf
                    _starts_segment(rec, kf)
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
            if need_keyframe(cfg, kf, tracked, i):
                new = self.map.make_keyframe(inp, T_wc, tracked, times)
                if new is not None:
                    self.cur = new
                    rec.status, rec.kf, rec.T_kf_c = "keyframe", new.id, np.eye(4)
                    self.map.refine(new, times)
        T_wc = self.map.pose(rec)
        if T_wc is not None:
            self.last_T_wc = T_wc
        ev.T_wc = T_wc
        ev.keypoints = f.keypoints
        ev.is_keyframe = rec.status == "keyframe"
        ev.refined = bool(self.map.ba_stats)
        if tracked is not None and len(tracked.matches):
            mm = tracked.matches
            ev.match_kf_points = tracked.kf.features.keypoints[mm[:, 0]]
            ev.match_points = f.keypoints[mm[:, 1]]
            ev.inlier_mask = tracked.inlier_mask

    def _notify(self, ev: FrameEvent) -> None:
        times = ev.record.times_ms
        for stage, obs in self.observers:
            t0 = time.perf_counter()
            obs.on_frame(self, ev)
            times[stage] = times.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3

    def run(self, indices: range) -> None:
        from tqdm import tqdm

        self.frames_by_index = {}
        feed = iter(Prefetcher(self.source, indices, self.pipeline_depth))
        self._feed = feed
        bar = tqdm(indices, disable=not self.progress, unit="frame", dynamic_ncols=True, leave=True)
        self._t_loop = time.perf_counter()
        try:
            for k, i in enumerate(bar):
                self._event = None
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
                ev = self._event if self._event is not None and self._event.record is rec else None
                self._notify(ev or FrameEvent(rec))
                if self.progress:
                    el = time.perf_counter() - self._t_loop
                    bar.set_postfix(
                        fps=f"{(k + 1) / el:.1f}",
                        inliers=rec.inliers,
                        kf=len(self.map.keyframes),
                        seg=len(self.map.segments),
                    )
        except KeyboardInterrupt:
            self.status = "interrupted"
            raise
        except InputError as e:  # e.g. frames too small for the network: nothing more can run
            self.status = "failed"
            self.error = str(e)
            raise
        finally:
            # the recorder's worker finishes the frames handed to it: that wait is part of
            # the run (the last frame's record time), so frames/s stays honest
            t0 = time.perf_counter()
            try:
                self.observers[0][1].flush()
            finally:
                if self.frames:
                    add_ms(self.frames[-1].times_ms, "record", t0, time.perf_counter())
            self._loop_s = time.perf_counter() - self._t_loop
            bar.close()
            self._feed = None
            feed.close()  # stops the worker
            self.frontend.close()
            try:
                self.observers[1][1].on_finish(self)
            finally:
                self.observers[0][1].on_finish(self)


def track(
    sequence: Any,
    config: TrackerConfig | None = None,
    out_dir: str | Path = "runs/out",
    frames: range | None = None,
    progress: bool = False,
) -> TrackResult:
    """Track ``sequence`` (a :class:`ride_vo.datasets.base.Sequence`, or a path that
    :func:`ride_vo.datasets.open_sequence` opens) into ``out_dir``.

    ``config``: a :class:`TrackerConfig` or a dict of its settings. ``frames``: increasing
    0-based frame indices (a ``range`` or a list; default all). Writes trajectory.txt,
    keyframes.txt, points.ply, summary.json (and run.rrd when ``config.record``) as it
    goes; returns the summary and per-frame records. Bad arguments are an InputError.
    """
    if isinstance(sequence, str | Path):
        from ride_vo.datasets import open_sequence

        sequence = open_sequence(sequence)
    if isinstance(config, dict):
        config = TrackerConfig.from_dict(config)
    if config is not None and not isinstance(config, TrackerConfig):
        raise InputError(f"track: config must be a TrackerConfig or a dict, not {config!r}")
    if not isinstance(out_dir, str | Path) or str(out_dir) == "":
        raise InputError(f"track: out_dir must be a folder path, not {out_dir!r}")
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise InputError(f"track: out_dir {out_dir} exists and is not a folder")
    indices = checked_frames(frames, len(sequence))
    cfg = config or TrackerConfig()
    tr = Tracker(sequence, cfg, Path(out_dir), progress=progress)
    tr.run(indices)
    stamps, poses = tr.posed()
    summary = json_roundtrip(Path(out_dir) / outputs.SUMMARY)
    res = TrackResult(Path(out_dir), summary, tr.frames, tr.keyframes)
    res._poses = (np.array(stamps), np.array(poses).reshape(-1, 4, 4))  # type: ignore[attr-defined]
    return res


def checked_frames(frames: Any, n: int) -> range | list[int]:
    """``frames`` (None: all ``n``) as increasing indices within [0, n); an InputError that
    says what is wrong otherwise (``--frames`` strings: :func:`parse_frames`)."""
    if frames is None:
        return range(n)
    if isinstance(frames, str | bytes) or not hasattr(frames, "__iter__"):
        raise InputError(f"frames {frames!r}: expected a range or a list of frame indices")
    idx = list(frames)
    if not all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in idx):
        raise InputError(f"frames: indices must be integers, not {idx[:5]!r}")
    if not idx:
        raise InputError(f"frames: empty, for a sequence of {n} frames")
    bad = [int(i) for i in idx if not 0 <= i < n]
    if bad:
        raise InputError(f"frames: {bad[:3]} outside the sequence's frames 0-{n - 1}")
    if any(b <= a for a, b in zip(idx, idx[1:])):
        raise InputError("frames: indices must increase (each frame once, in order)")
    return frames if isinstance(frames, range) else [int(i) for i in idx]


def json_roundtrip(path: Path) -> dict[str, Any]:
    import json

    return json.loads(path.read_text())
