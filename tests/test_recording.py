"""The Rerun recording holds the entities the README promises (read back with RrdReader)."""

from __future__ import annotations

import numpy as np
import pytest
from tracker_scene import make_sequence

from ride_vo.datasets import open_sequence
from ride_vo.outputs import read_ply_points
from ride_vo.recording import Recorder, rrd_entities
from ride_vo.tracker import TrackerConfig, track

EXPECTED = {
    "/world/camera": (
        "Pinhole:image_from_camera",
        "Transform3D:quaternion",
        "Transform3D:translation",
    ),
    "/world/camera/image": ("EncodedImage:blob",),
    "/world/camera/image/keypoints": ("Points2D:positions",),
    "/world/camera/image/matches": ("LineStrips2D:strips", "LineStrips2D:colors"),
    "/world/trajectory/estimated/0000": ("LineStrips3D:strips",),
    "/world/trajectory/ground_truth": ("LineStrips3D:strips",),
    "/world/map_points/0000": ("Points3D:positions",),
    "/world/keyframes/0000": ("Points3D:positions",),
    "/plots/inliers_and_matches/inliers": ("Scalars:scalars",),
    "/plots/time_ms/features": ("Scalars:scalars",),
    "/plots/time_ms/pose": ("Scalars:scalars",),
}


def _rows_by_entity(rrd, prefix: str, column: str) -> dict[str, list[tuple[int, list]]]:
    """Every logged value of ``column`` per entity under ``prefix``: [(frame, value)], in
    file order."""
    import rerun.chunk as rc

    out: dict[str, list[tuple[int, list]]] = {}
    for chunk in rc.RrdReader(str(rrd)).stream().to_chunks():
        path = str(chunk.entity_path)
        if path.startswith(prefix):
            batch = chunk.to_record_batch()
            for frame, v in zip(
                batch.column("frame").to_pylist(), batch.column(column).to_pylist()
            ):
                if v is not None:
                    out.setdefault(path, []).append((frame, v))
    return out


def _last_values(rows: dict[str, list[tuple[int, list]]]) -> dict[str, list]:
    """The value each entity holds at the end: its latest frame's (the later row on ties)."""
    return {p: max(enumerate(r), key=lambda t: (t[1][0], t[0]))[1][1] for p, r in rows.items()}


def test_tracker_recording_has_every_entity(tmp_path):
    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    track(open_sequence(root), TrackerConfig(features="orb", max_keypoints=800), tmp_path / "out")
    ents = rrd_entities(tmp_path / "out" / "run.rrd")
    for path, cols in EXPECTED.items():
        assert path in ents, f"{path} missing from {sorted(ents)}"
        for c in cols:
            assert c in ents[path], (path, c, ents[path])
        if not path.startswith("/world/trajectory/ground"):
            assert "frame" in ents[path] or path == "/world/camera", path


def test_recorder_colours_inliers_and_outliers(tmp_path):
    import rerun.chunk as rc

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    rec = Recorder(tmp_path / "r.rrd", K, (64, 48))
    rec.set_frame(0)
    a = np.array([[1.0, 2], [3, 4], [5, 6]])
    rec.log_features(a, a, a + 1, np.array([True, False, True]))
    rec.log_pose(np.eye(4), is_keyframe=True)
    rec.close()
    colors = None
    for chunk in rc.RrdReader(str(tmp_path / "r.rrd")).stream().to_chunks():
        if str(chunk.entity_path) == "/world/camera/image/matches":
            colors = chunk.to_record_batch().column("LineStrips2D:colors").to_pylist()[0]
    assert colors is not None and len(colors) == 3
    assert colors[0] == colors[2] != colors[1]


def test_disabled_recorder_is_a_no_op(tmp_path):
    rec = Recorder(None, np.eye(3), (10, 10))
    rec.set_frame(1)
    rec.log_pose(np.eye(4))
    rec.log_scalars(1, 2, {"a": 1.0})
    rec.close()
    assert list(tmp_path.iterdir()) == []


def test_map_blocks_hold_the_whole_map_once(tmp_path, monkeypatch):
    """The last logged value of every map block, together, is the final map: each point
    once, however many keyframes saw it."""
    import json

    from ride_vo.tracking.observers import RecordingObserver

    monkeypatch.setattr(RecordingObserver, "MAP_BLOCK", 64)  # several blocks on a short run
    root, _ = make_sequence(tmp_path / "seq", n_frames=6)
    track(open_sequence(root), TrackerConfig(features="orb", max_keypoints=800), tmp_path / "out")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    last = _last_values(
        _rows_by_entity(tmp_path / "out" / "run.rrd", "/world/map_points/", "Points3D:positions")
    )
    assert len(last) > 2, sorted(last)
    P = np.concatenate([np.asarray(last[k], np.float64) for k in sorted(last)])
    assert len(P) == summary["map_points"] > 100
    # the refined map as points.ply has it (this sequence's rectification is the identity)
    np.testing.assert_allclose(P, read_ply_points(tmp_path / "out" / "points.ply"), atol=1e-3)


def test_a_recording_that_cannot_open_stops_with_a_warning_and_the_run_goes_on(
    tmp_path, monkeypatch
):
    """The stream opens on a thread; its error reaches the first call, the recording
    observer records why, and every other output of the run is complete."""
    import json

    from ride_vo.datasets.conventions import read_tum

    def fail(self, path, app_id):
        self._open_error = OSError(f"{path}: cannot write")

    monkeypatch.setattr(Recorder, "_open", fail)
    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    res = track(
        open_sequence(root), TrackerConfig(features="orb", max_keypoints=800), tmp_path / "out"
    )
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "cannot write" in summary["recording_error"] == res.summary["recording_error"]
    assert summary["frames_processed"] == summary["frames_posed"] == 4
    assert len(read_tum(tmp_path / "out" / "trajectory.txt")[0]) == 4


def test_an_unused_recorder_that_cannot_open_raises_on_close(tmp_path, monkeypatch):
    def fail(self, path, app_id):
        self._open_error = OSError("no")

    monkeypatch.setattr(Recorder, "_open", fail)
    rec = Recorder(tmp_path / "r.rrd", np.eye(3), (10, 10))
    with pytest.raises(OSError, match="no"):
        rec.close()
    rec.log_pose(np.eye(4))  # disabled from then on: a no-op
    rec.close()


def test_path_and_keyframe_blocks_hold_them_whole_and_each_frame_logs_one(tmp_path, monkeypatch):
    """The estimated path goes in blocks: the last value of every block, joined, is the
    final trajectory, and no frame logs more than one block's positions."""

    from ride_vo import recording
    from ride_vo.datasets.conventions import read_tum

    monkeypatch.setattr(recording, "TRAJECTORY_BLOCK", 2)  # several blocks on a short run
    root, _ = make_sequence(tmp_path / "seq", n_frames=8)
    cfg = TrackerConfig(features="orb", max_keypoints=800, kf_max_frames=2)  # keyframes often
    track(open_sequence(root), cfg, tmp_path / "out")
    rrd = tmp_path / "out" / "run.rrd"
    rows = _rows_by_entity(rrd, "/world/trajectory/estimated/", "LineStrips3D:strips")
    longest = max(len(strips[0]) for r in rows.values() for _, strips in r)
    last = {k: strips[0] for k, strips in _last_values(rows).items()}
    assert len(last) >= 3 and longest <= 3, (sorted(last), longest)
    blocks = [np.asarray(last[k], np.float64) for k in sorted(last)]
    joined = np.concatenate([blocks[0]] + [b[1:] for b in blocks[1:]])  # each starts at the last
    _, T = read_tum(tmp_path / "out" / "trajectory.txt")  # this rectification is the identity
    np.testing.assert_allclose(joined, T[:, :3, 3], atol=1e-3)
    # the keyframes in blocks of the same size, each logged with its first position
    kf_last = _last_values(_rows_by_entity(rrd, "/world/keyframes/", "Points3D:positions"))
    n_kf = sum(len(v) for v in kf_last.values())
    assert len(kf_last) >= 2 and all(len(v) <= 2 for v in kf_last.values())
    assert n_kf == len(read_tum(tmp_path / "out" / "keyframes.txt")[0])
