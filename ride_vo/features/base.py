"""The result type shared by every extractor (RIDE, SiLK, SIFT, ORB, AKAZE), and the image
check they all make (:func:`to_gray_uint8`)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ride_vo.errors import InputError


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """A contiguous uint8 (H, W) view/copy of a uint8 gray, (H, W, 1), BGR or BGRA image.

    Every extractor takes its image through this: anything else (float, uint16 or bool
    arrays, lists, paths) is an InputError rather than a guess at its range."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        what = type(image).__name__ if not isinstance(image, np.ndarray) else str(image.dtype)
        hint = ""
        if isinstance(image, np.ndarray) and image.dtype.kind in "iuf":
            hint = " (scale it to 0-255 and convert it with .astype(np.uint8))"
        raise InputError(f"image: expected a uint8 grayscale or BGR array, got {what}{hint}")
    if image.ndim == 3 and (image.shape[2] == 1 or (image.size == 0 and image.shape[2] in (3, 4))):
        image = image[:, :, 0]  # cv2.cvtColor refuses an empty image
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim != 2:
        raise InputError(
            f"image: expected shape (H, W), (H, W, 3) or (H, W, 4), got {tuple(image.shape)}"
        )
    return np.ascontiguousarray(image)


def _is_int(v: object) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def option_int(name: str, value: object, least: int | None = None) -> int | None:
    """An extractor's integer option (None stays None); an InputError naming it otherwise,
    or when it is below ``least``."""
    if value is None:
        return None
    if not _is_int(value):
        raise InputError(f"{name}: expected an integer, got {value!r}")
    if least is not None and value < least:
        raise InputError(f"{name}: must be >= {least} or None, got {value!r}")
    return int(value)


def option_number(name: str, value: object) -> float | None:
    """An extractor's real-valued option (None stays None); an InputError naming it when it
    is not a finite number."""
    if value is None:
        return None
    ok = _is_int(value) or isinstance(value, float | np.floating)
    if not ok or not np.isfinite(value):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def option_input_size(value: object) -> int | tuple[int, int] | None:
    """``input_size``: None (the image's own size), an integer >= 1 (the longest side, px)
    or a pair (width, height) of them; an InputError otherwise."""
    if value is None:
        return None
    if _is_int(value) and value >= 1:
        return int(value)
    if isinstance(value, tuple | list) and len(value) == 2 and all(_is_int(v) for v in value):
        if min(value) >= 1:
            return int(value[0]), int(value[1])
    raise InputError(
        f"input_size: expected a number of pixels >= 1 (the longest side) or (width, height), "
        f"got {value!r}"
    )


def option_threads(value: object) -> int | None:
    """``threads``: None (the library's own default: onnxruntime one per physical core,
    OpenCV its thread pool) or >= 1. 0 is refused rather than passed on, because it means
    "default" to onnxruntime but "no threading" to OpenCV."""
    return option_int("threads", value, least=1)


@dataclass
class Features:
    """Sparse features of one image.

    keypoints: (N, 2) float32, (x, y) in the pixels of the image that was passed in
    (same convention as OpenCV: integer coordinates are pixel centres).
    scores: (N,) float32. descriptors: (N, D) float32 L2-normalised, or uint8 for binary
    descriptors (ORB, AKAZE). orientations: (N,) float32 degrees, NaN where the method has
    none. image_size: (width, height) of the image.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    orientations: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def is_binary(self) -> bool:
        return self.descriptors.dtype == np.uint8

    def subset(self, idx: np.ndarray) -> Features:
        return Features(
            self.keypoints[idx],
            self.scores[idx],
            self.descriptors[idx],
            self.orientations[idx],
            self.image_size,
        )

    @staticmethod
    def empty(dim: int, image_size: tuple[int, int], binary: bool = False) -> Features:
        dtype = np.uint8 if binary else np.float32
        return Features(
            np.zeros((0, 2), np.float32),
            np.zeros((0,), np.float32),
            np.zeros((0, dim), dtype),
            np.zeros((0,), np.float32),
            image_size,
        )
