"""The result type shared by every extractor (RIDE, SiLK, SIFT, ORB, AKAZE)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
