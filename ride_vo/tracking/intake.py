"""Frame intake: read, rectify, check the image, extract features -> :class:`FrameInput`.

Intake depends on the frame alone (no tracker state), so :class:`Prefetcher` can run it for
frame i+1 on a worker thread while frame i is tracked: OpenCV and onnxruntime release the
GIL, and the outputs are the same as a sequential run's (the same calls on the same data).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np

from ride_vo.errors import InputError
from ride_vo.tracking.config import TrackerConfig
from ride_vo.tracking.state import FrameInput, add_ms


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


def to_gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


class FrameSource:
    """``source(i) -> FrameInput``: one frame read, rectified, checked and extracted.

    Times (ms) go to ``FrameInput.times_ms``: read, rectify (with the image check),
    features. A reader's error on one frame is a skipped frame, never an exception
    (except InputError, which stops the run). The right image is read undecoded where the
    reader allows it (``seq.load(i, defer_right=True)``): a keyframe decodes it, and
    counts that time as its ``read``."""

    def __init__(self, sequence: Any, rect: Any, extractor: Callable, cfg: TrackerConfig) -> None:
        self.seq, self.rect, self.extractor, self.cfg = sequence, rect, extractor, cfg

    def __call__(self, i: int) -> FrameInput:
        try:
            return self._intake(i)
        except (KeyboardInterrupt, InputError):
            raise
        except Exception as e:  # never crash mid-run: the tracker records the frame as lost
            return FrameInput(i, error=f"internal error: {type(e).__name__}: {e}")

    def _intake(self, i: int) -> FrameInput:
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        try:
            frame = self.seq.load(i, defer_right=True)
            err = frame.meta.get("error") if frame.left is None or "error" in frame.meta else None
        except InputError:
            raise
        except Exception as e:  # a broken file must not stop the run
            frame, err = None, f"unreadable: {e}"
        t1 = time.perf_counter()
        add_ms(times, "read", t0, t1)
        stamp = float(frame.timestamp) if frame is not None else float("nan")
        inp = FrameInput(i, frame, stamp, times_ms=times)
        if frame is None or err or frame.left is None:
            inp.skip = str(err or "no image")
            return inp
        inp.left_r = self.rect.rectify_left(frame.left)
        pending = frame.right_pending
        if frame.right is not None or pending is not None:
            # decoded (when deferred) and rectified when a keyframe needs it (stereo depth)
            inp.right_raw, inp.rectify_right = frame.right, self.rect.rectify_right
            inp.decode_right = pending.decode if pending is not None else None
        inp.gray = to_gray(inp.left_r)
        inp.problem = image_problem(inp.gray, self.cfg)
        t2 = time.perf_counter()
        add_ms(times, "rectify", t1, t2)
        if inp.problem:
            return inp
        inp.features = self.extractor(inp.gray)
        add_ms(times, "features", t2, time.perf_counter())
        return inp


class Prefetcher:
    """Iterate ``source(i)`` over ``indices`` with up to ``depth`` frames in flight on one
    worker thread (``depth=0``: sequential, in the caller's thread).

    ``wait_ms`` of each yielded input is the time the caller waited for it (the part of
    intake that did not overlap with tracking)."""

    def __init__(self, source: Callable[[int], FrameInput], indices: Iterable[int], depth: int):
        self.source, self.indices, self.depth = source, list(indices), max(0, int(depth))
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def __iter__(self) -> Iterator[tuple[FrameInput, float]]:
        if self.depth == 0:
            for i in self.indices:
                t0 = time.perf_counter()
                inp = self.source(i)
                yield inp, (time.perf_counter() - t0) * 1e3
            return
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="ride-vo-intake")
        pending: list[Future] = []
        it = iter(self.indices)
        try:
            for i in it:
                pending.append(self._pool.submit(self.source, i))
                if len(pending) >= self.depth:
                    break
            while pending:
                t0 = time.perf_counter()
                inp = pending.pop(0).result()
                wait = (time.perf_counter() - t0) * 1e3
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(self._pool.submit(self.source, nxt))
                yield inp, wait
        finally:
            for p in pending:
                p.cancel()
            self._pool.shutdown(wait=True)
            self._pool = None
