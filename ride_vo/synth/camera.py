"""The synthetic stereo rig and its smooth random paths over the tissue.

Rig (like SCARED's): two identical pinhole cameras, fx = fy = 512 px at 640x512 (scaled
with the image width), principal point at the image centre, right camera displaced by the
baseline along +x of the left camera with no rotation, so ``x_right = R x_left + T`` with
R = I and T = (-baseline, 0, 0) mm. Optional radial distortion (same on both cameras).

Paths are expressed in the tissue frame (z into the tissue): the left camera looks at a
wandering target point on a smoothed copy of the surface from 42-72 mm, tilted up to
15-20 degrees, with an in-plane roll that stays small (``gentle``) or sweeps 120-180
degrees over the sequence (``roll``).
"""

from __future__ import annotations

import numpy as np

from ride_vo.datasets.base import StereoCalibration

MOTIONS = ("gentle", "roll")


def make_calibration(
    size: tuple[int, int], baseline_mm: float = 4.2, distortion: bool = False
) -> StereoCalibration:
    """Calibration of the synthetic rig at ``size`` = (width, height) px."""
    w, h = size
    f = 512.0 * w / 640.0
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    D = np.array([-0.12, 0.05, 0.0, 0.0, 0.0]) if distortion else np.zeros(5)
    return StereoCalibration(
        K_left=K,
        D_left=D.copy(),
        image_size=(int(w), int(h)),
        K_right=K.copy(),
        D_right=D.copy(),
        R=np.eye(3),
        T=np.array([-float(baseline_mm), 0.0, 0.0]),
    )


def _smooth_1d(rng: np.random.Generator, s: np.ndarray, n_waves: int = 3) -> np.ndarray:
    """A smooth random function of s in [0, 1] with values in about [-1, 1]."""
    out = np.zeros_like(s)
    total = 0.0
    for k in range(n_waves):
        freq = rng.uniform(0.25, 0.9) * (k + 1)  # cycles over the sequence
        amp = 1.0 / (k + 1)
        out += amp * np.sin(2 * np.pi * freq * s + rng.uniform(0, 2 * np.pi))
        total += amp
    return out / total


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def camera_path(
    rng: np.random.Generator,
    frames: int,
    motion: str,
    target_height,
    span_frames: int = 60,
) -> np.ndarray:
    """Left-camera poses ``T_tissue_cam`` (frames, 4, 4), mm.

    ``target_height(u, v)``: height (mm) of a smoothed surface under the target point.
    The path's shape is laid out over ``max(frames - 1, span_frames)`` frames, so short
    sequences move at the same per-frame rate as long ones.
    """
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; choose from {MOTIONS}")
    s = np.arange(frames, dtype=np.float64) / max(frames - 1, span_frames)
    reach = 14.0 if motion == "gentle" else 10.0
    tu = reach * _smooth_1d(rng, s) + rng.uniform(-5, 5)
    tv = reach * _smooth_1d(rng, s) + rng.uniform(-5, 5)
    dist = 57.0 + 15.0 * _smooth_1d(rng, s)
    max_tilt = np.deg2rad(15.0 if motion == "gentle" else 20.0)
    tilt_x = max_tilt * _smooth_1d(rng, s)
    tilt_y = max_tilt * _smooth_1d(rng, s)
    roll0 = rng.uniform(-np.pi, np.pi)
    if motion == "gentle":
        roll = roll0 + np.deg2rad(15.0) * _smooth_1d(rng, s)
    else:
        sweep = np.deg2rad(rng.uniform(120.0, 180.0)) * rng.choice([-1.0, 1.0])
        roll = roll0 + sweep * 0.5 * (1 - np.cos(np.pi * s)) + np.deg2rad(8.0) * _smooth_1d(rng, s)
    poses = np.zeros((frames, 4, 4))
    for k in range(frames):
        Rt = _rot_axis(np.array([1.0, 0.0, 0.0]), tilt_x[k]) @ _rot_axis(
            np.array([0.0, 1.0, 0.0]), tilt_y[k]
        )
        R = Rt @ _rot_axis(np.array([0.0, 0.0, 1.0]), roll[k])
        forward = R[:, 2]
        target = np.array([tu[k], tv[k], float(target_height(tu[k], tv[k]))])
        C = target - dist[k] * forward
        poses[k, :3, :3] = R
        poses[k, :3, 3] = C
        poses[k, 3, 3] = 1.0
    return poses
