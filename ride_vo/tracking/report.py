"""What a run reports: ``summary.json`` (with the honest time per stage) and the accuracy
against ground truth."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from ride_vo.errors import RideVOError

# what the numbers in summary.json (and the files beside it) are in
CONVENTIONS = {
    "lengths": "mm (trajectory.txt and keyframes.txt: m, TUM)",
    "times": "s; ms_per_frame and the other *_ms values: ms",
    "poses": "left camera-to-world T_wc; camera x right, y down, z forward",
    "quaternions": "xyzw (TUM order, w last)",
    "pixels": "(x, y) of the rectified left image",
    "features.input_size": "the network input's longest side, px; null: the images' own size "
    "(a native run, or a classical extractor)",
}


def trajectory_accuracy(
    stamps: np.ndarray, poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray
) -> dict[str, Any] | None:
    """ATE (SE(3) and Sim(3) alignment) and RPE of T_wc (mm) against ground truth, via evo.

    RPE translation is also given as % of the distance travelled (per frame pair)."""
    from ride_vo.eval.metrics import trajectory_errors

    out: dict[str, Any] = {}
    try:
        se3 = trajectory_errors(stamps, poses, gt_stamps, gt_poses, align=True, correct_scale=False)
        sim3 = trajectory_errors(stamps, poses, gt_stamps, gt_poses, align=True, correct_scale=True)
    except RideVOError as e:  # no shared timestamps, too few poses: the message says it
        return {"error": str(e)}
    except Exception as e:  # evo's GeometryException on degenerate paths
        return {"error": f"{type(e).__name__}: {e}"}
    gt = se3["gt_mm"]
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    path = float(steps.sum())
    out["n_poses"] = se3["n_poses"]
    out["path_length_mm"] = path
    out["ate_se3_rmse_mm"] = se3["ate_mm"]["rmse"]
    out["ate_sim3_rmse_mm"] = sim3["ate_mm"]["rmse"]
    out["sim3_scale"] = sim3["scale"]
    out["ate_se3_pct_of_path"] = 100.0 * se3["ate_mm"]["rmse"] / path if path > 0 else None
    if "rpe_trans_mm" in se3:
        out["rpe_trans_mm_mean"] = se3["rpe_trans_mm"]["mean"]
        out["rpe_trans_pct"] = (
            100.0 * se3["rpe_trans_mm"]["mean"] / float(steps.mean()) if steps.mean() > 0 else None
        )
        out["rpe_rot_deg_per_frame"] = se3["rpe_rot_deg"]["mean"]
    return out


# stages in data-flow order. read, rectify and features are intake, which runs on a worker
# thread when frames are prefetched; ``overlap`` is then minus the part of it hidden behind
# tracking (the tracking thread's wait for the frame, less the intake's own time)
MAIN_STAGES = (
    "read",
    "rectify",
    "features",
    "overlap",
    "matching",
    "pose",
    "depth",
    "keyframe",
    "refine",
    "record",
    "write",
)


def time_report(frames: list[Any], loop_s: float, setup_s: float) -> dict[str, Any]:
    """Per-stage ms per frame that sum to the run's wall time per frame.

    ``ms_per_frame``: each stage's mean over frames, with ``overlap`` (<= 0: intake time
    hidden behind tracking by the prefetching worker) and ``other`` (the loop's remainder:
    progress display, bookkeeping), so the values sum to ``loop_s`` / frames, the
    measured wall time per frame. ``backend_ms``: per frame, everything but the extractor
    (intake's read and rectify included, the overlap not credited), mean and median."""
    n = max(len(frames), 1)
    stage: dict[str, float] = {}
    backend = []
    for r in frames:
        for k, v in r.times_ms.items():
            stage[k] = stage.get(k, 0.0) + v
        backend.append(sum(v for k, v in r.times_ms.items() if k not in ("features", "overlap")))
    ms = {k: stage[k] / n for k in MAIN_STAGES if k in stage}
    ms.update({k: v / n for k, v in stage.items() if k not in ms})
    wall_ms = loop_s * 1e3 / n
    ms["other"] = wall_ms - sum(ms.values())
    return {
        "ms_per_frame": ms,
        "wall_ms_per_frame": wall_ms,
        "backend_ms": {
            "mean": float(np.mean(backend)) if backend else 0.0,
            "median": float(np.median(backend)) if backend else 0.0,
        },
        "setup_s": setup_s,
    }


def build_summary(t: Any, final: bool) -> dict[str, Any]:
    """summary.json of tracker ``t`` (a :class:`ride_vo.tracking.tracker.Tracker`)."""
    from ride_vo import __version__

    fr = t.frames
    mp = t.map
    n = len(fr)
    loop_s = t.loop_seconds()
    stamps, poses = t.posed()
    inl = np.array(
        [r.inliers for r in fr if r.status == "tracked" or (r.status == "keyframe" and r.inliers)]
    )
    segs = []
    for s in mp.segments:
        seg_frames = [r.index for r in fr if r.segment == s["segment"]]
        segs.append(
            {
                **s,
                "end_frame": max(seg_frames) if seg_frames else s["start_frame"],
                "frames": len(seg_frames),
            }
        )
    depth_cov = [d["with_depth"] / max(d["keypoints"], 1) for d in mp.depth_stats]
    dense_cov = [d["coverage"] for d in mp.depth_stats]
    ba = mp.ba_stats
    timing = time_report(fr, loop_s, t.setup_s)
    out: dict[str, Any] = {
        "ride_vo_version": __version__,
        "conventions": CONVENTIONS,
        "status": t.status if not final else ("finished" if t.status == "running" else t.status),
        "sequence": {
            "name": t.seq.name,
            "path": str(t.seq.path),
            "frames": len(t.seq),
        },
        "features": {
            "name": t.feat_name,
            "requested": t.cfg.features,
            "input_size": t.input_size,
            "max_keypoints": t.cfg.max_keypoints,
            "matcher": t.frontend.match_method,
            "note": t.feat_note,
            "model_file": t.model_file,
            "device": t.device,
            "precision": t.precision or None,
            "alignment": t.alignment or None,
            "onnx_threads": t.onnx_threads or None,
        },
        "frames_processed": n,
        "frames_posed": len(stamps),
        "keyframes": len(mp.keyframes),
        "segments": segs,
        "n_segments": len(segs),
        "tracking_losses": max(0, len(segs) - 1),
        "lost_frames": [{"frame": r.index, "reason": r.reason} for r in fr if r.status == "lost"],
        "skipped_frames": [
            {"frame": r.index, "reason": r.reason} for r in fr if r.status == "skipped"
        ],
        "right_image_errors": list(t.right_image_errors),
        "recoveries_on_older_keyframes": t.frontend.recoveries,
        "pnp_retries": t.frontend.pnp_retries,
        "pose_check_failures": t.check_failures,
        "inliers": {
            "mean": float(inl.mean()) if inl.size else 0.0,
            "median": float(np.median(inl)) if inl.size else 0.0,
            "min": int(inl.min()) if inl.size else 0,
            "max": int(inl.max()) if inl.size else 0,
        },
        "matches_mean": float(np.mean([r.matches for r in fr if r.matches]))
        if any(r.matches for r in fr)
        else 0.0,
        "depth": {
            "source": t.cfg.depth,
            "keypoints_with_depth_mean": float(np.mean(depth_cov)) if depth_cov else 0.0,
            "dense_coverage_mean": float(np.mean(dense_cov)) if dense_cov else 0.0,
        },
        "refinement": {
            "windows": len(ba),
            "mean_error_before_px": float(np.mean([b["before_px"] for b in ba])) if ba else None,
            "mean_error_after_px": float(np.mean([b["after_px"] for b in ba])) if ba else None,
            "mean_iterations": float(np.mean([b["iterations"] for b in ba])) if ba else None,
        },
        "map_points": len(mp.landmarks),
        "recording_error": t.recording_error,
        "error": t.error,
        **timing,
        "pipelined": t.pipeline_depth > 0,
        "elapsed_s": loop_s,
        "fps": n / loop_s if loop_s > 0 else 0.0,
        "config": asdict(t.cfg),
    }
    if final:
        out["accuracy"] = (
            None
            if t.gt is None or len(stamps) < 3
            else trajectory_accuracy(np.array(stamps), np.array(poses), t.gt[0], t.gt[1])
        )
    return out
