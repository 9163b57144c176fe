"""Frame access to a video file through ``cv2.VideoCapture``.

Sequential reads (the usual case) decode each frame once; a jump seeks with
``CAP_PROP_POS_FRAMES`` (exact for the intra-coded and mp4v files used here, possibly
approximate for long-GOP H.264). The frame count is the container's
``CAP_PROP_FRAME_COUNT``; when the container gives none it is found by grabbing through
the file once. A frame that fails to decode is reported as ``(None, reason)``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ride_vo.errors import InputError


class VideoFrames:
    """``len(v)``, ``v.read(i) -> (BGR image | None, reason | None)``, ``v.fps``, ``v.size``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: video file not found")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise InputError(f"{self.path}: cannot open as a video")
        n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if n <= 0:
            n = 0
            while self._cap.grab():
                n += 1
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        if n <= 0:
            raise InputError(f"{self.path}: video has no frames")
        self._n = n
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if fps > 0 else None
        self.size = (
            int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
        self._next = 0

    def __len__(self) -> int:
        return self._n

    def read(self, i: int) -> tuple[np.ndarray | None, str | None]:
        if not 0 <= i < self._n:
            raise IndexError(i)
        if i != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, img = self._cap.read()
        self._next = i + 1
        if not ok or img is None:
            self._next = -1  # force a seek next time
            return None, f"{self.path}: frame {i} does not decode (truncated video?)"
        return img, None

    def close(self) -> None:
        self._cap.release()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self._cap.release()
        except Exception:
            pass
