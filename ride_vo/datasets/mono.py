"""Monocular sequences: a video file or a folder of images. No depth, no metric scale.

Sources: a video file (``.mp4`` ``.avi`` ``.mov`` ``.mkv`` ...; frames via
:class:`~ride_vo.datasets.video.VideoFrames`) or a folder whose image files, in natural
order (``frame_2`` before ``frame_10``), are the frames.

Calibration, first that applies:

1. ``calibration=`` file (any format of :mod:`ride_vo.datasets.calibration`; from a stereo
   file only the left camera, ``M1``/``D1``, is used);
2. ``focal_px=``: ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` with the principal point at
   the image centre ``cx = (w - 1) / 2``, ``cy = (h - 1) / 2`` (pixel-centre convention),
   no distortion;
3. a calibration file next to the data: in the image folder, or for a video
   ``<video stem>.yaml|.json`` then the video's folder (names as
   :data:`~ride_vo.datasets.calibration.CALIBRATION_NAMES`).

None of them -> ``InputError``. The image size comes from the frames and is checked
against the calibration like the stereo readers.

Timestamps (s): a folder's ``times.txt`` (one per frame), else ``index / fps`` with
``fps`` = the option, else the video's own rate, else 25. Optional ground truth:
``groundtruth.txt`` in the folder or the ``ground_truth=`` TUM file
(:mod:`ride_vo.datasets.ground_truth`). Frames have ``right = None`` and
``depth_mm = None``; unreadable frames follow :class:`~ride_vo.datasets.base.Frame`'s rule.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ride_vo.datasets.base import Frame, Sequence, StereoCalibration
from ride_vo.datasets.calibration import check_image_size, find_calibration, read_calibration
from ride_vo.datasets.ground_truth import poses_for_frames, read_ground_truth
from ride_vo.datasets.images import (
    VIDEO_EXTS,
    frame_number,
    image_size_of,
    list_images,
    read_image,
)
from ride_vo.datasets.stereo_folder import DEFAULT_FPS, first_readable, read_times
from ride_vo.datasets.video import VideoFrames
from ride_vo.errors import InputError


def focal_calibration(focal_px: float, image_size: tuple[int, int]) -> StereoCalibration:
    """Monocular pinhole calibration from a focal length, principal point at the centre."""
    f = float(focal_px)
    if not f > 0:
        raise InputError(f"focal_px must be positive, got {focal_px}")
    w, h = image_size
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(K_left=K, D_left=np.zeros(5), image_size=(int(w), int(h)))


class MonoSequence(Sequence):
    """A monocular video or image folder (module docstring)."""

    def __init__(
        self,
        path: str | Path,
        *,
        calibration: str | Path | None = None,
        focal_px: float | None = None,
        ground_truth: str | Path | None = None,
        fps: float | None = None,
    ) -> None:
        super().__init__()
        p = Path(path)
        self.path = str(path)
        self.name = p.resolve().stem if p.is_file() else p.resolve().name
        self.video: VideoFrames | None = None
        self.files: list[Path] = []
        if p.is_file():
            if p.suffix.lower() not in VIDEO_EXTS:
                raise InputError(f"{p}: not a video file ({', '.join(VIDEO_EXTS)})")
            self.video = VideoFrames(p)
            n = len(self.video)
            size = self.video.size
            img0, why = self.video.read(0)
            if img0 is not None:
                size = image_size_of(img0)
            near = [p.with_suffix(s) for s in (".yaml", ".yml", ".json")]
            found = next((c for c in near if c.is_file()), None) or find_calibration(p.parent)
            folder = p.parent
        elif p.is_dir():
            self.files = list_images(p)
            if not self.files:
                raise InputError(f"{p}: no image files for a monocular sequence")
            n = len(self.files)
            try:
                _, img0 = first_readable(self.files)
            except InputError as exc:
                raise InputError(f"{p}: {exc}") from None
            size = image_size_of(img0)
            found = find_calibration(p)
            folder = p
        else:
            raise InputError(f"{p}: no such file or folder")

        if calibration is not None:
            calib_path: Path | None = Path(calibration)
            calib = read_calibration(calib_path)
        elif focal_px is not None:
            calib_path = None
            calib = focal_calibration(focal_px, size)
        elif found is not None:
            calib_path = found
            calib = read_calibration(found)
        else:
            raise InputError(
                f"{p}: monocular sequence needs a calibration file (calibration=, or "
                f"endoscope_calibration.yaml / calibration.json beside it) or focal_px"
            )
        mono = StereoCalibration(
            K_left=calib.K_left, D_left=calib.D_left, image_size=tuple(calib.image_size)
        )
        self.calibration = check_image_size(mono, size, p, calib_path)
        self.calibration_path = calib_path

        # timestamps
        times = folder / "times.txt"
        if self.video is None and times.is_file():
            self.timestamps = read_times(times, n)
        else:
            rate = fps if fps is not None else (self.video.fps if self.video else None)
            rate = DEFAULT_FPS if rate is None else float(rate)
            if not rate > 0:
                raise InputError(f"fps must be positive, got {fps}")
            self.timestamps = np.arange(n, dtype=np.float64) / rate
        if self.files and all(frame_number(f) is not None for f in self.files):
            self.frame_numbers = [int(frame_number(f)) for f in self.files]  # type: ignore[arg-type]
        else:
            self.frame_numbers = list(range(n))
        gt_path = Path(ground_truth) if ground_truth is not None else folder / "groundtruth.txt"
        self.poses = {}
        # a named file must read (read_ground_truth says why not: missing, a folder, ...)
        if ground_truth is not None or (gt_path.is_file() and self.video is None):
            gt = read_ground_truth(gt_path)
            self.poses = poses_for_frames(gt, self.frame_numbers, self.timestamps)
        self._n = n

    def __len__(self) -> int:
        return self._n

    def _load(self, i: int) -> Frame:
        t = float(self.timestamps[i])
        if self.video is not None:
            img, why = self.video.read(i)
            src = f"{self.video.path}#{i}"
        else:
            img, why = read_image(self.files[i])
            src = str(self.files[i])
        if img is None:
            return self._bad_frame(i, t, why or "unreadable")
        size = tuple(self.calibration.image_size)
        if image_size_of(img) != size:
            w, h = image_size_of(img)
            return self._bad_frame(
                i, t, f"{src}: image is {w}x{h}, calibration {size[0]}x{size[1]}"
            )
        pose = self.poses.get(i)
        return Frame(
            index=i,
            timestamp=t,
            left=img,
            T_wc=None if pose is None else pose.copy(),
            meta={"source": src},
        )
