"""Pose and file conventions shared by readers and writers.

TUM trajectory files: ``timestamp tx ty tz qx qy qz qw``, camera-to-world, one pose per
line, ``#`` comments. Inside the package poses are ``T_wc`` in millimetres; a TUM file holds
metres (evo's unit) unless the caller says otherwise (``unit_mm``).

SCARED ``camera-pose`` direction (disputed between public loaders, see the research notes):
``SCARED_POSE_CONVENTION`` names the default reading. ``"T_cw"``: the 4x4 maps points of the
world (the keyframe's left camera) into the current left camera, so ``T_wc = inv(pose)``.
``"T_wc"``: the matrix is already camera-to-world. Both reading and writing go through
``decode_scared_pose`` / ``encode_scared_pose`` so the round trip is exact either way.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SCARED_POSE_CONVENTIONS = ("T_cw", "T_wc")
SCARED_POSE_CONVENTION = "T_cw"


def _check_convention(convention: str) -> None:
    if convention not in SCARED_POSE_CONVENTIONS:
        raise ValueError(
            f"unknown SCARED pose convention {convention!r}; choose from {SCARED_POSE_CONVENTIONS}"
        )


def decode_scared_pose(matrix: np.ndarray, convention: str = SCARED_POSE_CONVENTION) -> np.ndarray:
    """SCARED ``camera-pose`` 4x4 (mm) -> ``T_wc`` (mm)."""
    _check_convention(convention)
    M = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    return np.linalg.inv(M) if convention == "T_cw" else M.copy()


def encode_scared_pose(T_wc: np.ndarray, convention: str = SCARED_POSE_CONVENTION) -> np.ndarray:
    """``T_wc`` (mm) -> the 4x4 written as SCARED ``camera-pose``."""
    _check_convention(convention)
    T = np.asarray(T_wc, dtype=np.float64).reshape(4, 4)
    return np.linalg.inv(T) if convention == "T_cw" else T.copy()


# ---- rotations: quaternions are (x, y, z, w) here, TUM's and rerun's order; evo's
# transformations module, which does the conversions, orders them (w, x, y, z) -----------


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w), normalised first."""
    from evo.core import transformations as tf

    x, y, z, w = np.asarray(q, dtype=np.float64)
    return tf.quaternion_matrix([w, x, y, z])[:3, :3]


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, with w >= 0."""
    from evo.core import transformations as tf

    M = np.eye(4)
    M[:3, :3] = np.asarray(R, dtype=np.float64)
    w, x, y, z = tf.quaternion_from_matrix(M)  # a unit eigenvector, sign chosen for w >= 0
    return np.array([x, y, z, w])


def pose_to_tum_row(T_wc: np.ndarray, scale: float = 1.0) -> np.ndarray:
    q = matrix_to_quat_xyzw(T_wc[:3, :3])
    return np.concatenate([T_wc[:3, 3] * scale, q])


def read_tum(path: str | Path, unit_mm: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (timestamps (N,), T_wc (N,4,4) in mm).

    ``unit_mm``: the file's translations are already millimetres (else metres).
    Raises ``InputError`` naming the file and line on a malformed row.
    """
    from ride_vo.errors import InputError, read_text

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found")
    stamps, poses = [], []
    for lineno, line in enumerate(read_text(path, "TUM trajectory").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a number in TUM row {line!r}") from None
        if len(vals) != 8:
            raise InputError(f"{path}:{lineno}: TUM rows need 8 columns, found {len(vals)}")
        if not np.all(np.isfinite(vals)):
            raise InputError(f"{path}:{lineno}: a value that is not finite in TUM row {line!r}")
        if np.linalg.norm(vals[4:8]) < 1e-9:
            raise InputError(f"{path}:{lineno}: the quaternion (qx qy qz qw) has zero length")
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(vals[4:8])
        T[:3, 3] = np.array(vals[1:4]) * (1.0 if unit_mm else 1000.0)
        stamps.append(vals[0])
        poses.append(T)
    return np.array(stamps, dtype=np.float64), np.array(poses).reshape(-1, 4, 4)


def write_tum(
    path: str | Path,
    timestamps: np.ndarray,
    T_wc_mm: np.ndarray,
    unit_mm: bool = False,
    header: str | None = None,
) -> None:
    """Write camera-to-world poses (mm) as TUM, in metres unless ``unit_mm``."""
    path = Path(path)
    scale = 1.0 if unit_mm else 1e-3
    lines = []
    if header:
        lines += [f"# {h}" for h in header.splitlines()]
    for t, T in zip(timestamps, T_wc_mm):
        row = pose_to_tum_row(np.asarray(T), scale)
        lines.append(f"{float(t):.6f} " + " ".join(f"{v:.9f}" for v in row))
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)  # atomic: an interrupted write never leaves a half file
