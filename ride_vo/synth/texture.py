"""Tissue appearance painted on the material coordinates (u, v) of the surface.

``Texture.albedo`` is an sRGB BGR uint8 image over ``[-half, half]^2`` mm at ``texel`` mm
per pixel: a wet pink-red base with pale and dark patches, branching vessels of several
widths (surface arteries, bluish veins, blurred deep vessels) and fine capillary mottling.
``Texture.bump_gx``/``bump_gy`` are slopes of a micro-relief used only for shading (it is
not part of the geometry, so depth stays exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ride_vo.synth.noise import fractal_field, smooth_field

_AR_KERNEL = 0.9 ** np.arange(40)  # impulse response of the AR(1) curvature filter


@dataclass
class Texture:
    albedo: np.ndarray  # (N, N, 3) uint8 sRGB, BGR
    texel: float  # mm per albedo pixel
    bump_gx: np.ndarray  # (M, M) float32 slope d(bump)/du
    bump_gy: np.ndarray
    bump_texel: float  # mm per bump pixel
    half: float  # mm; both images cover [-half, half]^2


def make_texture(
    rng: np.random.Generator, half: float = 160.0, texel: float = 0.1, bump_texel: float = 0.2
) -> Texture:
    """Paint a random tissue texture (a few seconds at the default sizes)."""
    n = int(round(2 * half / texel)) + 1
    shape = (n, n)
    mm = 1.0 / texel  # texels per mm

    # --- base colour: pink-red with pale (fascia/fat) and dark-red patches -------------
    base = np.array([108, 98, 188], np.float32)  # BGR, sRGB
    pale = np.array([165, 162, 208], np.float32)
    dark = np.array([84, 70, 160], np.float32)
    hue_shift = rng.uniform(-1, 1, 3).astype(np.float32) * np.array([10, 10, 8], np.float32)
    base = base + hue_shift
    p = fractal_field(rng, shape, (40 * mm, 12 * mm), (1.0, 0.5))
    d = fractal_field(rng, shape, (25 * mm, 6 * mm), (1.0, 0.4))
    w_pale = np.clip((p - rng.uniform(0.2, 0.7)) * 0.9, 0, 0.85)[..., None]
    w_dark = np.clip((d - rng.uniform(0.2, 0.7)) * 0.6, 0, 0.6)[..., None]
    img = np.empty((n, n, 3), np.float32)
    img[:] = base
    img = img * (1 - w_pale) + pale * w_pale
    img = img * (1 - w_dark) + dark * w_dark
    # fine brightness texture (translucent tissue grain)
    grain = fractal_field(rng, shape, (2.0 * mm, 0.6 * mm), (0.6, 0.4))
    img *= (1.0 + 0.05 * grain)[..., None]

    # --- capillary mottling: small red dots and specks -------------------------------
    spots = smooth_field(rng, shape, 0.5 * mm)
    dots = np.clip((spots - 1.6) * 1.6, 0, 1)
    density = np.clip(0.5 + 0.6 * smooth_field(rng, shape, 15 * mm), 0, 1)
    dots *= density
    dots = cv2.GaussianBlur(dots, (0, 0), 0.6)
    spot_col = np.array([60, 48, 150], np.float32)
    a = (0.7 * dots)[..., None]
    img = img * (1 - a) + spot_col * a

    # --- vessels -------------------------------------------------------------------------
    deep = _vessel_mask(rng, n, texel, trees_per_100mm2=1.0, width_mm=(1.0, 2.0))
    deep = cv2.GaussianBlur(deep, (0, 0), 1.4 * mm)
    a = np.clip(0.55 * deep, 0, 0.5)[..., None]
    img = img * (1 - a) + np.array([105, 72, 110], np.float32) * a

    veins = _vessel_mask(rng, n, texel, trees_per_100mm2=1.2, width_mm=(0.3, 0.8))
    veins = cv2.GaussianBlur(veins, (0, 0), 0.8)
    halo = cv2.GaussianBlur(veins, (0, 0), 0.6 * mm)
    a = np.clip(0.3 * halo + 0.45 * veins, 0, 0.6)[..., None]
    img = img * (1 - a) + np.array([84, 54, 84], np.float32) * a

    arteries = _vessel_mask(rng, n, texel, trees_per_100mm2=2.5, width_mm=(0.2, 0.6))
    arteries = cv2.GaussianBlur(arteries, (0, 0), 0.7)
    halo = cv2.GaussianBlur(arteries, (0, 0), 0.4 * mm)
    a = np.clip(0.3 * halo + 0.75 * arteries, 0, 0.9)[..., None]
    img = img * (1 - a) + np.array([38, 30, 128], np.float32) * a

    albedo = np.clip(img, 0, 255).astype(np.uint8)
    del img

    # --- micro-relief for shading (bumps, vessels slightly raised) ------------------
    nb = int(round(2 * half / bump_texel)) + 1
    bmm = 1.0 / bump_texel
    bump = fractal_field(rng, (nb, nb), (1.5 * bmm, 0.6 * bmm), (0.014, 0.006))
    ves = cv2.resize(arteries + veins, (nb, nb), interpolation=cv2.INTER_AREA)
    bump += 0.03 * cv2.GaussianBlur(ves, (0, 0), 1.0)
    gy, gx = np.gradient(bump, bump_texel)
    return Texture(
        albedo=albedo,
        texel=texel,
        bump_gx=gx.astype(np.float32),
        bump_gy=gy.astype(np.float32),
        bump_texel=bump_texel,
        half=half,
    )


def _vessel_mask(
    rng: np.random.Generator,
    n: int,
    texel: float,
    trees_per_100mm2: float,
    width_mm: tuple[float, float],
) -> np.ndarray:
    """Random branching vessel trees drawn anti-aliased: float32 coverage in [0, 1]."""
    size_mm = (n - 1) * texel
    ntrees = max(1, int(trees_per_100mm2 * (size_mm / 100.0) ** 2 * 10))
    step = 0.35  # mm per walk step
    min_w = max(0.06, 0.5 * texel)  # mm: thinner branches stop (invisible at this texel)
    polylines: list[tuple[np.ndarray, float]] = []
    for _ in range(ntrees):
        stack = [(rng.uniform(0, size_mm, 2), rng.uniform(0, 2 * np.pi), rng.uniform(*width_mm))]
        budget = 40
        while stack and budget > 0:
            budget -= 1
            pos, ang, w = stack.pop()
            nsteps = max(3, int(rng.uniform(8, 30) * np.sqrt(w / 0.3) / step))
            # smooth wandering direction: AR(1) curvature, integrated twice
            curv = np.convolve(rng.normal(0, 0.012, nsteps), _AR_KERNEL)[:nsteps]
            angles = ang + np.cumsum(curv)
            pts = np.empty((nsteps + 1, 2))
            pts[0] = pos
            pts[1:, 0] = pos[0] + step * np.cumsum(np.cos(angles))
            pts[1:, 1] = pos[1] + step * np.cumsum(np.sin(angles))
            polylines.append((pts, w))
            # side branches along the way, thinner
            nb = rng.binomial(nsteps, 0.025) if w > 2 * min_w else 0
            for k in rng.integers(1, nsteps, nb):
                side = 1.0 if rng.random() < 0.5 else -1.0
                stack.append(
                    (
                        pts[k],
                        angles[k - 1] + side * rng.uniform(0.5, 1.2),
                        w * rng.uniform(0.35, 0.65),
                    )
                )
            wend = w * 0.85
            if wend > min_w:  # bifurcation at the end of a branch
                for side in (-1.0, 1.0):
                    stack.append(
                        (
                            pts[-1],
                            angles[-1] + side * rng.uniform(0.25, 0.7),
                            wend * rng.uniform(0.6, 0.8),
                        )
                    )
    canvas = np.zeros((n, n), np.uint8)
    polylines.sort(key=lambda pw: pw[1])
    shift = 3  # sub-pixel precision of the drawing (1/8 texel)
    for pts, w in polylines:
        wt = w / texel
        thick = max(1, int(round(wt)))
        val = int(255 * min(1.0, 0.35 + wt / 2.5))
        ipts = np.round(pts / texel * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(canvas, [ipts], False, val, thick, cv2.LINE_AA, shift)
    return canvas.astype(np.float32) / 255.0
