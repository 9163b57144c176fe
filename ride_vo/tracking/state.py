"""The data that flows through the tracker, stage to stage.

frame -> :class:`FrameInput` (read, rectified, checked, with its features) -> matches and a
pose (:class:`Tracked`) -> keyframe decision -> :class:`Keyframe` (the map) ->
:class:`FrameRecord` (what is written). Nothing here holds a reference back upstream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ride_vo import geometry as geo
from ride_vo.features.base import Features


@dataclass
class FrameInput:
    """One frame after intake and extraction (the front end's input).

    ``skip``: why the frame has no usable image ('' when it has one): unreadable or missing
    image (status 'skipped'); ``problem``: an image check that failed (black, blurred;
    status 'lost'). ``features`` is None for either.

    The right image is decoded and rectified on demand (:meth:`raw_right`,
    :meth:`rectified_right`): only keyframes need it (stereo depth), so a tracked frame
    skips its decode and remap. A decode that fails leaves the reason in ``right_error``
    and the frame without a right image, as a monocular one."""

    index: int
    frame: Any = None  # the dataset's Frame (depth_mm, T_wc, timestamp)
    timestamp: float = float("nan")
    left_r: np.ndarray | None = None
    right_raw: np.ndarray | None = None  # the raw right image, None for a monocular frame
    # decodes the right image when ``right_raw`` was left undecoded: () -> (image, None)
    # or (None, reason)
    decode_right: Callable[[], tuple[np.ndarray | None, str | None]] | None = None
    right_error: str = ""  # why the right image could not be decoded (on demand)
    rectify_right: Callable[[np.ndarray], np.ndarray] | None = None
    gray: np.ndarray | None = None
    features: Features | None = None
    skip: str = ""
    problem: str = ""
    error: str = ""  # an exception in intake (the frame is recorded as lost)
    times_ms: dict[str, float] = field(default_factory=dict)
    _right_r: np.ndarray | None = field(default=None, repr=False)

    def raw_right(self) -> np.ndarray | None:
        """The raw right image (decoded once, on the first call, when it was deferred), or
        None: a monocular frame, or one whose right image did not decode (``right_error``)."""
        if self.right_raw is None and self.decode_right is not None:
            decode, self.decode_right = self.decode_right, None
            try:
                self.right_raw, why = decode()
            except Exception as e:  # a decoder's own error: the frame goes on without it
                self.right_raw, why = None, f"{type(e).__name__}: {e}"
            if self.right_raw is None:
                self.right_error = why or "right image not decodable"
        return self.right_raw

    def rectified_right(self) -> np.ndarray | None:
        """The rectified right image (computed once, on the first call), or None."""
        right = self.raw_right()
        if self._right_r is None and right is not None and self.rectify_right:
            self._right_r = self.rectify_right(right)
        return self._right_r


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
    retired: bool = False  # never matched again: its descriptors were dropped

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


def add_ms(times: dict[str, float], stage: str, t0: float, t1: float) -> None:
    """Add ``t1 - t0`` seconds to ``times[stage]`` in ms."""
    times[stage] = times.get(stage, 0.0) + (t1 - t0) * 1e3
