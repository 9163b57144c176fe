"""Band-limited random fields on regular grids (the building blocks of shape and texture).

All functions are deterministic for a given ``numpy.random.Generator`` state.
"""

from __future__ import annotations

import cv2
import numpy as np


def smooth_field(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """A smooth random field of ``shape`` (rows, cols) with features about ``cell`` samples wide.

    White noise on a coarse lattice (one value per ``cell`` samples), upsampled bicubically:
    zero mean, standard deviation about 1, float32.
    """
    h, w = shape
    ch = max(2, int(np.ceil(h / cell)) + 3)
    cw = max(2, int(np.ceil(w / cell)) + 3)
    coarse = rng.standard_normal((ch, cw)).astype(np.float32)
    up = cv2.resize(coarse, (int(cw * cell), int(ch * cell)), interpolation=cv2.INTER_CUBIC)
    oy = int(rng.integers(0, max(1, up.shape[0] - h)))
    ox = int(rng.integers(0, max(1, up.shape[1] - w)))
    out = up[oy : oy + h, ox : ox + w]
    out = out - out.mean()
    return (out / (out.std() + 1e-12)).astype(np.float32)


def fractal_field(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cells: tuple[float, ...],
    gains: tuple[float, ...],
) -> np.ndarray:
    """Sum of :func:`smooth_field` octaves with the given feature sizes and gains (float32)."""
    out = np.zeros(shape, np.float32)
    for c, g in zip(cells, gains):
        out += g * smooth_field(rng, shape, c)
    return out
