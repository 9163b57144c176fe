"""Test images for the extractor tests (not a test module): Gaussian blobs on grey, and the
pixel map of np.rot90."""

from __future__ import annotations

import numpy as np


def blob_image(w: int = 160, h: int = 128, n: int = 80, seed: int = 0) -> np.ndarray:
    """Random Gaussian blobs, bright and dark, of 1.5-6 px sigma on a grey background."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 90.0, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        s, a = rng.uniform(1.5, 6.0), rng.uniform(-120, 120)
        img += a * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * s * s))
    return np.clip(img, 0, 255).astype(np.uint8)


def rot90_ccw(points: np.ndarray, width: int) -> np.ndarray:
    """Pixel (x, y) of an image of this width -> its pixel in np.rot90(image) (90 deg
    counter-clockwise as displayed): (y, width - 1 - x)."""
    return np.stack([points[:, 1], width - 1 - points[:, 0]], axis=1)
