"""Trajectory accuracy: ATE and RPE (evo) of an estimate against ground truth, and plots.

Inputs (:func:`load_trajectory`): a TUM file (metres, or mm when its header says
``unit: mm`` or its stem ends in ``_mm``), a ``ride-vo run`` output folder (its
``trajectory.txt``, metres; a run folder without one is an InputError saying so), or a
sequence folder that holds ground truth (through
:func:`ride_vo.datasets.open_sequence`). Poses are camera-to-world ``T_wc`` in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ride_vo.errors import InputError


@dataclass
class Trajectory:
    """Timestamps (N,) s and camera-to-world poses (N, 4, 4) mm, with where they came from."""

    stamps: np.ndarray
    T_wc: np.ndarray
    source: str


def load_trajectory(
    path: str | Path, unit_mm: bool | None = None, role: str | None = None
) -> Trajectory:
    """Read a trajectory from a TUM file, a run output folder or a sequence with truth.

    ``role`` (e.g. ``"estimate"``, ``"ground truth"``) starts the error messages, which
    then name the file for what it is."""
    from ride_vo.datasets.ground_truth import read_ground_truth

    path = Path(path)
    if path.is_file():
        gt = read_ground_truth(path, unit_mm, role)
        return Trajectory(gt.timestamps, gt.T_wc, f"TUM file {path}")
    lead = f"{role} " if role else ""
    if path.is_dir():
        from ride_vo.outputs import KEYFRAMES, RECORDING, SUMMARY, TRAJECTORY

        if (path / TRAJECTORY).is_file():
            gt = read_ground_truth(path / TRAJECTORY, unit_mm, role)
            return Trajectory(gt.timestamps, gt.T_wc, f"run output {path / TRAJECTORY}")
        run_files = [n for n in (SUMMARY, KEYFRAMES, RECORDING) if (path / n).is_file()]
        if run_files:  # a `ride-vo run` output folder, not a sequence
            raise InputError(
                f"{lead}{path}: a `ride-vo run` output folder ({', '.join(run_files)}) "
                f"without {TRAJECTORY}: the run wrote no trajectory (stopped before its "
                "first pose, or the file was removed)"
            )
        from ride_vo.datasets import detect_format, open_sequence

        try:
            detect_format(path)
        except InputError as exc:
            raise InputError(
                f"{lead}{path}: no {TRAJECTORY} in it (what a `ride-vo run` output folder "
                f"holds), nor a sequence with ground truth: {exc}"
            ) from None
        seq = open_sequence(path)
        got = seq.ground_truth()
        if got is None:
            raise InputError(f"{lead}{path}: sequence has no ground-truth poses")
        stamps, poses = got
        return Trajectory(np.asarray(stamps), np.asarray(poses), f"ground truth of {path}")
    raise InputError(f"{lead}{path}: no such trajectory file or folder")


def check_association(max_diff_s: float, rpe_delta: int) -> None:
    """An InputError unless ``max_diff_s`` (the timestamp tolerance, s) is a positive finite
    number and ``rpe_delta`` (the RPE step, frames) an integer >= 1."""
    import math

    if not (math.isfinite(max_diff_s) and max_diff_s > 0):
        raise InputError(
            f"--max-diff {max_diff_s}: must be positive and finite (seconds of timestamp "
            "difference)"
        )
    if int(rpe_delta) != rpe_delta or rpe_delta < 1:
        raise InputError(f"--rpe-delta {rpe_delta}: must be >= 1 (frames)")


def evaluate_trajectory(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    max_diff_s: float = 0.01,
    rpe_delta: int = 1,
) -> dict:
    """ATE / RPE of ``est`` against ``gt``; ``align`` in ``se3`` (stereo, metric), ``sim3``
    (monocular: also scale) or ``none``. See :func:`ride_vo.eval.metrics.trajectory_errors`."""
    from ride_vo.eval.metrics import trajectory_errors

    align = align.lower()
    if align not in ("se3", "sim3", "none"):
        raise InputError(f"--align {align}: choose se3, sim3 or none")
    check_association(max_diff_s, rpe_delta)
    return trajectory_errors(
        est.stamps,
        est.T_wc,
        gt.stamps,
        gt.T_wc,
        align=align != "none",
        correct_scale=align == "sim3",
        max_diff_s=max_diff_s,
        rpe_delta=rpe_delta,
    )


def plot_trajectories(result: dict, path: str | Path, title: str = "") -> None:
    """Top view (x-z of the world frame, the first camera's: x right, z forward) and
    per-axis positions over time of the aligned estimate and the ground truth (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt = result["gt_mm"][:, :3, 3]
    est = result["aligned_est_mm"][:, :3, 3]
    t = result["stamps"] - result["stamps"][0]
    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(gt[:, 0], gt[:, 2], "k-", label="ground truth")
    ax.plot(est[:, 0], est[:, 2], "r-", label=f"estimate ({result['align']})")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("top view")
    ax.legend()
    for k, name in enumerate("xyz"):
        a = fig.add_subplot(3, 2, 2 * k + 2)
        a.plot(t, gt[:, k], "k-")
        a.plot(t, est[:, k], "r-")
        a.set_ylabel(f"{name} (mm)")
        if k == 2:
            a.set_xlabel("time (s)")
    ate = result["ate_mm"]["rmse"]
    fig.suptitle(f"{title}  ATE rmse {ate:.3f} mm over {result['n_poses']} poses".strip())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
