"""Files a tracking run writes into its output folder, each replaced atomically.

- ``trajectory.txt``: TUM (``timestamp tx ty tz qx qy qz qw``), camera-to-world, metres,
  one row per frame that has a pose.
- ``keyframes.txt``: the same for keyframes.
- ``points.ply``: keyframe map points, ASCII PLY, millimetres (with RGB when known).
- ``summary.json``: run statistics (see :mod:`ride_vo.tracker`).

Every writer goes through a temporary file and ``os.replace``, so an interrupted run always
leaves complete (if partial) files.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ride_vo.datasets.conventions import write_tum

TRAJECTORY = "trajectory.txt"
KEYFRAMES = "keyframes.txt"
POINTS = "points.ply"
SUMMARY = "summary.json"
RECORDING = "run.rrd"


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_trajectory(
    path: str | Path, timestamps: list[float], poses_mm: list[np.ndarray], header: str | None = None
) -> None:
    """TUM file in metres from camera-to-world poses in mm (atomic)."""
    poses = np.array(poses_mm, dtype=np.float64).reshape(-1, 4, 4)
    write_tum(
        Path(path), np.asarray(timestamps, dtype=np.float64), poses, unit_mm=False, header=header
    )


def write_ply(path: str | Path, points_mm: np.ndarray, colors: np.ndarray | None = None) -> None:
    """ASCII PLY of points (N,3) mm with optional uint8 RGB (N,3) (atomic)."""
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    lines = [
        "ply",
        "format ascii 1.0",
        "comment units: millimetres, world = first keyframe's left camera",
    ]
    lines += [
        f"element vertex {len(P)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if colors is not None:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines.append("end_header")
    if colors is not None:
        C = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        body = [f"{p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {c[0]} {c[1]} {c[2]}" for p, c in zip(P, C)]
    else:
        body = [f"{p[0]:.4f} {p[1]:.4f} {p[2]:.4f}" for p in P]
    _atomic_write_text(Path(path), "\n".join(lines + body) + "\n")


def read_ply_points(path: str | Path) -> np.ndarray:
    """Read back the (N,3) points of an ASCII PLY written by :func:`write_ply`."""
    lines = Path(path).read_text().splitlines()
    n = next(int(ln.split()[2]) for ln in lines if ln.startswith("element vertex"))
    start = lines.index("end_header") + 1
    rows = [ln.split()[:3] for ln in lines[start : start + n]]
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if np.isfinite(v) else None
    return x


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """JSON summary (NaN/inf become null) (atomic)."""
    _atomic_write_text(Path(path), json.dumps(_jsonable(summary), indent=2) + "\n")
