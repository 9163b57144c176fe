"""Stereo-folder sequences: ``left/`` + ``right/`` image files and a calibration file.

Layout (``ROOT/``)::

    left/*.png|jpg|...      left images, natural sort order (frame_2 before frame_10)
    right/*.png|jpg|...     right images, same count, paired by order
    endoscope_calibration.yaml | calibration.yaml | calibration.json   (first found)
    times.txt               optional: one timestamp (s) per frame, '#' comments ignored
    fps.txt                 optional: frame rate (frames per second), one number
    groundtruth.txt         optional: TUM, metres, LEFT camera-to-world (quaternion xyzw)
    depth/<left stem>.tiff  optional: float32 z-depth (mm) of the raw left camera
    depth/<left stem>.png   optional: 16-bit z-depth; mm = value * scale, with scale (mm
                            per unit) read from depth/scale.txt, default 0.01 mm/unit;
                            0 = unknown
    depth/<left stem>.npy   optional: float z-depth (mm)

Calibration keys and layouts: :mod:`ride_vo.datasets.calibration` (``calibration=``
overrides the file). Its image size (or, without one, the principal-point check) must
agree with the size of most of the first five readable left images (a frame of another
size is skipped, the first one included).

Timestamps (s), first that applies: ``times.txt``; ``index / fps`` for an explicit
``fps``; when the ground-truth file's header states ``timestamp = (frame_index-K)*S s``,
``(frame_number - K) * S`` so that frame and ground-truth clocks agree; ``index / rate``
with the rate stated in the folder (``fps.txt``, or ``EXTRACTION_INFO.txt``'s
``Extraction rate: N fps``: scared_d9_640 says 5 fps, so its frame ``frame_0000n.jpg``
is at ``(n - 1) * 0.2`` s, the pseudo-ground-truth's clock); else ``index / 25``.

Ground truth: ``groundtruth.txt`` or the ``ground_truth=`` file (unit and association
rules: :mod:`ride_vo.datasets.ground_truth`), e.g. ``scared_d9_640``'s
``pseudo_gt_frames_001-100_tum_mm.txt`` (mm, frames 1-100 by frame number).
``ground_truth()`` returns the frame timestamps and ``T_wc`` (mm) of the frames that have
a pose.

Depth in a Frame is float32 mm with NaN for unknown. Bad frames: an unreadable or
truncated image, or one whose size differs from the calibration, gives a Frame with
``left = right = None`` and ``meta["error"]`` (see :class:`~ride_vo.datasets.base.Frame`);
it is recorded in ``seq.skipped`` and warned about, not fatal. Unequal left/right counts,
no readable image at all, or no/invalid calibration are ``InputError``.
``seq.load(i, defer_right=True)`` (the tracker's intake) checks the right image without
decoding it (readable, not empty, not truncated, JPEG/PNG header size) and leaves the
decode, with the decode and size checks, to ``Frame.right_pending``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ride_vo.datasets.base import Frame, Sequence, StereoCalibration
from ride_vo.datasets.calibration import check_image_size, find_calibration, read_calibration
from ride_vo.datasets.ground_truth import (
    associate_by_frame_number,
    associate_by_timestamp,
    read_ground_truth,
)
from ride_vo.datasets.images import (
    frame_number,
    image_size_of,
    list_images,
    read_image,
    read_or_defer,
    size_problem,
)
from ride_vo.errors import InputError, read_text

log = logging.getLogger(__name__)

DEFAULT_FPS = 25.0
DEFAULT_PNG_DEPTH_SCALE_MM = 0.01


def is_stereo_folder(path: Path) -> bool:
    return path.is_dir() and (path / "left").is_dir() and (path / "right").is_dir()


def read_times(path: Path, n: int) -> np.ndarray:
    """``times.txt``: one float (s) per line for each of ``n`` frames."""
    vals = []
    for lineno, line in enumerate(read_text(path, "times file").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            vals.append(float(line.split()[0]))
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a timestamp: {line!r}") from None
        if not np.isfinite(vals[-1]):
            raise InputError(f"{path}:{lineno}: not a finite timestamp: {line!r}")
    if len(vals) != n:
        raise InputError(f"{path}: {len(vals)} timestamps for {n} frames")
    t = np.array(vals, np.float64)
    if n > 1 and np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: timestamps are not strictly increasing")
    return t


_rate = re.compile(r"(?:extraction\s+)?rate\s*[:=]\s*([0-9]*\.?[0-9]+)\s*fps", re.IGNORECASE)


def read_folder_fps(root: Path) -> float | None:
    """A frame rate stated in the folder: ``fps.txt`` (one number), else an
    ``EXTRACTION_INFO.txt`` line ``Extraction rate: N fps`` (as scared_d9_640). None if none."""
    p = root / "fps.txt"
    if p.is_file():
        try:
            fps = float(p.read_text().split("#")[0].split()[0])
        except (ValueError, IndexError):  # UnicodeDecodeError is a ValueError
            raise InputError(f"{p}: not a frame rate (one number, frames per second)") from None
        if not (np.isfinite(fps) and fps > 0):
            raise InputError(f"{p}: frame rate {fps!r} must be a positive number")
        return fps
    p = root / "EXTRACTION_INFO.txt"
    if p.is_file():
        m = _rate.search(p.read_text(errors="replace"))
        if m:
            return float(m.group(1))
    return None


def first_readable(files: list[Path]) -> tuple[int, np.ndarray]:
    """Index and image of the first readable file (InputError if none)."""
    reasons = []
    for k, f in enumerate(files):
        img, reason = read_image(f)
        if img is not None:
            return k, img
        reasons.append(reason)
    raise InputError(f"no readable image: {reasons[0] if reasons else 'no files'}")


def typical_size(files: list[Path], look: int = 5) -> tuple[int, int]:
    """(width, height) of most of the first ``look`` readable images (the first one's on a
    tie): one odd first frame then reads as an odd frame, skipped like any later one,
    instead of setting the size that every other frame fails (InputError if none reads)."""
    k, img = first_readable(files)
    sizes = [image_size_of(img)]
    for f in files[k + 1 :]:
        if len(sizes) == look:
            break
        other, _ = read_image(f)
        if other is not None:
            sizes.append(image_size_of(other))
    return max(sizes, key=sizes.count)  # max keeps the first of equal counts


class StereoFolderSequence(Sequence):
    """A stereo folder (module docstring). ``seq[i]`` gives raw, unrectified images."""

    def __init__(
        self,
        path: str | Path,
        *,
        calibration: str | Path | None = None,
        ground_truth: str | Path | None = None,
        fps: float | None = None,
    ) -> None:
        super().__init__()
        self.path = str(path)
        root = Path(path)
        self.root = root
        self.name = root.resolve().name
        if not is_stereo_folder(root):
            raise InputError(f"{root}: not a stereo folder (needs left/ and right/)")
        self.left_files = list_images(root / "left")
        self.right_files = list_images(root / "right")
        if not self.left_files:
            raise InputError(f"{root / 'left'}: no image files")
        if len(self.left_files) != len(self.right_files):
            raise InputError(
                f"{root}: left/ has {len(self.left_files)} images but right/ has "
                f"{len(self.right_files)}"
            )
        n = len(self.left_files)
        self._warn_unpaired_names()
        # calibration, checked against the size of most of the first readable left images
        calib_path = Path(calibration) if calibration is not None else find_calibration(root)
        if calib_path is None:
            raise InputError(
                f"{root}: no calibration file (expected endoscope_calibration.yaml, "
                "calibration.yaml or calibration.json)"
            )
        try:
            size = typical_size(self.left_files)
        except InputError as exc:
            raise InputError(f"{root / 'left'}: {exc}") from None
        calib = read_calibration(calib_path)
        if not calib.is_stereo:
            raise InputError(
                f"calibration {calib_path}: no right camera (M2, R, T) for a stereo folder"
            )
        self.calibration: StereoCalibration = check_image_size(
            calib, size, root / "left", calib_path
        )
        self.calibration_path = calib_path
        self.frame_numbers = self._frame_numbers()
        # ground truth and timestamps
        gt_path = Path(ground_truth) if ground_truth is not None else root / "groundtruth.txt"
        # a named file must read (read_ground_truth says why not: missing, a folder, ...);
        # the folder's own groundtruth.txt is optional
        self.gt = (
            read_ground_truth(gt_path) if ground_truth is not None or gt_path.is_file() else None
        )
        times_path = root / "times.txt"
        if times_path.is_file():
            self.timestamps = read_times(times_path, n)
            self.timestamp_source = str(times_path)
        elif fps is None and self.gt is not None and self.gt.has_frame_rule:
            k, s = self.gt.frame_offset, self.gt.frame_step_s
            self.timestamps = (np.array(self.frame_numbers, np.float64) - k) * s
            self.timestamp_source = f"{gt_path} header: (frame_number-{k})*{s} s"
        else:
            folder_fps = read_folder_fps(root) if fps is None else None
            f = float(fps) if fps is not None else (folder_fps or DEFAULT_FPS)
            if not f > 0:
                raise InputError(f"fps must be positive, got {fps}")
            self.timestamps = np.arange(n, dtype=np.float64) / f
            self.timestamp_source = f"index / {f:g} fps" + (
                " (from the folder)" if folder_fps else ""
            )
        self.fps = (
            round(float(1.0 / np.median(np.diff(self.timestamps))), 6) if n > 1 else DEFAULT_FPS
        )
        self.poses = {}
        if self.gt is not None:
            if self.gt.has_frame_rule:
                self.poses = associate_by_frame_number(self.gt, self.frame_numbers)
            else:
                self.poses = associate_by_timestamp(self.gt, self.timestamps)
            log.info(
                "%s: ground truth %s for %d of %d frames", self.name, gt_path, len(self.poses), n
            )
        self.depth_dir = root / "depth"
        self._png_depth_scale: float | None = None

    def _frame_numbers(self) -> list[int]:
        nums = [frame_number(f) for f in self.left_files]
        if all(v is not None for v in nums) and len(set(nums)) == len(nums):
            return [int(v) for v in nums]  # type: ignore[arg-type]
        return list(range(len(self.left_files)))

    def __len__(self) -> int:
        return len(self.left_files)

    def _depth(self, i: int) -> np.ndarray | None:
        if not self.depth_dir.is_dir():
            return None
        stem = self.left_files[i].stem
        for ext in (".tiff", ".tif", ".npy", ".png"):
            p = self.depth_dir / f"{stem}{ext}"
            if p.is_file():
                return read_depth_file(p, self._png_scale() if ext == ".png" else 1.0)
        return None

    def _warn_unpaired_names(self) -> None:
        """Left and right images pair by order; say so when their frame numbers disagree
        (a renamed or missing file shifts every pair after it)."""
        rel = [
            a - b if a is not None and b is not None else (a is None, b is None)
            for a, b in zip(map(frame_number, self.left_files), map(frame_number, self.right_files))
        ]
        i = next((i for i, r in enumerate(rel) if r != rel[0]), None)
        if i is not None:
            log.warning(
                "%s: left and right images pair by order, but their frame numbers disagree "
                "from pair %d on (%s with %s): check for a renamed or missing file",
                self.root, i, self.left_files[i].name, self.right_files[i].name,
            )  # fmt: skip

    def _png_scale(self) -> float:
        if self._png_depth_scale is None:
            sp = self.depth_dir / "scale.txt"
            if sp.is_file():
                try:
                    self._png_depth_scale = float(sp.read_text().split("#")[0].split()[0])
                except (ValueError, IndexError):
                    raise InputError(f"{sp}: not a number (mm per PNG unit)") from None
            else:
                self._png_depth_scale = DEFAULT_PNG_DEPTH_SCALE_MM
        return self._png_depth_scale

    def _load(self, i: int) -> Frame:
        return self._read(i, defer_right=False)

    def _load_deferred(self, i: int) -> Frame:
        return self._read(i, defer_right=True)

    def _read(self, i: int, defer_right: bool) -> Frame:
        """Frame ``i``; with ``defer_right`` the right image is checked up to its header
        (readable, not empty or truncated, header size) and left to ``Frame.right_pending``
        (:func:`~ride_vo.datasets.images.read_or_defer`)."""
        t = float(self.timestamps[i])
        size = tuple(self.calibration.image_size)
        left, why = read_image(self.left_files[i])
        if left is None:
            return self._bad_frame(i, t, why or "unreadable")
        pending = None
        if defer_right:
            right, pending, why = read_or_defer(self.right_files[i], size)
        else:
            right, why = read_image(self.right_files[i])
        if right is None and pending is None:
            return self._bad_frame(i, t, why or "unreadable")
        for img, f in ((left, self.left_files[i]), (right, self.right_files[i])):
            problem = None if img is None else size_problem(f, image_size_of(img), size)
            if problem:
                return self._bad_frame(i, t, problem)
        try:
            depth = self._depth(i)
        except InputError as exc:
            log.warning("%s: frame %d: depth ignored: %s", self.name, i, exc)
            depth = None
        if depth is not None and image_size_of(depth) != size:
            log.warning(
                "%s: frame %d: depth map size differs from the images; ignored", self.name, i
            )
            depth = None
        pose = self.poses.get(i)
        return Frame(
            index=i,
            timestamp=t,
            left=left,
            right=right,
            depth_mm=depth,
            T_wc=None if pose is None else pose.copy(),
            meta={"left_path": str(self.left_files[i]), "frame_number": self.frame_numbers[i]},
            right_pending=pending,
        )


def read_depth_file(path: Path, png_scale_mm: float = DEFAULT_PNG_DEPTH_SCALE_MM) -> np.ndarray:
    """A z-depth file -> float32 HxW mm, NaN unknown. ``.tif[f]`` (1 channel, or 3-channel
    XYZ: Z is used) and ``.npy`` are mm; 16-bit ``.png`` is ``value * png_scale_mm``."""
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            import tifffile

            d = np.asarray(tifffile.imread(str(path)))
        elif suffix == ".npy":
            d = np.load(path, allow_pickle=False)
        elif suffix == ".png":
            import cv2

            d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if d is None:
                raise InputError(f"{path}: not a decodable PNG")
            if d.dtype != np.uint16:
                raise InputError(f"{path}: depth PNG must be 16-bit, found {d.dtype}")
            d = d.astype(np.float32) * np.float32(png_scale_mm)
        else:
            raise InputError(f"{path}: unknown depth format")
    except InputError:
        raise
    except Exception as exc:  # tifffile / numpy raise many types on corrupt files
        raise InputError(f"{path}: cannot read depth ({type(exc).__name__}: {exc})") from None
    return depth_from_array(d, path)


def depth_from_array(d: np.ndarray, path: Path | str = "<array>") -> np.ndarray:
    """HxW depth or HxWx3 XYZ (Z taken) -> float32 HxW mm with NaN for <= 0 / non-finite."""
    d = np.asarray(d)
    if d.ndim == 3 and d.shape[2] >= 3:
        d = d[..., 2]
    elif d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"{path}: depth must be HxW or HxWx3, found shape {d.shape}")
    d = d.astype(np.float32, copy=True)
    d[~(d > 0) | ~np.isfinite(d)] = np.nan
    return d
