"""Sequence readers: stereo folders, SCARED keyframe folders, monocular video/images.

``open_sequence(path)`` picks the format from the path:

1. a folder with ``left/`` and ``right/`` -> stereo folder
   (:mod:`ride_vo.datasets.stereo_folder`);
2. a folder with ``data/rgb.mp4``, ``data/frame_data.tar.gz``, ``data/frame_data/`` or
   ``Left_Image.png`` -> SCARED keyframe folder (:mod:`ride_vo.datasets.scared`);
3. a video file, or a folder of images -> monocular (:mod:`ride_vo.datasets.mono`),
   which needs a calibration file or ``focal_px``.

Anything else is an ``InputError``. Every reader returns a
:class:`~ride_vo.datasets.base.Sequence`: raw frames, ``calibration``, a cached
``rectification``, ``ground_truth()`` and ``skipped``.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ride_vo.datasets.base import Frame, Sequence, StereoCalibration
from ride_vo.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["Frame", "Sequence", "StereoCalibration", "open_sequence", "detect_format"]

FORMATS_EXPECTED = (
    "expected a stereo folder (left/ + right/ + endoscope_calibration.yaml or "
    "calibration.json), a SCARED keyframe folder (data/rgb.mp4, data/frame_data.tar.gz or "
    "Left_Image.png), a monocular video file or a folder of images"
)


def detect_format(path: str | Path) -> str:
    """``"stereo_folder"``, ``"scared"`` or ``"mono"``; ``InputError`` if none fits."""
    from ride_vo.datasets.images import IMAGE_EXTS, VIDEO_EXTS, list_images

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() in VIDEO_EXTS:
            return "mono"
        if p.suffix.lower() in IMAGE_EXTS:
            raise InputError(f"{p}: a single image is not a sequence; {FORMATS_EXPECTED}")
        raise InputError(f"{p} matches no known sequence format: {FORMATS_EXPECTED}")
    if (p / "left").is_dir() and (p / "right").is_dir():
        return "stereo_folder"
    if (p / "left").is_dir() or (p / "right").is_dir():
        have, miss = ("left", "right") if (p / "left").is_dir() else ("right", "left")
        raise InputError(f"{p}: has {have}/ but no {miss}/ folder (stereo folder needs both)")
    d = p / "data"
    if (
        (d / "rgb.mp4").is_file()
        or (d / "frame_data.tar.gz").is_file()
        or (d / "frame_data").is_dir()
        or (p / "Left_Image.png").is_file()
    ):
        return "scared"
    if any(p.glob("frame_data*.json")):  # not images of one camera: say what they are
        raise InputError(
            f"{p}: loose SCARED frame_data files (frame_data*.json beside their images), not "
            "a sequence: open the keyframe folder they come from (its data/rgb.mp4, or "
            "Left_Image.png + Right_Image.png, and data/frame_data/)"
        )
    if list_images(p):
        return "mono"
    keyframes = sorted(q.name for q in p.glob("keyframe_*") if q.is_dir())
    if keyframes:
        raise InputError(
            f"{p} is a SCARED dataset folder: open one keyframe folder, e.g. {p / keyframes[0]}"
        )
    raise InputError(f"{p} matches no known sequence format: {FORMATS_EXPECTED}")


def open_sequence(
    path: str | Path,
    *,
    pose_convention: str | None = None,
    focal_px: float | None = None,
    calibration: str | Path | None = None,
    ground_truth: str | Path | None = None,
    fps: float | None = None,
) -> Sequence:
    """Open a sequence, auto-detecting its format (module docstring).

    ``pose_convention``: SCARED ``camera-pose`` reading (``"T_cw"``/``"T_wc"``, default
    :data:`ride_vo.datasets.conventions.SCARED_POSE_CONVENTION`). ``focal_px``: focal
    length (px) for a monocular sequence without a calibration file. ``calibration``:
    a calibration file overriding the one found in the folder. ``ground_truth``: a TUM
    file overriding ``groundtruth.txt``. ``fps``: frame rate for timestamps when the
    sequence has none of its own. ``focal_px`` / ``pose_convention`` given for a format
    that does not use them are ignored with a warning.
    """
    fmt = detect_format(path)
    if focal_px is not None and fmt != "mono":
        log.warning(
            "focal_px=%s ignored: %s is a %s sequence with its own calibration", focal_px, path, fmt
        )
    if pose_convention is not None and fmt != "scared":
        log.warning(
            "pose_convention=%s ignored: %s is not a SCARED keyframe folder", pose_convention, path
        )
    if fmt == "stereo_folder":
        from ride_vo.datasets.stereo_folder import StereoFolderSequence

        return StereoFolderSequence(
            path, calibration=calibration, ground_truth=ground_truth, fps=fps
        )
    if fmt == "scared":
        from ride_vo.datasets.scared import ScaredKeyframeSequence

        return ScaredKeyframeSequence(
            path,
            pose_convention=pose_convention,
            calibration=calibration,
            ground_truth=ground_truth,
            fps=fps,
        )
    from ride_vo.datasets.mono import MonoSequence

    return MonoSequence(
        path, calibration=calibration, focal_px=focal_px, ground_truth=ground_truth, fps=fps
    )
