"""The tissue surface: a height field ``z = h(u, v, t)`` in the tissue frame (mm).

The tissue frame has z pointing into the tissue (away from the endoscope), so the camera
sits at negative z and looks along +z. A material point of the tissue is named by its
coordinates ``(u, v)`` (mm); at time t it lies at ``(u, v, h0(u, v) + b(t) * g(u, v))``:
the breathing deformation moves tissue along z only, so ``(u, v)`` is a fixed label of
the point for the whole sequence and its 3D trajectory is known exactly.

The surface between grid nodes is the bilinear interpolant of the node heights; that
continuous surface *is* the ground truth: ray casting, depth and ``surface_point`` all use
it, evaluated in float64, so geometry is exact up to round-off.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ride_vo.synth.noise import fractal_field, smooth_field


@dataclass
class HeightGrid:
    """Node heights (mm) of the bilinear surface at one instant, with shading gradients."""

    h: np.ndarray  # (n, n) float64, node (j, i) at u = -half + i*step, v = -half + j*step
    h32: np.ndarray  # float32 copy for fast approximate sampling (cv2.remap)
    gx32: np.ndarray  # smooth dh/du (float32), for shading normals only
    gy32: np.ndarray  # smooth dh/dv (float32)
    zmin: float
    zmax: float


class Surface:
    """A random tissue height field with folds at several scales and optional breathing.

    ``half`` (mm): the grid covers ``[-half, half]^2``; ``step`` (mm): node spacing.
    Outside the grid the height is continued as a constant (clamped coordinates).
    """

    def __init__(self, rng: np.random.Generator, half: float = 160.0, step: float = 0.25):
        self.half = float(half)
        self.step = float(step)
        n = int(round(2 * half / step)) + 1
        self.n = n
        self.h0 = _tissue_heights(rng, n, step).astype(np.float64)
        # breathing displacement pattern in [0.35, 1] (mm per unit of b(t)): smooth swells
        g = smooth_field(rng, (n, n), 60.0 / step)
        g = 0.35 + 0.65 * (g - g.min()) / (g.max() - g.min() + 1e-12)
        self.g = g.astype(np.float64)
        gx0, gy0 = _gradients(self.h0, step)
        gxg, gyg = _gradients(self.g, step)
        self._grad0 = (gx0, gy0)
        self._gradg = (gxg, gyg)
        # cavity in [0, 1]: how deep in a crease a point lies (shading only: creases catch
        # less light and look darker, like ambient occlusion)
        hs = cv2.GaussianBlur(self.h0.astype(np.float32), (0, 0), 1.2 / step)
        lap = cv2.Laplacian(hs, cv2.CV_32F) / np.float32(step * step)
        self.cavity = np.clip(-0.9 * lap, 0, 1).astype(np.float32)

    # ---- grids ---------------------------------------------------------------------------
    def grid(self, b: float = 0.0) -> HeightGrid:
        """The height grid with breathing amplitude ``b`` (mm at g = 1) applied."""
        h = self.h0 + b * self.g if b else self.h0
        gx = self._grad0[0] + b * self._gradg[0] if b else self._grad0[0]
        gy = self._grad0[1] + b * self._gradg[1] if b else self._grad0[1]
        return HeightGrid(
            h=h,
            h32=h.astype(np.float32),
            gx32=gx.astype(np.float32),
            gy32=gy.astype(np.float32),
            zmin=float(h.min()),
            zmax=float(h.max()),
        )

    def to_grid_coords(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tissue (u, v) in mm -> fractional grid (column, row) coordinates."""
        return (u + self.half) / self.step, (v + self.half) / self.step

    def height_exact(
        self, grid: HeightGrid, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear height and its exact partial derivatives at (u, v) (float64, mm)."""
        n = self.n
        fx, fy = self.to_grid_coords(np.asarray(u, np.float64), np.asarray(v, np.float64))
        inside_x = (fx >= 0) & (fx <= n - 1)
        inside_y = (fy >= 0) & (fy <= n - 1)
        fx = np.clip(fx, 0, n - 1)
        fy = np.clip(fy, 0, n - 1)
        i0 = np.minimum(fx.astype(np.int64), n - 2)
        j0 = np.minimum(fy.astype(np.int64), n - 2)
        tx = fx - i0
        ty = fy - j0
        flat = grid.h.ravel()
        k = j0 * n + i0
        h00 = flat[k]
        h10 = flat[k + 1]
        h01 = flat[k + n]
        h11 = flat[k + n + 1]
        a = h00 + tx * (h10 - h00)
        c = h01 + tx * (h11 - h01)
        h = a + ty * (c - a)
        dhx = ((1 - ty) * (h10 - h00) + ty * (h11 - h01)) / self.step
        dhy = (c - a) / self.step
        return h, np.where(inside_x, dhx, 0.0), np.where(inside_y, dhy, 0.0)

    def height_fast(self, grid: HeightGrid, mapx: np.ndarray, mapy: np.ndarray) -> np.ndarray:
        """Approximate height at grid coordinates (float32 maps shaped like an image)."""
        return _remap(grid.h32, mapx, mapy)


def _remap(img: np.ndarray, mapx: np.ndarray, mapy: np.ndarray) -> np.ndarray:
    return cv2.remap(
        img,
        mapx.astype(np.float32, copy=False),
        mapy.astype(np.float32, copy=False),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def _gradients(h: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    gy, gx = np.gradient(h, step)
    return gx, gy


def _pillows(
    rng: np.random.Generator, n: int, step: float, spacing: float, crease: float, elong: float
) -> np.ndarray:
    """Bulging lobes separated by creases: -A_cell * tanh(distance to cell border / crease).

    Cells are those of random seeds (``spacing`` mm apart on average) in a domain-warped,
    anisotropically stretched plane (``elong`` > 1 gives elongated, bowel-like lobes).
    Returns values <= 0 (towards the camera), about -1 in the middle of a lobe.
    """
    size = (n - 1) * step
    nseeds = max(4, int((size / spacing) ** 2 * 1.3))
    seeds = rng.uniform(-0.1 * size, 1.1 * size, (nseeds, 2))
    amp = rng.uniform(0.55, 1.25, nseeds)
    ang = rng.uniform(0, np.pi)
    ca, sa = np.cos(ang), np.sin(ang)
    coords = np.arange(n, dtype=np.float32) * step
    X, Y = np.meshgrid(coords, coords)
    warp = spacing * 0.35
    X = X + warp * smooth_field(rng, (n, n), 1.2 * spacing / step)
    Y = Y + warp * smooth_field(rng, (n, n), 1.2 * spacing / step)

    def stretch(x, y):
        a = x * ca + y * sa
        b = -x * sa + y * ca
        return np.stack([a / elong, b], axis=-1)

    tree = cKDTree(stretch(seeds[:, 0], seeds[:, 1]))
    pts = stretch(X.ravel(), Y.ravel())
    d, idx = tree.query(pts, k=2, workers=1)
    edge = 0.5 * (d[:, 1] - d[:, 0])
    out = -amp[idx[:, 0]] * np.tanh(edge / crease)
    return out.reshape(n, n).astype(np.float32)


def _tissue_heights(rng: np.random.Generator, n: int, step: float) -> np.ndarray:
    """Heights (mm) of a random tissue surface, float32, about -14..+10 mm."""
    big = _pillows(
        rng, n, step, spacing=rng.uniform(26, 36), crease=4.5, elong=rng.uniform(1.3, 2.0)
    )
    small = _pillows(rng, n, step, spacing=rng.uniform(7, 10), crease=1.6, elong=1.2)
    h = rng.uniform(12.0, 16.0) * big + rng.uniform(0.6, 1.2) * small
    h = cv2.GaussianBlur(h, (0, 0), 0.9 / step)  # round the creases
    # gentle global curvature and slope, and fine bumps (fractions of a mm)
    h += 4.0 * smooth_field(rng, (n, n), 90.0 / step)
    h += fractal_field(rng, (n, n), (3.0 / step, 1.2 / step), (0.18, 0.06))
    return h - float(np.median(h))
