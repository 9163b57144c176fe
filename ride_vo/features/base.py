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
