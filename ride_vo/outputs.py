"""Files a tracking run writes into its output folder, each replaced atomically.

- ``trajectory.txt``: TUM (``timestamp tx ty tz qx qy qz qw``), camera-to-world, metres,
  one row per frame that has a pose.
- ``keyframes.txt``: the same for keyframes.
- ``points.ply``: keyframe map points, binary little-endian PLY (float32 x, y, z in
  millimetres, uint8 RGB), readable by Open3D, MeshLab, CloudCompare and plyfile.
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


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode())


def write_trajectory(
    path: str | Path, timestamps: list[float], poses_mm: list[np.ndarray], header: str | None = None
) -> None:
    """TUM file in metres from camera-to-world poses in mm (atomic)."""
    poses = np.array(poses_mm, dtype=np.float64).reshape(-1, 4, 4)
    write_tum(
        Path(path), np.asarray(timestamps, dtype=np.float64), poses, unit_mm=False, header=header
    )


def write_ply(path: str | Path, points_mm: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of points (N,3) mm as float32, with optional uint8 RGB
    (N,3) (atomic). Binary because the map is rewritten while the run grows: ASCII
    formatting cost ~3 us a point, this ~15 ns."""
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment units: millimetres, world = first keyframe's left camera",
        f"element vertex {len(P)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    rows = np.empty(len(P), dtype=fields)
    rows["x"], rows["y"], rows["z"] = P.T
    if colors is not None:
        C = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if len(C) != len(P):
            raise ValueError(f"write_ply: {len(P)} points but {len(C)} colours")
        rows["red"], rows["green"], rows["blue"] = C.T
    _atomic_write_bytes(Path(path), ("\n".join(header) + "\n").encode("ascii") + rows.tobytes())


_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1",
              "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2",
              "short": "i2", "int16": "i2", "uint": "u4", "uint32": "u4", "int": "i4",
              "int32": "i4"}  # fmt: skip


def read_ply_points(path: str | Path) -> np.ndarray:
    """The (N,3) float64 x, y, z of a PLY point cloud with a single vertex element
    (binary little/big endian, as :func:`write_ply` writes, or ASCII)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    body_at = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt = next(ln.split()[1] for ln in lines if ln.startswith("format"))
    n = next(int(ln.split()[2]) for ln in lines if ln.startswith("element vertex"))
    props = [ln.split() for ln in lines if ln.startswith("property")]
    names = [p[-1] for p in props]
    if fmt == "ascii":
        rows = data[body_at:].decode("ascii").split("\n")[:n]
        cols = [names.index(c) for c in ("x", "y", "z")]
        return np.array([r.split() for r in rows], dtype=np.float64)[:, cols].reshape(-1, 3)
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(p[-1], order + _PLY_TYPES[p[1]]) for p in props])
    rows = np.frombuffer(data, dtype=dtype, count=n, offset=body_at)
    return np.stack([rows["x"], rows["y"], rows["z"]], 1).astype(np.float64)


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
