"""A tiny stereo sequence with known poses, rendered here for the tracker tests.

A textured, gently wavy surface about 50 mm in front of a rectified stereo rig (baseline
4 mm), seen by a camera that moves sideways and rolls a little. Written as a stereo folder:
left/ right/ endoscope_calibration.yaml groundtruth.txt (TUM, metres).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ride_vo import geometry as g
from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import write_calibration_yaml
from ride_vo.datasets.conventions import write_tum

W, H = 256, 200
FX = 220.0
BASELINE = 4.0
TEX_MM = (-40.0, 40.0)
TEX_PX = 1000


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.zeros((TEX_PX, TEX_PX), np.float32)
    for s in (2, 5, 11):
        n = rng.random((TEX_PX // s + 1, TEX_PX // s + 1)).astype(np.float32)
        tex += (
            cv2.resize(n, (TEX_PX, TEX_PX), interpolation=cv2.INTER_CUBIC)[:TEX_PX, :TEX_PX]
            / s**0.3
        )
    tex = cv2.GaussianBlur(tex, (0, 0), 1.2)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (40 + 200 * tex).astype(np.float32)


def _height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 50.0 + 3.0 * np.sin(x / 9.0) * np.cos(y / 11.0) + 0.05 * x


def render(tex: np.ndarray, T_wc: np.ndarray, K: np.ndarray, with_depth: bool = False):
    """Gray uint8 image of the surface seen by a camera at ``T_wc`` (mm) (and its z-depth, mm)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = rays @ T_wc[:3, :3].T
    c = T_wc[:3, 3]
    t = (50.0 - c[2]) / d[..., 2]
    for _ in range(8):  # fixed point: surface height at the current intersection
        p = c + t[..., None] * d
        t = (_height(p[..., 0], p[..., 1]) - c[2]) / d[..., 2]
    p = c + t[..., None] * d
    scale = TEX_PX / (TEX_MM[1] - TEX_MM[0])
    mx = ((p[..., 0] - TEX_MM[0]) * scale).astype(np.float32)
    my = ((p[..., 1] - TEX_MM[0]) * scale).astype(np.float32)
    img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    img = np.clip(img, 0, 255).astype(np.uint8)
    # camera rays have z = 1, so the ray parameter is the z-depth
    return (img, t.astype(np.float32)) if with_depth else img


def make_sequence(
    root: str | Path,
    n_frames: int = 10,
    step_mm: float = 0.6,
    roll_deg: float = 1.0,
    black: tuple[int, ...] = (),
    corrupt: tuple[int, ...] = (),
    seed: int = 0,
    depth: bool = False,
) -> tuple[Path, np.ndarray]:
    """Write the sequence (``depth``: also depth/<stem>.npy, mm); returns (folder, T_wc (n,4,4) mm)."""
    root = Path(root)
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    K = np.array([[FX, 0, W / 2 - 0.5], [0, FX, H / 2 - 0.5], [0, 0, 1.0]])
    calib = StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        image_size=(W, H),
        K_right=K.copy(),
        D_right=np.zeros(5),
        R=np.eye(3),
        T=np.array([-BASELINE, 0.0, 0.0]),  # x_right = x_left - B: right camera at +B
    )
    write_calibration_yaml(root / "endoscope_calibration.yaml", calib)
    tex = _texture(seed)
    poses = []
    for i in range(n_frames):
        R = g.rodrigues_to_matrix(np.radians([0.2 * i, -0.15 * i, roll_deg * i]))
        T = g.se3(R, [step_mm * i, 0.5 * np.sin(0.5 * i), -0.1 * step_mm * i + 0.02 * i * i])
        poses.append(T)
        right_pose = T @ g.se3(np.eye(3), [BASELINE, 0, 0])
        left, z = render(tex, T, K, with_depth=True)
        right = render(tex, right_pose, K)
        if depth:
            (root / "depth").mkdir(exist_ok=True)
            np.save(root / "depth" / f"frame_{i:04d}.npy", z)
        if i in black:
            left[:] = 0
            right[:] = 0
        name = f"frame_{i:04d}.png"
        cv2.imwrite(str(root / "left" / name), left)
        cv2.imwrite(str(root / "right" / name), right)
        if i in corrupt:
            (root / "left" / name).write_bytes(b"\x89PNG\r\n\x1a\n" + b"broken" * 10)
    poses = np.array(poses)
    stamps = np.arange(n_frames) / 25.0
    write_tum(root / "groundtruth.txt", stamps, poses, unit_mm=False)
    (root / "times.txt").write_text("\n".join(f"{t:.6f}" for t in stamps) + "\n")
    return root, poses


def break_png_pixels(path: str | Path) -> None:
    """Break a PNG's pixel data (IDAT), keeping its header (IHDR) and IEND: a reader that
    checks files up to their header accepts it, only a decode finds it bad."""
    path = Path(path)
    data = bytearray(path.read_bytes())
    m = len(data) // 2
    data[m : m + 40] = b"\x00" * 40
    path.write_bytes(bytes(data))
