"""The reader interface every sequence format implements.

Conventions (the whole package): pixel coordinates (x, y); camera frame x right, y down,
z forward; poses are camera-to-world ``T_wc`` 4x4 in millimetres; depth in millimetres
along the optical axis (z-depth).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ride_vo.datasets.rectify import Rectification

log = logging.getLogger(__name__)


@dataclass
class StereoCalibration:
    """Raw (unrectified) calibration of a stereo endoscope.

    ``R``, ``T`` map left-camera points into the right camera:
    ``x_right = R @ x_left + T`` (as ``cv2.stereoCalibrate``), T in mm.
    ``image_size`` is (width, height) in pixels. ``K_right``/``R``/``T`` are None for a
    monocular sequence.
    """

    K_left: np.ndarray
    D_left: np.ndarray
    image_size: tuple[int, int]
    K_right: np.ndarray | None = None
    D_right: np.ndarray | None = None
    R: np.ndarray | None = None
    T: np.ndarray | None = None

    @property
    def is_stereo(self) -> bool:
        return self.K_right is not None and self.R is not None and self.T is not None

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T)) if self.T is not None else 0.0


@dataclass
class Frame:
    """One time step of a sequence, as the file gives it (unrectified).

    A frame whose image could not be read (missing, unreadable, truncated, wrong size) is
    still returned by ``seq[i]`` with ``left = None`` (and ``right = None``) and the reason
    in ``meta["error"]``; ``frame.ok`` is False. The reader records it in ``seq.skipped``
    and logs a warning; iterating over a sequence skips such frames.

    From ``seq.load(i, defer_right=True)`` the right image may be undecoded: ``right`` is
    None and ``right_pending`` (a :class:`~ride_vo.datasets.images.PendingImage`, its file
    already checked up to the header) decodes it: ``right_pending.decode()`` ->
    ``(image, None)`` or ``(None, reason)``.
    """

    index: int
    timestamp: float  # seconds
    left: np.ndarray | None  # uint8, HxW (gray) or HxWx3 (BGR); None for a bad frame
    right: np.ndarray | None = None
    depth_mm: np.ndarray | None = None  # HxW float32, left camera z-depth, NaN/0 = unknown
    T_wc: np.ndarray | None = None  # 4x4 ground-truth pose, mm
    meta: dict = field(default_factory=dict)
    right_pending: Any = None  # PendingImage: the right image, checked but not decoded yet

    @property
    def ok(self) -> bool:
        """True when the images were read (no ``meta["error"]``)."""
        return self.left is not None and "error" not in self.meta


class Sequence:
    """Base class of the readers: ``len(seq)``, ``seq[i]`` and iteration in order.

    Subclasses set ``self.name``, ``self.path``, ``self.calibration`` and implement
    ``__len__`` and ``_load(i) -> Frame``. ``skipped`` records frames that could not be
    read (index -> reason); iteration skips them with a warning rather than failing.

    ``seq[i]`` always returns a Frame (a bad one has ``left is None`` and
    ``meta["error"]``); ``for f in seq`` yields only good frames. ``skipped`` fills as
    frames are read (readers do not pre-decode every file when they open). ``seq.rectification``
    is computed once (lazily) from ``seq.calibration``. ``ground_truth()`` returns
    ``(timestamps (N,) s, T_wc (N,4,4) mm)`` for the frames that have a pose, or None.
    """

    name: str
    path: str
    calibration: StereoCalibration

    def __init__(self) -> None:
        self.skipped: dict[int, str] = {}
        # set by the readers: per-frame timestamps (s), file frame numbers, and the
        # ground-truth poses by frame index (T_wc, mm) for the frames that have one
        self.timestamps: np.ndarray = np.zeros(0)
        self.frame_numbers: list[int] = []
        self.poses: dict[int, np.ndarray] = {}

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _load(self, i: int) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._load(i)

    def load(self, i: int, *, defer_right: bool = False) -> Frame:
        """``seq[i]``; with ``defer_right`` the reader may leave the right image undecoded
        (``Frame.right_pending``), for a consumer that needs it only sometimes. Readers
        that cannot defer (the default) decode it as ``seq[i]`` does."""
        if not defer_right:
            return self[i]
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._load_deferred(i)

    def _load_deferred(self, i: int) -> Frame:
        """``_load(i)`` with the right image left undecoded where the format allows it."""
        return self._load(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            frame = self[i]
            if frame.ok:
                yield frame

    @property
    def has_ground_truth(self) -> bool:
        return bool(getattr(self, "poses", None))

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(timestamps (N,) s, T_wc (N,4,4) mm)`` of the frames with a pose, or None.

        Timestamps are the frames' own (``self.timestamps``), in frame order."""
        poses = getattr(self, "poses", None)
        if not poses:
            return None
        idx = sorted(poses)
        return np.asarray(self.timestamps)[idx].copy(), np.stack([poses[i] for i in idx])

    @property
    def rectification(self) -> Rectification:
        """The sequence's :class:`~ride_vo.datasets.rectify.Rectification`, computed once."""
        rect = getattr(self, "_rectification", None)
        if rect is None:
            from ride_vo.datasets.rectify import Rectification

            rect = Rectification(self.calibration)
            self._rectification = rect
        return rect

    def _bad_frame(self, i: int, timestamp: float, reason: str) -> Frame:
        """Record frame ``i`` as skipped (warning once) and return its error Frame."""
        if i not in self.skipped:
            self.skipped[i] = reason
            log.warning("%s: frame %d skipped: %s", getattr(self, "name", "sequence"), i, reason)
        return Frame(index=i, timestamp=timestamp, left=None, meta={"error": reason})
