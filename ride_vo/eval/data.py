"""Input data of the experiments: a sequence folder opened for evaluation.

:func:`open_eval_sequence` gives frames by their *frame number* (the last integer in the
left image's file name, ``frame_00101.jpg`` -> 101; else position + 1), the raw stereo
calibration and, where known, ground-truth ``T_wc`` poses (mm) from the sequence itself or
from a TUM file (``gt_path``) associated by the header's frame rule or by timestamp.
It uses the project's reader (:func:`ride_vo.datasets.open_sequence`) when present and
falls back to a plain stereo folder (``left/``, ``right/``, a calibration file).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ride_vo.datasets.base import StereoCalibration
from ride_vo.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class EvalSequence:
    """Frames by number: ``left(n)``/``right(n)`` uint8 images, ``poses[n]`` T_wc mm."""

    path: Path
    numbers: list[int]
    calibration: StereoCalibration
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    _left: dict[int, object] = field(default_factory=dict, repr=False)
    _right: dict[int, object] = field(default_factory=dict, repr=False)
    _seq: object = None

    def left(self, n: int) -> np.ndarray:
        return self._read(self._left, n, "left")

    def right(self, n: int) -> np.ndarray | None:
        return self._read(self._right, n, "right")

    def _read(self, table: dict, n: int, side: str):
        src = table.get(n)
        if src is None and self._seq is not None:
            f = self._seq[self.numbers.index(n)]
            return f.left if side == "left" else f.right
        if src is None:
            return None
        import cv2

        from ride_vo.datasets.images import read_image

        img, err = read_image(src, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(err)
        return img


def parse_range(text: str | None, numbers: list[int]) -> list[int]:
    """``"101-191"`` / ``"1,5,9"`` / None (all) -> the frame numbers present, in order."""
    if not text:
        return list(numbers)
    want: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            want.update(range(int(a), int(b) + 1))
        elif part:
            want.add(int(part))
    out = [n for n in numbers if n in want]
    if not out:
        raise InputError(f"--frames {text}: no such frames (have {numbers[0]}..{numbers[-1]})")
    return out


def open_eval_sequence(path: str | Path, gt_path: str | Path | None = None) -> EvalSequence:
    """Open a sequence folder for evaluation (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such sequence folder")
    seq = _stereo_folder(path)
    if seq is None:
        seq = _project_reader(path)
    if gt_path is not None:
        seq.poses = _poses_from_file(Path(gt_path), seq)
    return seq


def _stereo_folder(path: Path) -> EvalSequence | None:
    from ride_vo.datasets.calibration import find_calibration, read_calibration
    from ride_vo.datasets.images import frame_number, list_images

    if not (path / "left").is_dir():
        return None
    calib_file = find_calibration(path)
    if calib_file is None:
        raise InputError(f"{path}: stereo folder without a calibration file")
    calib = read_calibration(calib_file)
    lefts = list_images(path / "left")
    if not lefts:
        raise InputError(f"{path / 'left'}: no images")
    rights = {p.name: p for p in list_images(path / "right")} if (path / "right").is_dir() else {}
    nums, left, right = [], {}, {}
    for k, p in enumerate(lefts):
        n = frame_number(p)
        n = k + 1 if n is None else n
        nums.append(n)
        left[n] = p
        if p.name in rights:
            right[n] = rights[p.name]
    return EvalSequence(path, nums, calib, {}, left, right)


def _project_reader(path: Path) -> EvalSequence:
    try:
        from ride_vo.datasets import open_sequence
    except ImportError:
        raise InputError(f"{path}: not a stereo folder (left/, right/, calibration)") from None
    seq = open_sequence(str(path))
    nums = list(range(1, len(seq) + 1))
    poses = {}
    for k in range(len(seq)):
        f = seq[k]
        if f.T_wc is not None:
            poses[k + 1] = np.asarray(f.T_wc, np.float64)
    return EvalSequence(path, nums, seq.calibration, poses, _seq=seq)


def _poses_from_file(gt_path: Path, seq: EvalSequence) -> dict[int, np.ndarray]:
    from ride_vo.datasets.ground_truth import read_ground_truth

    gt = read_ground_truth(gt_path)
    if gt.has_frame_rule:
        lookup = {int(n): T for n, T in zip(gt.frame_numbers(), gt.T_wc)}
        poses = {n: lookup[n] for n in seq.numbers if n in lookup}
    else:  # row k <-> k-th frame
        log.warning("%s: no frame rule in the header; rows taken in frame order", gt_path)
        poses = {n: T for n, T in zip(seq.numbers, gt.T_wc)}
    if not poses:
        raise InputError(f"{gt_path}: matches none of the frames of {seq.path}")
    return poses
