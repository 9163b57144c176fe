"""Classical baselines (OpenCV SIFT, ORB, AKAZE) under the same interface as RIDE.

``extractor(image) -> Features`` for a uint8 grayscale (H, W) or BGR (H, W, 3) image.

- keypoints: (x, y) float32 in the pixels of the image that was passed in, OpenCV's
  convention (integer coordinates are pixel centres), also when ``input_size`` resizes.
- scores: OpenCV's ``KeyPoint.response`` (method-specific scale, larger is stronger).
- descriptors: SIFT float32 L2-normalised (128-d; ``rootsift=True`` gives RootSIFT, also
  unit L2 norm); ORB uint8 (32 bytes = 256 bits), AKAZE uint8 (61 bytes = 486 bits):
  packed binary strings, compared by Hamming distance.
- orientations: degrees in [0, 360), COUNTER-CLOCKWISE as displayed (image y axis down),
  the same convention as RIDE (ride_vo.features.ride): rotating the image content by a
  degrees counter-clockwise on screen raises the orientation of the corresponding keypoint
  by a (mod 360). This is 360 - OpenCV's ``KeyPoint.angle`` (OpenCV measures from +x
  towards +y, i.e. clockwise as displayed). NaN where the method gives none.

Optional post-selection common to all three (applied after detection, in the given image's
pixels): ``border_margin`` (drop keypoints closer than this to the border, px),
``score_threshold`` (keep responses above it), ``nms_radius`` (greedy non-maximum
suppression: keep the strongest keypoint within this radius, px), then the
``max_keypoints`` strongest (``None`` or <= 0: all), sorted by decreasing score.
``threads``: OpenCV's threads while extracting (None: OpenCV's current setting; 0 is
refused, as by the learned extractors: it would turn OpenCV's threading off, while it
means "the default" to onnxruntime). An option of the wrong type is an InputError naming it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from ride_vo.errors import InputError
from ride_vo.features.base import (
    Features,
    option_input_size,
    option_int,
    option_number,
    option_threads,
    to_gray_uint8,
)

DEFAULT_MAX_KEYPOINTS = 10000
MIN_SIDE = 8  # images with a shorter side give no features


def target_size(w: int, h: int, input_size: int | tuple[int, int] | None) -> tuple[int, int]:
    """(w', h') to extract at: unchanged for None, longest side = ``input_size`` for an int
    (aspect kept), exactly (w', h') for a pair."""
    if input_size is None:
        return w, h
    if isinstance(input_size, (tuple, list)):
        if len(input_size) != 2 or min(input_size) < 1:
            raise InputError(f"input_size: expected (width, height) > 0, got {input_size}")
        return int(input_size[0]), int(input_size[1])
    if input_size < 1:
        raise InputError(f"input_size: must be a positive number of pixels, got {input_size}")
    s = input_size / max(h, w)
    return max(1, round(w * s)), max(1, round(h * s))


def resize_longest(
    gray: np.ndarray, input_size: int | tuple[int, int] | None
) -> tuple[np.ndarray, float, float]:
    """Resize to :func:`target_size` (None: unchanged).

    Returns the resized image and the per-axis factors (sx, sy) = original / resized size,
    so that a pixel-centre coordinate maps back as x = (x' + 0.5) * sx - 0.5.
    """
    h, w = gray.shape
    if h == 0 or w == 0:
        return gray, 1.0, 1.0
    nw, nh = target_size(w, h, input_size)
    if (nw, nh) == (w, h):
        return gray, 1.0, 1.0
    interp = cv2.INTER_AREA if nw * nh < w * h else cv2.INTER_LINEAR
    return cv2.resize(gray, (nw, nh), interpolation=interp), w / nw, h / nh


def radius_nms(keypoints: np.ndarray, scores: np.ndarray, radius: float) -> np.ndarray:
    """Indices kept by greedy NMS: strongest first, drop others within ``radius`` px."""
    n = len(keypoints)
    if n == 0 or radius <= 0:
        return np.arange(n)
    from scipy.spatial import cKDTree

    order = np.argsort(-scores, kind="stable")
    tree = cKDTree(keypoints)
    suppressed = np.zeros(n, bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed[tree.query_ball_point(keypoints[i], radius)] = True
    return np.sort(np.asarray(keep, np.int64))


class ClassicalExtractor:
    """An OpenCV detector+descriptor as ``image -> Features`` (see the module docstring)."""

    name: str = ""
    descriptor_dim: int = 0
    binary: bool = False
    # options of the OpenCV create function this class fills itself
    _reserved: tuple[str, ...] = ()

    def __init__(
        self,
        max_keypoints: int | None = DEFAULT_MAX_KEYPOINTS,
        input_size: int | tuple[int, int] | None = None,
        nms_radius: float = 0,
        border_margin: float = 0,
        score_threshold: float | None = None,
        threads: int | None = None,
        **cv_options: Any,
    ) -> None:
        max_keypoints = option_int("max_keypoints", max_keypoints)
        if max_keypoints is not None and max_keypoints <= 0:
            max_keypoints = None  # as RideExtractor: <= 0 means all
        self.max_keypoints = max_keypoints
        self.input_size = option_input_size(input_size)
        self.nms_radius = option_number("nms_radius", nms_radius) or 0.0
        self.border_margin = option_number("border_margin", border_margin) or 0.0
        self.score_threshold = option_number("score_threshold", score_threshold)
        self.threads = option_threads(threads)
        bad = sorted(set(cv_options) & set(self._reserved))
        if bad:
            raise InputError(f"{self.name}: set {bad[0]!r} through the extractor's options")
        try:
            self._cv = self._create(cv_options)
        except (TypeError, cv2.error) as e:  # unknown or bad OpenCV option
            raise InputError(f"{self.name}: bad option in {sorted(cv_options)}: {e}") from None

    def _create(self, cv_options: dict[str, Any]) -> Any:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_keypoints={self.max_keypoints}, "
            f"input_size={self.input_size}, threads={self.threads})"
        )

    def empty(self, image_size: tuple[int, int]) -> Features:
        return Features.empty(self.descriptor_dim, image_size, binary=self.binary)

    def __call__(self, image: np.ndarray) -> Features:
        gray = to_gray_uint8(image)
        h, w = gray.shape
        size = (int(w), int(h))
        if h == 0 or w == 0:
            return self.empty(size)
        small, sx, sy = resize_longest(gray, self.input_size)
        if min(small.shape) < MIN_SIDE:  # OpenCV's pyramids fail on slivers
            return self.empty(size)
        previous = cv2.getNumThreads()
        if self.threads is not None:
            cv2.setNumThreads(self.threads)
        try:
            kps, desc = self._cv.detectAndCompute(small, None)
        finally:
            if self.threads is not None:
                cv2.setNumThreads(previous)
        if desc is None or len(kps) == 0:
            return self.empty(size)
        xy = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        xy[:, 0] = (xy[:, 0] + 0.5) * sx - 0.5
        xy[:, 1] = (xy[:, 1] + 0.5) * sy - 0.5
        scores = np.array([k.response for k in kps], np.float32)
        cv_angle = np.array([k.angle for k in kps], np.float32)
        # OpenCV's angle is clockwise as displayed; -1 means "no orientation"
        angles = np.where(cv_angle < 0, np.nan, (360.0 - cv_angle) % 360.0).astype(np.float32)
        desc = self._descriptors(desc)
        return self._select(Features(xy, scores, desc, angles, size))

    def _descriptors(self, desc: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(desc, dtype=np.uint8)

    def _select(self, f: Features) -> Features:
        w, h = f.image_size
        keep = np.ones(len(f), bool)
        if self.border_margin > 0:
            m = self.border_margin
            x, y = f.keypoints[:, 0], f.keypoints[:, 1]
            keep &= (x >= m) & (y >= m) & (x <= w - 1 - m) & (y <= h - 1 - m)
        if self.score_threshold is not None:
            keep &= f.scores > self.score_threshold
        f = f.subset(np.flatnonzero(keep))
        if self.nms_radius > 0:
            f = f.subset(radius_nms(f.keypoints, f.scores, self.nms_radius))
        order = np.argsort(-f.scores, kind="stable")  # strongest first, as RideExtractor
        return f.subset(order[: self.max_keypoints])


class SIFTExtractor(ClassicalExtractor):
    """OpenCV SIFT; float32 descriptors with unit L2 norm (RootSIFT with ``rootsift=True``).

    OpenCV's ``nfeatures`` is left at 0 (all) and ``max_keypoints`` is applied after the
    border / threshold / NMS selection. ``enable_precise_upscale`` defaults to True here:
    OpenCV's default initial 2x upscale shifts keypoints by about +0.3 px in x and y
    (measured on a Gaussian blob at (211, 137): found at (211.30, 137.30), and at
    (210.95, 136.95) with the precise upscale).
    """

    name = "sift"
    descriptor_dim = 128
    binary = False
    _reserved = ("nfeatures",)

    def __init__(self, *args: Any, rootsift: bool = False, **kwargs: Any) -> None:
        self.rootsift = bool(rootsift)
        super().__init__(*args, **kwargs)

    def _create(self, cv_options: dict[str, Any]) -> Any:
        cv_options.setdefault("enable_precise_upscale", True)
        return cv2.SIFT_create(**cv_options)

    def _descriptors(self, desc: np.ndarray) -> np.ndarray:
        d = np.asarray(desc, np.float32)
        if self.rootsift:
            d = np.sqrt(d / np.maximum(np.abs(d).sum(1, keepdims=True), 1e-12))
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.ascontiguousarray(d / np.maximum(n, 1e-12), dtype=np.float32)


class ORBExtractor(ClassicalExtractor):
    """OpenCV ORB (oriented FAST + rotated BRIEF), 256-bit descriptors as 32 uint8.

    OpenCV's ``nfeatures`` is set to ``max_keypoints`` (10000 by default, the bar's
    "ORB, 10k"); other ORB options (``fastThreshold``, ``nlevels``, ...) pass through.
    """

    name = "orb"
    descriptor_dim = 32
    binary = True
    _reserved = ("nfeatures",)

    def _create(self, cv_options: dict[str, Any]) -> Any:
        n = self.max_keypoints if self.max_keypoints is not None else 1_000_000
        return cv2.ORB_create(nfeatures=int(n), **cv_options)


class AKAZEExtractor(ClassicalExtractor):
    """OpenCV AKAZE (``cv2.xfeatures2d.AKAZE_create`` in OpenCV 5 contrib; ``cv2.AKAZE_create``
    in OpenCV 4), MLDB descriptors of 486 bits as 61 uint8."""

    name = "akaze"
    descriptor_dim = 61
    binary = True

    def _create(self, cv_options: dict[str, Any]) -> Any:
        return akaze_factory()(**cv_options)


def akaze_factory() -> Callable[..., Any]:
    """The AKAZE create function of this OpenCV build (contrib in OpenCV 5)."""
    xf = getattr(cv2, "xfeatures2d", None)
    if xf is not None and hasattr(xf, "AKAZE_create"):
        return xf.AKAZE_create
    if hasattr(cv2, "AKAZE_create"):
        return cv2.AKAZE_create
    from ride_vo.errors import NotAvailableError

    raise NotAvailableError(
        "akaze: this OpenCV build has no AKAZE (install opencv-contrib-python-headless)"
    )


CLASSICAL: dict[str, type[ClassicalExtractor]] = {
    "sift": SIFTExtractor,
    "orb": ORBExtractor,
    "akaze": AKAZEExtractor,
}
