"""The map's landmarks: world points (mm) and colours in arrays that grow by doubling.

Ids are the rows, handed out in order (0, 1, 2, ...) and never reused, so "every landmark
in id order" and "the newest N" are slices, not sorts of a dict: the outputs that read the
whole map on every keyframe (the recording, ``points.ply``) stay linear in its size.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


class Landmarks:
    """``len(lm)`` points; ``lm.add(X, rgb)`` -> their ids; ``lm.xyz(ids)``; ``lm[i]``."""

    def __init__(self, capacity: int = 4096) -> None:
        self._xyz = np.zeros((max(1, capacity), 3), np.float64)
        self._rgb = np.zeros((max(1, capacity), 3), np.uint8)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _reserve(self, n: int) -> None:
        if n <= len(self._xyz):
            return
        cap = max(n, 2 * len(self._xyz))
        for name in ("_xyz", "_rgb"):
            old = getattr(self, name)
            new = np.zeros((cap, 3), old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

    def add(self, xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
        """Append (n, 3) points (mm) and their (n, 3) uint8 colours; returns their ids."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise ValueError(f"landmarks: {len(xyz)} points but {len(rgb)} colours")
        n0, n1 = self._n, self._n + len(xyz)
        self._reserve(n1)
        self._xyz[n0:n1], self._rgb[n0:n1] = xyz, rgb
        self._n = n1
        return np.arange(n0, n1, dtype=np.int64)

    def _check(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, np.int64).reshape(-1)
        if len(ids) and (ids.min() < 0 or ids.max() >= self._n):
            raise KeyError(f"landmark ids outside 0..{self._n - 1}")
        return ids

    def xyz(self, ids: np.ndarray) -> np.ndarray:
        """(n, 3) world points of ``ids`` (a copy)."""
        return self._xyz[self._check(ids)]

    def __getitem__(self, i: int) -> np.ndarray:
        return self.xyz(np.array([i]))[0]

    def update(self, points: Mapping[int, np.ndarray]) -> None:
        """Move the landmarks of ``points`` (id -> (3,) mm), e.g. after a refinement."""
        if not points:
            return
        ids = self._check(np.fromiter(points.keys(), np.int64, len(points)))
        self._xyz[ids] = np.array(list(points.values()), np.float64).reshape(-1, 3)

    def all(self) -> tuple[np.ndarray, np.ndarray]:
        """Every point (N, 3) mm and colour (N, 3) uint8, in id order (copies)."""
        return self._xyz[: self._n].copy(), self._rgb[: self._n].copy()

    def slice(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Points and colours of ids ``start`` .. ``stop - 1`` (clipped to the map; copies)."""
        i0, i1 = max(0, int(start)), min(self._n, int(stop))
        i1 = max(i0, i1)
        return self._xyz[i0:i1].copy(), self._rgb[i0:i1].copy()
