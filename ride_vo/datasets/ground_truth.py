"""Ground-truth trajectory files (TUM) and their association with a sequence's frames.

A TUM file holds ``timestamp tx ty tz qx qy qz qw`` rows, camera-to-world (the left
camera), quaternion xyzw. Units: metres, unless the header says ``unit: mm`` (e.g.
``# ... translation unit: mm ...``) or the file stem ends in ``_mm`` (e.g.
``pseudo_gt_frames_001-100_tum_mm.txt``). Returned poses are always ``T_wc`` in mm.

Association to frames:

* by **frame number**, when the header states the timestamp rule
  ``timestamp = (frame_index-K)*S s`` (as the scared_d9_640 pseudo-ground-truth:
  ``(frame_index-1)*0.2 s``): row ``t`` belongs to the frame whose number (the last
  integer in the left image's file name, e.g. ``frame_00017.jpg`` -> 17) is
  ``round(t / S) + K``;
* otherwise by **timestamp**: each frame takes the nearest row within half the median
  frame interval (1 ms for a one-frame sequence). A file none of whose rows matches a
  frame is an ``InputError``.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ride_vo.datasets.conventions import read_tum
from ride_vo.errors import InputError

log = logging.getLogger(__name__)

_rule = re.compile(
    r"timestamp\s*=\s*\(\s*frame[_ ]?(?:index|number)\s*([-+])\s*(\d+)\s*\)\s*\*\s*"
    r"([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*s\b",
    re.IGNORECASE,
)
_rule0 = re.compile(
    r"timestamp\s*=\s*frame[_ ]?(?:index|number)\s*\*\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*s\b",
    re.IGNORECASE,
)
# an endoscope moves within a body cavity (tens of centimetres): a file read in metres whose
# positions reach further than 1 m was most likely written in mm without saying so (a
# warning, not an error)
MAX_PLAUSIBLE_M = 1.0

_unit = re.compile(r"unit\s*[:=]\s*(mm|millimet\w*|m|met\w*)\b", re.IGNORECASE)


@dataclass
class GroundTruth:
    """A trajectory file: ``timestamps`` (N,) s as written, ``T_wc`` (N,4,4) mm, and the
    frame-number rule from its header (``frame_offset`` K, ``frame_step_s`` S) if any."""

    path: Path
    timestamps: np.ndarray
    T_wc: np.ndarray
    unit_mm: bool
    frame_offset: int | None = None
    frame_step_s: float | None = None

    @property
    def has_frame_rule(self) -> bool:
        return self.frame_step_s is not None

    def frame_numbers(self) -> np.ndarray:
        """Frame number of each row by the header's rule (requires ``has_frame_rule``)."""
        assert self.frame_step_s is not None and self.frame_offset is not None
        return np.rint(self.timestamps / self.frame_step_s).astype(int) + self.frame_offset


def read_ground_truth(
    path: str | Path, unit_mm: bool | None = None, role: str | None = None
) -> GroundTruth:
    """Read a TUM ground-truth file; ``unit_mm=None`` infers the unit (module docstring).
    ``role`` (e.g. ``"estimate"`` for a trajectory read the same way) starts every error
    message, the rows' included; without it they say "ground truth"."""
    what = role or "ground truth"
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path}: a folder, not a TUM trajectory file")
    if not path.is_file():
        raise InputError(f"{what} {path}: file not found")
    header = "\n".join(
        line
        for line in path.read_text(errors="replace").splitlines()
        if line.lstrip().startswith("#")
    )
    if unit_mm is None:
        m = _unit.search(header)
        if m:
            unit_mm = m.group(1).lower().startswith("mm") or m.group(1).lower().startswith("milli")
        else:
            unit_mm = path.stem.lower().endswith("_mm")
    try:
        stamps, poses = read_tum(path, unit_mm=unit_mm)
    except InputError as e:  # read_tum's messages start with the path
        if role is None:
            raise
        raise InputError(f"{what} {e}") from None
    if len(stamps) == 0:
        raise InputError(f"{what} {path}: no poses in file")
    t, counts = np.unique(stamps, return_counts=True)
    if (counts > 1).any():  # nothing could say which of them belongs to a frame
        k = int(np.argmax(counts > 1))
        raise InputError(
            f"{what} {path}: {int((counts > 1).sum())} timestamps repeat (e.g. {t[k]:g} s in "
            f"{counts[k]} rows); a TUM file has one pose per time"
        )
    reach_m = float(np.abs(poses[:, :3, 3]).max()) / 1000.0
    if not unit_mm and reach_m > MAX_PLAUSIBLE_M:
        log.warning(
            "%s %s: read in metres (no 'unit: mm' in its header, no _mm in its name), its "
            "positions reach %.0f m; if it is in mm, add '# unit: mm' to its header",
            what,
            path,
            reach_m,
        )
    gt = GroundTruth(path, stamps, poses, bool(unit_mm))
    m = _rule.search(header)
    if m:
        sign = 1 if m.group(1) == "-" else -1
        gt.frame_offset = sign * int(m.group(2))
        gt.frame_step_s = float(m.group(3))
    else:
        m = _rule0.search(header)
        if m:
            gt.frame_offset, gt.frame_step_s = 0, float(m.group(1))
    if gt.frame_step_s is not None and gt.frame_step_s <= 0:
        raise InputError(f"{what} {path}: header's frame interval is not positive")
    return gt


def associate_by_timestamp(gt: GroundTruth, frame_times: np.ndarray) -> dict[int, np.ndarray]:
    """frame index -> T_wc (mm) for frames with a row within half the median frame step."""
    frame_times = np.asarray(frame_times, np.float64)
    if len(frame_times) == 0:
        return {}
    tol = 0.5 * float(np.median(np.diff(frame_times))) if len(frame_times) > 1 else 1e-3
    tol = max(tol, 1e-6)
    order = np.argsort(gt.timestamps)
    ts = gt.timestamps[order]
    j = np.clip(np.searchsorted(ts, frame_times), 1, max(len(ts) - 1, 1))
    out: dict[int, np.ndarray] = {}
    for i, t in enumerate(frame_times):
        cands = [k for k in (j[i] - 1, j[i]) if 0 <= k < len(ts)]
        k = min(cands, key=lambda c: abs(ts[c] - t))
        if abs(ts[k] - t) <= tol:
            out[i] = gt.T_wc[order[k]]
    if not out:
        raise InputError(
            f"ground truth {gt.path}: no timestamp within {tol:.3g} s of a frame "
            f"(frames {frame_times[0]:.3f}..{frame_times[-1]:.3f} s, file "
            f"{ts[0]:.3f}..{ts[-1]:.3f} s)"
        )
    return out


def associate_by_frame_number(gt: GroundTruth, frame_numbers: list[int]) -> dict[int, np.ndarray]:
    """frame index -> T_wc (mm) using the header's frame-number rule."""
    lookup = {int(n): gt.T_wc[k] for k, n in enumerate(gt.frame_numbers())}
    out = {i: lookup[n] for i, n in enumerate(frame_numbers) if n in lookup}
    if not out:
        raise InputError(
            f"ground truth {gt.path}: its frame numbers match none of the sequence's frames"
        )
    return out


def poses_for_frames(
    gt: GroundTruth, frame_numbers: list[int], frame_times: np.ndarray
) -> dict[int, np.ndarray]:
    """frame index -> T_wc (mm): by frame number when the header has a rule, else by time."""
    if gt.has_frame_rule:
        return associate_by_frame_number(gt, frame_numbers)
    return associate_by_timestamp(gt, frame_times)
