"""Observers of a run: the rerun recording and the output files.

The tracker hands each observer one :class:`FrameEvent` per frame and text events; an
observer reads the rest through the narrow :class:`TrackerView` (the posed trajectory, the
map points, the summary) and never changes the tracker's state.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ride_vo import outputs
from ride_vo.tracking.state import FrameRecord

log = logging.getLogger(__name__)


@dataclass
class FrameEvent:
    """What one frame produced, for observers (internal world, mm)."""

    record: FrameRecord
    T_wc: np.ndarray | None = None
    image: np.ndarray | None = None  # the rectified left image (None: unreadable)
    keypoints: np.ndarray | None = None
    match_kf_points: np.ndarray | None = None
    match_points: np.ndarray | None = None
    inlier_mask: np.ndarray | None = None
    is_keyframe: bool = False
    refined: bool = False  # a window refinement moved the keyframes (the whole path changed)
    messages: list[str] = field(default_factory=list)
    ground_truth: np.ndarray | None = None  # (N,3) mm in the internal world, once per run


def trajectory_header(title: str, n_segments: int) -> str:
    """The header of trajectory.txt / keyframes.txt: what the columns are, in which unit and
    quaternion order (``unit: m`` also tells ``read_ground_truth`` the unit), and, after a
    tracking loss, that the segments do not connect."""
    lines = [
        f"{title}: left camera-to-world, world = left camera of the first keyframe",
        "timestamp tx ty tz qx qy qz qw (unit: m; seconds; quaternion order xyzw, w last)",
    ]
    if n_segments > 1:
        lines.append(
            f"{n_segments} segments (tracking was lost {n_segments - 1} times): each segment "
            "starts where the last pose was known and its motion does not connect to the one "
            "before; summary.json 'segments' gives their frames"
        )
    return "\n".join(lines)


class TrackerView(Protocol):
    """The read-only side of the tracker that observers see."""

    def positions(self) -> np.ndarray: ...  # (N,3) mm, internal world, every posed frame

    def map_size(self) -> int: ...  # landmarks so far (ids 0 .. map_size - 1)

    def map_points(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]: ...  # ids

    def posed(self) -> tuple[list[float], list[np.ndarray]]: ...  # raw-left T_wc, mm

    def keyframe_poses(self) -> tuple[list[float], list[np.ndarray]]: ...  # raw-left T_wc

    def raw_map(self) -> tuple[np.ndarray, np.ndarray]: ...  # all landmarks, raw-left, mm

    def summary(self, final: bool) -> dict[str, Any]: ...


class RecordingObserver:
    """Logs each frame to a :class:`ride_vo.recording.Recorder` (``run.rrd``).

    Each frame becomes a list of recorder calls whose arguments are snapshots (no live
    tracker state). With ``background`` they run on one worker thread, in order, while the
    tracker goes on with the next frame: the recording holds the same rows either way. At
    most ``QUEUE_FRAMES`` frames wait (the tracker then waits, so memory stays bounded and
    the wait counts as the frame's ``record`` time). A recorder error, in either mode, stops
    the recording with a warning (``failed`` says why) and never the run.

    The map goes in blocks of ``MAP_BLOCK`` consecutive landmarks
    (``world/map_points/<block>``): a keyframe logs the blocks its new points went into, as
    first measured, and the end of the run logs every block once more with the refined
    positions. The recording grows with the map, not with the map times the keyframes, and
    the viewer shows the whole map at every frame."""

    QUEUE_FRAMES = 4
    # frames that may wait here while run.rrd is still opening on the recorder's thread (about
    # a second: rerun's import and blueprint); ORB tracks ~10 a second
    OPENING_FRAMES = 16
    MAP_BLOCK = 2048

    def __init__(
        self, recorder: Any, record_every: int, refine: bool, background: bool = False
    ) -> None:
        self.rec, self.every, self.refine = recorder, max(1, int(record_every)), refine
        self.failed: str | None = None
        self._map_logged = 0  # landmarks logged so far
        self._last_frame: int | None = None  # the last frame handed over
        self._jobs: queue.Queue | None = None
        self._pending: list[list[tuple[str, tuple]]] = []  # frames waiting for the opening
        self._worker: threading.Thread | None = None
        if background and getattr(recorder, "enabled", False):
            self._jobs = queue.Queue(maxsize=self.QUEUE_FRAMES)
            self._worker = threading.Thread(target=self._work, name="ride-vo-recorder", daemon=True)
            self._worker.start()

    def calls(self, view: TrackerView, ev: FrameEvent) -> list[tuple[str, tuple]]:
        """The recorder calls for frame ``ev``: (method name, arguments), in order. Call it
        once per frame: it notes how much of the map it has handed over."""
        r = ev.record
        self._last_frame = r.index
        out: list[tuple[str, tuple]] = [("set_frame", (r.index,))]
        if ev.ground_truth is not None:
            out.append(("log_ground_truth", (ev.ground_truth,)))
        out += [("log_event", (m,)) for m in ev.messages]
        if r.status == "skipped":
            return out
        if ev.image is not None and r.index % self.every == 0:
            out.append(("log_image", (ev.image,)))
        if ev.keypoints is None:  # a failed image check: the image only
            return out
        if ev.match_kf_points is not None and len(ev.match_kf_points):
            out.append(
                (
                    "log_features",
                    (ev.keypoints, ev.match_kf_points, ev.match_points, ev.inlier_mask),
                )
            )
        else:
            out.append(("log_features", (ev.keypoints,)))
        T_wc = None if ev.T_wc is None else np.array(ev.T_wc, copy=True)
        out.append(("log_pose", (T_wc, ev.is_keyframe)))
        if ev.is_keyframe:
            n = view.map_size()
            out += self.map_calls(view, self._map_logged, n)
            self._map_logged = n
            if ev.refined and self.refine:
                out.append(("replace_trajectory", (view.positions(),)))
        out.append(("log_scalars", (r.inliers, r.matches, dict(r.times_ms))))
        return out

    def map_calls(self, view: TrackerView, start: int, stop: int) -> list[tuple[str, tuple]]:
        """``log_map`` of every block that holds ids ``start`` .. ``stop - 1``, whole."""
        B = self.MAP_BLOCK
        return [
            ("log_map", (*view.map_points(b * B, min(stop, (b + 1) * B)), b))
            for b in range(start // B, (stop + B - 1) // B)
        ]

    def _apply(self, calls: list[tuple[str, tuple]]) -> None:
        for name, args in calls:
            getattr(self.rec, name)(*args)

    def _apply_safely(self, calls: list[tuple[str, tuple]]) -> None:
        if self.failed:
            return
        try:
            self._apply(calls)
        except Exception as e:  # the recording is an output: it must not stop the run
            self.failed = f"{type(e).__name__}: {e}"
            log.warning("recording stopped at frame %s: %s", calls[0][1][0], self.failed)

    def _work(self) -> None:
        assert self._jobs is not None
        while True:
            calls = self._jobs.get()
            if calls is None:
                return
            self._apply_safely(calls)

    def on_frame(self, view: TrackerView, ev: FrameEvent) -> None:
        self._submit(self.calls(view, ev))

    def _submit(self, calls: list[tuple[str, tuple]]) -> None:
        if not calls:
            return
        if self._jobs is not None:
            self._jobs.put(calls)
            return
        # while the recorder is still opening (on its thread), up to OPENING_FRAMES frames
        # wait here instead of the tracker; then they go out in order, before this one
        self._pending.append(calls)
        if len(self._pending) <= self.OPENING_FRAMES and not self.rec.ready():
            return
        self._drain()

    def _drain(self) -> None:
        """Log the frames waiting for the opening, in order (waits for it if need be)."""
        pending, self._pending = self._pending, []
        for c in pending:
            self._apply_safely(c)

    def flush(self) -> None:
        """Wait until every frame handed over so far is logged."""
        self._drain()
        if self._worker is not None:
            assert self._jobs is not None
            self._jobs.put(None)
            self._worker.join()
            self._worker, self._jobs = None, None

    def on_finish(self, view: TrackerView) -> None:
        if self._map_logged and self._last_frame is not None:  # the refined map, last frame
            # the time is set again: after a flush these calls run on this thread, whose
            # rerun time context is not the worker's
            self._submit(
                [("set_frame", (self._last_frame,))] + self.map_calls(view, 0, view.map_size())
            )
        self.flush()
        try:
            self.rec.close()
        except Exception as e:  # as in _apply_safely: a recording error never stops the run
            if not self.failed:
                self.failed = f"{type(e).__name__}: {e}"
                log.warning("recording could not be finished: %s", self.failed)


class OutputWriter:
    """trajectory.txt, keyframes.txt and summary.json, rewritten (atomically) every
    ``write_every`` frames; points.ply (the whole map, the largest file) at every
    ``PLY_EVERY``-th of those writes; all four at the end (also after Ctrl-C).

    Each periodic write rewrites files that grow with the run, so on a long run a write
    is skipped until ``SPACING`` times the last one's duration has passed since it ended:
    the periodic writes take at most about 1 / SPACING of the run's time, however long it
    gets. The final files do not depend on it."""

    PLY_EVERY = 4
    SPACING = 20.0

    def __init__(self, out_dir: Path, sequence_name: str, write_every: int) -> None:
        self.out, self.name, self.every = Path(out_dir), sequence_name, max(1, int(write_every))
        self.count = 0
        self.writes = 0
        self._last_s = 0.0  # duration of the last periodic write
        self._last_end = -float("inf")

    def on_frame(self, view: TrackerView, ev: FrameEvent) -> None:
        self.count += 1
        if self.count % self.every:
            return
        now = time.perf_counter()
        if now - self._last_end < self.SPACING * self._last_s:
            return
        self.writes += 1
        self.write(view, final=False, points=self.writes % self.PLY_EVERY == 1)
        self._last_end = time.perf_counter()
        self._last_s = self._last_end - now

    def on_finish(self, view: TrackerView) -> None:
        self.write(view, final=True, points=True)

    def write(self, view: TrackerView, final: bool, points: bool) -> dict[str, Any]:
        summary = view.summary(final)
        hdr = trajectory_header(f"ride-vo run {self.name}", summary.get("n_segments", 1))
        stamps, poses = view.posed()
        outputs.write_trajectory(self.out / outputs.TRAJECTORY, stamps, poses, header=hdr)
        kst, kps = view.keyframe_poses()
        outputs.write_trajectory(
            self.out / outputs.KEYFRAMES, kst, kps, header=hdr.replace("run", "keyframes of", 1)
        )
        if points:
            outputs.write_ply(self.out / outputs.POINTS, *view.raw_map())
        outputs.write_summary(self.out / outputs.SUMMARY, summary)
        return summary
