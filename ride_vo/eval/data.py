"""Input data of the experiments: a sequence opened for evaluation.

:func:`open_eval_sequence` wraps :func:`ride_vo.datasets.open_sequence` and names frames by
their *frame number* (the reader's ``frame_numbers`` — the last integer in the left image's
file name, ``frame_00101.jpg`` -> 101 — else position + 1). Ground-truth poses ``T_wc``
(mm) come from the sequence itself or from a TUM file (``gt_path``), which the reader
associates by the header's frame rule or by timestamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ride_vo.datasets.base import Sequence, StereoCalibration
from ride_vo.errors import InputError


def _gray(img: np.ndarray | None) -> np.ndarray | None:
    if img is None or img.ndim == 2:
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


@dataclass
class EvalSequence:
    """Frames by number: ``left(n)``/``right(n)`` uint8 grayscale, ``poses[n]`` T_wc mm.

    ``read(n)`` is the frame or None when its images cannot be read, the reason then in
    ``skipped[n]``: the experiments leave such a frame out (a single bad frame is not
    fatal) and say so in their results."""

    path: Path
    seq: Sequence
    numbers: list[int]
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)  # frame number -> why unreadable

    @property
    def calibration(self) -> StereoCalibration:
        return self.seq.calibration

    def read(self, n: int):
        """Frame ``n`` (a :class:`~ride_vo.datasets.base.Frame`), or None when its images
        cannot be read (the reader has warned; the reason goes to ``skipped``)."""
        f = self.seq[self.numbers.index(n)]
        if f.left is None:
            self.skipped[n] = str(f.meta.get("error") or "unreadable")
            return None
        return f

    def frame(self, n: int):
        f = self.read(n)
        if f is None:
            raise InputError(f"{self.path}: frame {n} unreadable: {self.skipped[n]}")
        return f

    def left(self, n: int) -> np.ndarray:
        return _gray(self.frame(n).left)

    def right(self, n: int) -> np.ndarray | None:
        return _gray(self.frame(n).right)


def parse_range(text: str | None, numbers: list[int]) -> list[int]:
    """``"101-191"`` / ``"1,5,9"`` / None (all) -> the frame numbers present, in order."""
    if not text:
        return list(numbers)
    want: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
            elif part:
                a = b = int(part)
            else:
                continue
        except ValueError:
            raise InputError(f"--frames {text!r}: expected ranges like 101-191 or 1,5,9") from None
        if a > b:
            raise InputError(
                f"--frames {text}: range {part} is reversed (start {a} > end {b}); write {b}-{a}"
            )
        want.update(range(a, b + 1))
    out = [n for n in numbers if n in want]
    if not out:
        raise InputError(f"--frames {text}: no such frames (have {numbers[0]}..{numbers[-1]})")
    return out


def spread(numbers: list[int], k: int) -> list[int]:
    """``k`` frame numbers equally spaced over ``numbers`` (all if k >= len)."""
    if k >= len(numbers):
        return list(numbers)
    idx = np.rint(np.linspace(0, len(numbers) - 1, k)).astype(int)
    return [numbers[i] for i in idx]


def open_eval_sequence(path: str | Path, gt_path: str | Path | None = None) -> EvalSequence:
    """Open a sequence folder for evaluation (see the module docstring)."""
    from ride_vo.datasets import open_sequence

    path = Path(path)
    seq = open_sequence(path, ground_truth=gt_path)
    numbers = getattr(seq, "frame_numbers", None)
    numbers = [int(n) for n in numbers] if numbers is not None else list(range(1, len(seq) + 1))
    poses: dict[int, np.ndarray] = {}
    by_index = getattr(seq, "poses", None)
    if isinstance(by_index, dict):
        poses = {numbers[i]: np.asarray(T, np.float64) for i, T in by_index.items()}
    elif seq.has_ground_truth:
        for i in range(len(seq)):
            T = seq[i].T_wc
            if T is not None:
                poses[numbers[i]] = np.asarray(T, np.float64)
    return EvalSequence(path, seq, numbers, poses)
