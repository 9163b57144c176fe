"""Render endoscopy-like stereo sequences with exact depth, poses and correspondences.

Frames and units: poses are camera-to-world ``T_wc`` 4x4 in mm, where the *world* is the
first frame's left camera (so ``T_wc[0] = I``); cameras are x right, y down, z forward;
depth is z-depth along the optical axis in mm; pixel coordinates (x, y) with (0, 0) at the
centre of the top-left pixel (OpenCV). Internally the scene lives in a *tissue* frame
(z into the tissue); ``Scene.T_world_tissue`` links the two.

Every pixel is ray-cast against the bilinear height field of :mod:`ride_vo.synth.surface`
(a coarse march to bracket the first crossing, then safeguarded Newton in float64), so
the depth of each pixel is the exact distance to the continuous ground-truth surface
(|residual| < 1e-6 mm) and ``surface_point`` / ``project`` / ``raycast`` give exact
correspondences between any two views and times.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from ride_vo.datasets.base import StereoCalibration
from ride_vo.synth.camera import MOTIONS, camera_path, make_calibration
from ride_vo.synth.surface import HeightGrid, Surface
from ride_vo.synth.texture import Texture, make_texture

DEFORMS = ("none", "breathing")
CAMERAS = ("left", "right")


@dataclass(frozen=True)
class SynthConfig:
    """What to render. Same config (seed included) -> bit-identical output.

    ``size`` is (width, height) px; ``fps`` sets the timestamps (s) and the breathing
    clock; ``breathing_mm`` is the peak tissue displacement (mm, along the tissue frame's z,
    i.e. towards/away from the scope, times a smooth pattern in [0.35, 1]),
    ``breathing_period_s`` its period (b(t) = breathing_mm * sin^2(pi t / period)). ``noise`` and ``blur_px`` scale the sensor model
    (0 switches it off), ``specular`` the strength of the wet highlights.
    """

    frames: int = 100
    size: tuple[int, int] = (640, 512)
    seed: int = 0
    motion: str = "gentle"
    deform: str = "none"
    distortion: bool = False
    baseline_mm: float = 4.2
    fps: float = 5.0
    breathing_mm: float = 2.5
    breathing_period_s: float = 4.0
    noise: float = 1.0
    blur_px: float = 0.6
    specular: float = 1.0

    def __post_init__(self) -> None:
        if self.motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, not {self.motion!r}")
        if self.deform not in DEFORMS:
            raise ValueError(f"deform must be one of {DEFORMS}, not {self.deform!r}")
        if self.frames < 1:
            raise ValueError("frames must be >= 1")
        w, h = self.size
        if w < 16 or h < 16:
            raise ValueError(f"image size {w}x{h} is too small (16x16 at least)")


@dataclass
class SynthFrame:
    """One rendered stereo frame.

    ``left``/``right``: uint8 BGR images; ``depth_left``/``depth_right``: float32 z-depth
    (mm) of each camera, NaN where the ray hits nothing; ``uv_left``/``uv_right``: float32
    (H, W, 2) material coordinates (mm) of the surface point seen at each pixel (NaN where
    none), the labels :meth:`Scene.surface_point` takes; ``T_wc``: left camera-to-world (mm).
    """

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray
    depth_left: np.ndarray
    depth_right: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    T_wc: np.ndarray
    meta: dict = field(default_factory=dict)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


class Scene:
    """A random tissue scene, stereo rig and camera path built from a :class:`SynthConfig`.

    Building it takes a few seconds at 640x512 (texture painting); smaller images use a
    coarser texture and height grid (the same seed at another size is another scene).
    """

    def __init__(self, cfg: SynthConfig):
        self.cfg = cfg
        w, h = cfg.size
        ss = np.random.SeedSequence(int(cfg.seed))
        r_surface, r_texture, r_path, self._noise_seq = (
            np.random.default_rng(s) for s in ss.spawn(4)
        )
        detail = float(np.clip(640.0 / w, 1.0, 4.0))
        self.surface = Surface(r_surface, half=160.0, step=0.25 * detail)
        self.texture: Texture = make_texture(
            r_texture, half=160.0, texel=0.1 * detail, bump_texel=0.2 * detail
        )
        self.calibration: StereoCalibration = make_calibration(
            cfg.size, cfg.baseline_mm, cfg.distortion
        )
        smooth = cv2.GaussianBlur(
            self.surface.h0.astype(np.float32), (0, 0), 12.0 / self.surface.step
        ).astype(np.float64)
        smooth_grid = HeightGrid(smooth, smooth.astype(np.float32), None, None, 0.0, 0.0)

        def target_height(u: float, v: float) -> float:
            return float(self.surface.height_exact(smooth_grid, np.array([u]), np.array([v]))[0][0])

        self._T_tissue_cam = camera_path(r_path, cfg.frames, cfg.motion, target_height)
        self.T_tissue_world = self._T_tissue_cam[0].copy()
        self.T_world_tissue = _inv(self.T_tissue_world)
        # right camera in the left camera's frame: x_r = R x_l + T  =>  T_left_right = inv([R|T])
        T_rl = np.eye(4)
        T_rl[:3, :3] = self.calibration.R
        T_rl[:3, 3] = self.calibration.T
        self._T_left_right = _inv(T_rl)
        self._rays = {cam: self._pixel_rays(cam) for cam in CAMERAS}
        self._vignette = self._vignetting()
        self._grids: dict[int, HeightGrid] = {}

    # ---- time and poses --------------------------------------------------------------
    @property
    def frames(self) -> int:
        return self.cfg.frames

    def timestamp(self, frame: int) -> float:
        """Seconds since the first frame."""
        return frame / self.cfg.fps

    def breathing(self, frame: int) -> float:
        """Breathing displacement scale b(t) (mm at g = 1); 0 at frame 0."""
        if self.cfg.deform == "none":
            return 0.0
        t = self.timestamp(frame)
        return self.cfg.breathing_mm * float(np.sin(np.pi * t / self.cfg.breathing_period_s) ** 2)

    @property
    def T_wc(self) -> np.ndarray:
        """Left camera-to-world poses (frames, 4, 4), mm; world = frame 0's left camera."""
        return np.einsum("ij,njk->nik", self.T_world_tissue, self._T_tissue_cam)

    def camera_pose(self, frame: int, cam: str = "left") -> np.ndarray:
        """Camera-to-world pose (mm) of the left or right camera at ``frame``."""
        T = self.T_world_tissue @ self._T_tissue_cam[frame]
        return T @ self._T_left_right if cam == "right" else T

    def _tissue_pose(self, frame: int, cam: str) -> np.ndarray:
        T = self._T_tissue_cam[frame]
        return T @ self._T_left_right if cam == "right" else T

    def grid(self, frame: int) -> HeightGrid:
        b = self.breathing(frame)
        key = 0 if b == 0.0 else frame
        if key not in self._grids:
            if len(self._grids) > 4:
                self._grids.pop(next(k for k in self._grids if k != 0))
            self._grids[key] = self.surface.grid(b)
        return self._grids[key]

    # ---- geometry API ---------------------------------------------------------------
    def surface_point(self, frame: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World position (N, 3) mm at ``frame`` of the material points labelled (u, v) mm.

        Material labels come from ``SynthFrame.uv_left``/``uv_right`` or :meth:`raycast`;
        under breathing the same label moves, and this is its exact trajectory.
        """
        u = np.asarray(u, np.float64).ravel()
        v = np.asarray(v, np.float64).ravel()
        h, _, _ = self.surface.height_exact(self.grid(frame), u, v)
        P = np.stack([u, v, h, np.ones_like(u)], 0)
        return (self.T_world_tissue @ P)[:3].T

    def project(
        self, frame: int, X_world: np.ndarray, cam: str = "left"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) mm -> pixels (N, 2) and z-depth (N,) mm in ``cam``.

        Includes lens distortion when the config has it. Points behind the camera get NaN.
        """
        X = np.asarray(X_world, np.float64).reshape(-1, 3)
        T_cw = _inv(self.camera_pose(frame, cam))
        Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = Xc[:, 2]
        K, D = self._KD(cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[:, 0] / z
            yn = Xc[:, 1] / z
        if np.any(D != 0):
            xn, yn = _distort(xn, yn, D)
        px = np.stack([K[0, 0] * xn + K[0, 2], K[1, 1] * yn + K[1, 2]], 1)
        px[z <= 0] = np.nan
        return px, z

    def raycast(
        self, frame: int, pixels: np.ndarray, cam: str = "left"
    ) -> tuple[np.ndarray, np.ndarray]:
        """First surface hit along the rays of ``pixels`` (N, 2) of ``cam`` at ``frame``.

        Returns material labels (N, 2) mm and z-depth (N,) mm; NaN where nothing is hit.
        """
        pix = np.asarray(pixels, np.float64).reshape(-1, 2)
        rays = self._rays_for(cam, pix)
        uv, t, _ = self._cast(frame, cam, rays)
        return uv, t

    def track(
        self, uv: np.ndarray, frames: list[int] | np.ndarray | None = None, cam: str = "left"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth image tracks of material points: pixels (F, N, 2) and visibility (F, N).

        ``uv`` (N, 2) mm: material labels (e.g. ``SynthFrame.uv_left`` at chosen pixels).
        A point is visible in a frame when it projects inside the image and the camera's
        ray through that pixel hits that very point (not an occluding fold) within 1e-3 mm.
        """
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        frames = list(range(self.frames)) if frames is None else [int(k) for k in frames]
        w, h = self.cfg.size
        px = np.full((len(frames), len(uv), 2), np.nan)
        vis = np.zeros((len(frames), len(uv)), bool)
        for i, k in enumerate(frames):
            X = self.surface_point(k, uv[:, 0], uv[:, 1])
            p, z = self.project(k, X, cam)
            px[i] = p
            inside = (z > 0) & (p[:, 0] >= -0.5) & (p[:, 0] <= w - 0.5)
            inside &= (p[:, 1] >= -0.5) & (p[:, 1] <= h - 0.5)
            if inside.any():
                hit_uv, _ = self.raycast(k, p[inside], cam)
                vis[i, np.flatnonzero(inside)] = np.linalg.norm(hit_uv - uv[inside], axis=1) < 1e-3
        return px, vis

    # ---- rendering ------------------------------------------------------------------
    def render(self, frame: int) -> SynthFrame:
        """Render stereo frame ``frame`` (0-based)."""
        w, h = self.cfg.size
        out = {}
        lin = {}
        for cam in CAMERAS:
            uv, t, P = self._cast(frame, cam, self._rays[cam])
            lin[cam] = self._shade(frame, cam, uv, t, P).reshape(h, w, 3)
            out[cam] = (uv.reshape(h, w, 2).astype(np.float32), t.reshape(h, w).astype(np.float32))
        # auto-exposure shared by both cameras (as one endoscope's sensor pair)
        ref = lin["left"].mean(axis=2)
        ref = ref[np.isfinite(ref) & (ref > 0)]
        gain = 0.2 / max(float(np.percentile(ref, 70)) if ref.size else 1.0, 1e-6)
        images = {}
        for ci, cam in enumerate(CAMERAS):
            images[cam] = self._sensor(lin[cam] * gain, frame, ci)
        return SynthFrame(
            index=frame,
            timestamp=self.timestamp(frame),
            left=images["left"],
            right=images["right"],
            depth_left=out["left"][1],
            depth_right=out["right"][1],
            uv_left=out["left"][0],
            uv_right=out["right"][0],
            T_wc=self.camera_pose(frame, "left"),
            meta={"breathing_mm": self.breathing(frame), "exposure": gain},
        )

    # ---- internals ------------------------------------------------------------------
    def _KD(self, cam: str) -> tuple[np.ndarray, np.ndarray]:
        c = self.calibration
        if cam == "left":
            return c.K_left, np.asarray(c.D_left, np.float64).ravel()
        return c.K_right, np.asarray(c.D_right, np.float64).ravel()

    def _rays_for(self, cam: str, pix: np.ndarray) -> np.ndarray:
        """Camera-frame rays (N, 3) with z = 1 (so the ray parameter is z-depth)."""
        K, D = self._KD(cam)
        if np.any(D != 0):
            xn, yn = _undistort((pix[:, 0] - K[0, 2]) / K[0, 0], (pix[:, 1] - K[1, 2]) / K[1, 1], D)
        else:
            xn = (pix[:, 0] - K[0, 2]) / K[0, 0]
            yn = (pix[:, 1] - K[1, 2]) / K[1, 1]
        return np.stack([xn, yn, np.ones_like(xn)], 1)

    def _pixel_rays(self, cam: str) -> np.ndarray:
        w, h = self.cfg.size
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        return self._rays_for(cam, np.stack([xs.ravel(), ys.ravel()], 1))

    def _vignetting(self) -> np.ndarray:
        w, h = self.cfg.size
        K = self.calibration.K_left
        xs, ys = np.meshgrid(np.arange(w) - K[0, 2], np.arange(h) - K[1, 2])
        r = np.hypot(xs / (w / 2), ys / (h / 2)) / np.sqrt(2)  # 1 at the corners
        cos_a = K[0, 0] / np.sqrt(K[0, 0] ** 2 + xs**2 + ys**2)
        return (cos_a**4 * np.clip(1 - 0.85 * r**2.0, 0.05, 1)).ravel().astype(np.float32)

    def _cast(
        self, frame: int, cam: str, rays_cam: np.ndarray, coarse_steps: int = 16
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray-cast camera rays (N, 3), z = 1 -> (uv (N, 2), depth (N,), hit points (N, 3))."""
        grid = self.grid(frame)
        S = self.surface
        T = self._tissue_pose(frame, cam)
        o = T[:3, 3]
        d = rays_cam @ T[:3, :3].T  # tissue-frame ray directions (not unit: t is z-depth)
        dz = d[:, 2]
        ok = dz > 1e-3
        dzs = np.where(ok, dz, 1.0)
        t0 = np.maximum((grid.zmin - 1e-3 - o[2]) / dzs, 1e-3)
        t1 = np.maximum((grid.zmax + 1e-3 - o[2]) / dzs, t0 + 1e-3)
        # coarse march (float32 lookups) for the first sign change of G = z(t) - h(t),
        # backwards so that the last write is the first crossing; keeps G on both sides
        dt = (t1 - t0) / coarse_steps
        mx0 = ((o[0] + t0 * d[:, 0] + S.half) / S.step).astype(np.float32)
        my0 = ((o[1] + t0 * d[:, 1] + S.half) / S.step).astype(np.float32)
        dmx = (dt * d[:, 0] / S.step).astype(np.float32)
        dmy = (dt * d[:, 1] / S.step).astype(np.float32)
        g0 = (o[2] + t0 * dz).astype(np.float32)
        dg = (dt * dz).astype(np.float32)
        n = rays_cam.shape[0]
        first = np.full(n, coarse_steps, np.int16)
        Ga = np.full(n, -1.0, np.float32)
        Gb = np.full(n, 1.0, np.float32)
        G_next = None
        for k in range(coarse_steps, -1, -1):
            kf = np.float32(k)
            G = g0 + kf * dg - _sample(grid.h32, mx0 + kf * dmx, my0 + kf * dmy)
            pos = G >= 0
            if G_next is not None:  # bracket [k, k+1] for rays whose crossing is at k+1
                lo = (first == k + 1) & ~pos
                Ga[lo] = G[lo]
            if k > 0:
                first[pos] = k
                Gb[pos] = G[pos]
            G_next = G
        margin = 0.05 + 0.02 * dt  # float32 lookups are good to ~0.03 mm
        fa = (first - 1).astype(np.float64)
        ta = np.maximum(t0 + fa * dt - margin, t0)
        tb = np.minimum(t0 + first * dt + margin, t1)
        Ga64 = Ga.astype(np.float64)
        denom = np.maximum(Gb.astype(np.float64) - Ga64, 1e-9)
        guess = t0 + (fa - Ga64 / denom) * dt  # secant inside the bracket
        t, hit = self._refine(grid, o, d, ta, tb, dt, t0, t1, np.clip(guess, ta, tb))
        hit &= ok
        P = o + t[:, None] * d
        t = np.where(hit, t, np.nan)
        P[~hit] = np.nan
        return P[:, :2].copy(), t, P

    def _refine(self, grid, o, d, ta, tb, dt, t0, t1, guess):
        """Safeguarded Newton on G(t) = z(t) - h(x(t), y(t)) in float64, per ray.

        Starts from the coarse bracket [ta, tb]; works on the not-yet-converged rays only.
        Returns (t, converged) with |G(t)| < 1e-6 mm where converged.
        """
        S = self.surface

        def G_exact(idx, t):
            dd = d[idx]
            h, hx, hy = S.height_exact(grid, o[0] + t * dd[:, 0], o[1] + t * dd[:, 1])
            return o[2] + t * dd[:, 2] - h, dd[:, 2] - hx * dd[:, 0] - hy * dd[:, 1]

        t = guess.copy()
        Gbest = np.full(t.shape, np.inf)
        tbest = t.copy()
        active = np.arange(d.shape[0])
        for it in range(60):
            if active.size == 0:
                break
            if it == 30:  # slow path for the few rays whose coarse bracket missed the root
                slow = active
                ta[slow] = np.maximum(ta[slow] - dt[slow], t0[slow])
                tb[slow] = np.minimum(tb[slow] + dt[slow], t1[slow])
                t[slow] = 0.5 * (ta[slow] + tb[slow])
            ti = t[active]
            G, dG = G_exact(active, ti)
            aG = np.abs(G)
            better = aG < Gbest[active]
            Gbest[active[better]] = aG[better]
            tbest[active[better]] = ti[better]
            neg = G < 0
            a = np.where(neg, ti, ta[active])
            b = np.where(neg, tb[active], ti)
            ta[active] = a
            tb[active] = b
            with np.errstate(divide="ignore", invalid="ignore"):
                tn = ti - G / dG
            inside = (dG > 0) & (tn >= a) & (tn <= b)
            t[active] = np.where(inside, tn, 0.5 * (a + b))
            # |G| < 1e-7 mm: the last Newton step is quadratically converged (error ~1e-13);
            # take it without another evaluation (Gbest keeps the verified residual)
            done = (aG < 1e-7) & inside
            tbest[active[done]] = tn[done]
            active = active[~done & (aG >= 1e-12) & (b - a > 1e-13)]
        return tbest, Gbest < 1e-6

    def _shade(
        self, frame: int, cam: str, uv: np.ndarray, depth: np.ndarray, P: np.ndarray
    ) -> np.ndarray:
        """Linear BGR radiance (N, 3) of the hit points seen from ``cam``."""
        grid = self.grid(frame)
        S, tex = self.surface, self.texture
        hit = np.isfinite(depth)
        u = np.where(hit, uv[:, 0], 0.0)
        v = np.where(hit, uv[:, 1], 0.0)
        gx_, gy_ = S.to_grid_coords(u, v)
        gx = _sample(grid.gx32, gx_, gy_)
        gy = _sample(grid.gy32, gx_, gy_)
        bx = (u + tex.half) / tex.bump_texel
        by = (v + tex.half) / tex.bump_texel
        gx = gx + _sample(tex.bump_gx, bx, by)
        gy = gy + _sample(tex.bump_gy, bx, by)
        # float32 from here on: appearance only, the geometry is already exact
        inv_n = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
        nx, ny, nz = gx * inv_n, gy * inv_n, -inv_n
        ax = (u + tex.half) / tex.texel
        ay = (v + tex.half) / tex.texel
        alb = _sample(tex.albedo, ax, ay).astype(np.float32) * np.float32(1 / 255.0)
        alb *= alb * np.sqrt(alb)  # ~ sRGB -> linear (gamma 2.5 ~ 2.2 with the shoulder)
        Tl = self._tissue_pose(frame, "left")
        light = Tl[:3, :3] @ np.array([self.cfg.baseline_mm / 2, 0.0, 0.0]) + Tl[:3, 3]
        axis = Tl[:3, 2].astype(np.float32)
        eye = self._tissue_pose(frame, cam)[:3, 3]
        Pp = np.where(hit[:, None], P, light)
        L = (light - Pp).astype(np.float32)
        V = (eye - Pp).astype(np.float32)
        r2 = np.maximum(np.einsum("ij,ij->i", L, L), np.float32(1.0))
        L *= (1.0 / np.sqrt(r2))[:, None]
        V *= (1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", V, V)), np.float32(1e-6)))[:, None]
        ndl = nx * L[:, 0] + ny * L[:, 1] + nz * L[:, 2]
        wrap = np.clip((ndl + np.float32(0.1)) * np.float32(1 / 1.1), 0, 1)
        wrap *= np.sqrt(wrap)
        Hh = L + V
        Hh *= (1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", Hh, Hh)), np.float32(1e-6)))[:, None]
        x = np.clip(nx * Hh[:, 0] + ny * Hh[:, 1] + nz * Hh[:, 2], 0, 1)
        x2 = x * x
        x4 = x2 * x2
        x8 = x4 * x4
        x16 = x8 * x8
        x32 = x16 * x16
        x256 = x32 * x32
        x256 *= x256
        x256 *= x256
        spec = np.float32(1.6) * (x256 * x32 * x8 * x4) + np.float32(0.2) * (x16 * x8 * x4 * x2)
        spec *= np.float32(self.cfg.specular) * (ndl > 0)
        cone = np.clip(-(L @ axis), 0, 1)
        E = cone * cone * cone * (np.float32(3600.0) / r2) * self._vignette
        lin = alb * (np.float32(0.9) * wrap + np.float32(0.06))[:, None]
        lin += spec[:, None]
        E *= 1.0 - np.float32(0.6) * _sample(S.cavity, gx_, gy_)
        lin *= E[:, None]
        lin[~hit] = 0.0
        return lin

    def _sensor(self, lin: np.ndarray, frame: int, cam_index: int) -> np.ndarray:
        """Linear radiance (exposed) -> uint8 BGR with gamma, blur and sensor noise."""
        img = np.clip(lin, 0, None)
        img = img / (1 + 0.25 * img)  # soft shoulder before clipping
        img = np.clip(img * 1.25, 0, 1) ** (1 / 2.2)
        if self.cfg.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.cfg.blur_px)
        if self.cfg.noise > 0:
            seq = np.random.SeedSequence([int(self.cfg.seed), 7919, int(frame), cam_index])
            rng = np.random.default_rng(seq)
            sigma = self.cfg.noise * (0.004 + 0.012 * np.sqrt(img))
            img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def _distort(xn: np.ndarray, yn: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model (k1, k2, p1, p2, k3) on normalised coordinates."""
    k1, k2, p1, p2, k3 = (list(D) + [0.0] * 5)[:5]
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    return xd, yd


def _undistort(
    xd: np.ndarray, yd: np.ndarray, D: np.ndarray, iterations: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`_distort` by fixed-point iteration (converges to ~1e-12 for the
    mild distortion used here)."""
    k1, k2, p1, p2, k3 = (list(D) + [0.0] * 5)[:5]
    xn, yn = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = xn * xn + yn * yn
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
        dx = 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        dy = p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        xn_new = (xd - dx) / radial
        yn_new = (yd - dy) / radial
        done = (
            np.max(np.abs(xn_new - xn), initial=0) < 1e-14
            and np.max(np.abs(yn_new - yn), initial=0) < 1e-14
        )
        xn, yn = xn_new, yn_new
        if done:
            break
    return xn, yn


def _sample(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """cv2.remap of ``img`` at flat coordinate arrays (any length) -> (N,) or (N, C)."""
    n = mx.size
    width = 1024
    rows = max(1, -(-n // width))
    pad = rows * width - n
    fx = np.asarray(mx, np.float32).ravel()
    fy = np.asarray(my, np.float32).ravel()
    if pad:
        fx = np.pad(fx, (0, pad))
        fy = np.pad(fy, (0, pad))
    fx = fx.reshape(rows, width)
    fy = fy.reshape(rows, width)
    out = cv2.remap(img, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if out.ndim == 2:
        return out.ravel()[:n]
    return out.reshape(rows * width, -1)[:n]


def render_sequence(cfg: SynthConfig, scene: Scene | None = None) -> Iterator[SynthFrame]:
    """Yield the rendered frames of ``cfg`` in order (builds the :class:`Scene` if needed)."""
    scene = scene or Scene(cfg)
    for k in range(cfg.frames):
        yield scene.render(k)
