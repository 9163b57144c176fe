"""The Rerun recording holds the entities the README promises (read back with RrdReader)."""

from __future__ import annotations

import numpy as np
from tracker_scene import make_sequence

from ride_vo.datasets import open_sequence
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
    "/world/trajectory/estimated": ("LineStrips3D:strips",),
    "/world/trajectory/ground_truth": ("LineStrips3D:strips",),
    "/world/map_points": ("Points3D:positions",),
    "/world/keyframes": ("Points3D:positions",),
    "/plots/inliers_and_matches/inliers": ("Scalars:scalars",),
    "/plots/time_ms/features": ("Scalars:scalars",),
    "/plots/time_ms/pose": ("Scalars:scalars",),
}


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
