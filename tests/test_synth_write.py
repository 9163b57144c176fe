"""Round trips: sequences written by ride_vo.synth read back through the project's readers
with the poses, depth and calibration that were written (SCARED pose direction included)."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest

from ride_vo.cli import main as cli_main
from ride_vo.datasets import open_sequence
from ride_vo.datasets.conventions import SCARED_POSE_CONVENTION
from ride_vo.synth import Scene, SynthConfig
from ride_vo.synth.write import write_sequence

W, H = 96, 80


@pytest.fixture(scope="module")
def rendered():
    cfg = SynthConfig(frames=3, size=(W, H), seed=11, motion="roll", deform="breathing")
    scene = Scene(cfg)
    return cfg, scene, [scene.render(k) for k in range(cfg.frames)]


def _check_calibration(c, scene):
    ref = scene.calibration
    assert tuple(c.image_size) == (W, H)
    assert np.allclose(c.K_left, ref.K_left) and np.allclose(c.K_right, ref.K_right)
    assert np.allclose(c.R, ref.R)
    assert np.allclose(np.ravel(c.T), ref.T)  # mm, x_right = R x_left + T
    assert c.baseline_mm == pytest.approx(4.2)


def test_folder_round_trip(rendered, tmp_path):
    cfg, scene, frames = rendered
    root = write_sequence(cfg, tmp_path / "seq", "folder", scene=scene, frames=iter(frames))
    seq = open_sequence(root)
    assert len(seq) == cfg.frames
    _check_calibration(seq.calibration, scene)
    for f, g in zip(frames, seq):
        assert g.timestamp == pytest.approx(f.timestamp, abs=1e-6)
        assert np.array_equal(g.left, f.left) and np.array_equal(g.right, f.right)  # PNG
        assert np.array_equal(g.depth_mm, f.depth_left, equal_nan=True)  # float32 mm TIFF
        # TUM in metres with 9 decimals -> 1e-6 mm translation, ~1e-9 rotation
        assert np.allclose(g.T_wc, f.T_wc, atol=2e-6)
    # the file itself is TUM camera-to-world in metres
    rows = [
        line.split()
        for line in (root / "groundtruth.txt").read_text().splitlines()
        if line[0] != "#"
    ]
    t_m = np.array([float(v) for v in rows[2][1:4]])
    assert np.allclose(t_m * 1000.0, frames[2].T_wc[:3, 3], atol=1e-5)


def test_folder_jpeg_without_depth(rendered, tmp_path):
    cfg, scene, frames = rendered
    root = write_sequence(
        cfg, tmp_path / "j", "folder", jpeg=True, depth=False, scene=scene, frames=iter(frames)
    )
    assert sorted(p.name for p in (root / "left").iterdir())[0] == "frame_000000.jpg"
    assert not (root / "depth").exists()
    seq = open_sequence(root)
    g = seq[1]
    assert g.depth_mm is None
    assert np.mean(np.abs(g.left.astype(int) - frames[1].left.astype(int))) < 6  # lossy
    assert np.allclose(g.T_wc, frames[1].T_wc, atol=2e-6)


def test_scared_round_trip_and_pose_direction(rendered, tmp_path):
    cfg, scene, frames = rendered
    root = write_sequence(cfg, tmp_path / "s", "scared", scene=scene, frames=iter(frames))
    assert root == tmp_path / "s" / "dataset_synth" / "keyframe_1"
    for name in (
        "Left_Image.png",
        "Right_Image.png",
        "endoscope_calibration.yaml",
        "left_depth_map.tiff",
        "data/rgb.mp4",
        "data/frame_data.tar.gz",
        "data/scene_points.tar.gz",
    ):
        assert (root / name).is_file(), name
    seq = open_sequence(root)
    assert type(seq).__name__ == "ScaredKeyframeSequence"
    assert len(seq) == cfg.frames  # frames of the stacked video
    _check_calibration(seq.calibration, scene)
    assert np.allclose(seq.keyframe_depth(), frames[0].depth_left, atol=1e-4, equal_nan=True)
    for f, g in zip(frames, seq):
        assert np.allclose(g.T_wc, f.T_wc, atol=1e-9)
        assert np.allclose(g.depth_mm, f.depth_left, atol=1e-4, equal_nan=True)
        # mp4v is lossy: close, not equal
        assert np.mean(np.abs(g.left.astype(int) - f.left.astype(int))) < 12
        assert np.mean(np.abs(g.right.astype(int) - f.right.astype(int))) < 12
    assert np.allclose(seq[0].T_wc, np.eye(4), atol=1e-12)  # world = keyframe's left camera

    # the raw camera-pose, read straight from the archive, maps world points INTO the
    # current left camera (the documented default reading "T_cw"): check with geometry
    assert SCARED_POSE_CONVENTION == "T_cw"
    with tarfile.open(root / "data" / "frame_data.tar.gz") as tf:
        names = sorted(m.name for m in tf.getmembers())
        assert names == [f"frame_data{k:06d}.json" for k in range(cfg.frames)]
        data = json.loads(tf.extractfile("frame_data000002.json").read())
    assert set(data) == {"camera-calibration", "camera-pose", "timestamp"}
    assert set(data["camera-calibration"]) == {"KL", "KR", "DL", "DR", "R", "T"}
    assert np.shape(data["camera-calibration"]["T"]) == (3, 1)
    assert np.shape(data["camera-calibration"]["DL"]) == (1, 5)
    M = np.array(data["camera-pose"])
    K = scene.calibration.K_left
    uv = frames[2].uv_left[40, 50].astype(np.float64)
    Xw = scene.surface_point(2, uv[:1], uv[1:])[0]
    Xc = M[:3, :3] @ Xw + M[:3, 3]
    assert K[0, 0] * Xc[0] / Xc[2] + K[0, 2] == pytest.approx(50, abs=0.05)
    assert K[1, 1] * Xc[1] / Xc[2] + K[1, 2] == pytest.approx(40, abs=0.05)

    # the other reading of the same files gives the inverse poses
    other = open_sequence(root, pose_convention="T_wc")
    assert np.allclose(other[2].T_wc, np.linalg.inv(frames[2].T_wc), atol=1e-9)


def test_scene_points_right_half_is_in_the_left_camera(rendered, tmp_path):
    import tifffile

    cfg, scene, frames = rendered
    root = write_sequence(cfg, tmp_path / "s", "scared", scene=scene, frames=iter(frames))
    with tarfile.open(root / "data" / "scene_points.tar.gz") as tf:
        pts = tifffile.imread(io.BytesIO(tf.extractfile("scene_points000001.tiff").read()))
    assert pts.shape == (2 * H, W, 3) and pts.dtype == np.float32
    right = pts[H:]
    c = scene.calibration
    X = right[30, 60].astype(np.float64)  # left-camera coordinates of the right pixel (60, 30)
    Xr = c.R @ X + c.T
    K = c.K_right
    assert K[0, 0] * Xr[0] / Xr[2] + K[0, 2] == pytest.approx(60, abs=0.05)
    assert K[1, 1] * Xr[1] / Xr[2] + K[1, 2] == pytest.approx(30, abs=0.05)
    assert np.allclose(pts[:H, :, 2], frames[1].depth_left, atol=1e-4, equal_nan=True)


def test_frame_data_layout_matches_genuine_scared(rendered, tmp_path, shared_data):
    real_path = shared_data / "scared_d8_frame_data" / "frame_data000000.json"
    if not real_path.is_file():
        pytest.skip(f"{real_path} is absent")
    real = json.loads(real_path.read_text())
    cfg, scene, frames = rendered
    root = write_sequence(
        cfg, tmp_path / "s", "scared", depth=False, scene=scene, frames=iter(frames)
    )
    with tarfile.open(root / "data" / "frame_data.tar.gz") as tf:
        text = tf.extractfile("frame_data000000.json").read().decode()
    ours = json.loads(text)
    assert set(ours) == set(real)
    for k, v in real["camera-calibration"].items():
        assert np.shape(ours["camera-calibration"][k]) == np.shape(v), k
    assert np.shape(ours["camera-pose"]) == np.shape(real["camera-pose"])
    assert isinstance(ours["timestamp"], int)
    assert '"camera-calibration":{' in text  # the genuine file's compact separators


def test_cli_synth_writes_a_readable_sequence(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli_main(["synth", str(out), "--frames", "2", "--size", "48x40", "--seed", "1", "-q"])
    assert rc == 0
    seq = open_sequence(out)
    assert len(seq) == 2 and seq[1].depth_mm is not None and seq[1].T_wc is not None
    assert json.loads((out / "synth.json").read_text())["seed"] == 1


def test_cli_synth_bad_size_is_a_clear_error(tmp_path, capsys):
    rc = cli_main(["synth", str(tmp_path / "x"), "--size", "big"])
    assert rc == 2
    assert "--size" in capsys.readouterr().err


def test_jpeg_quality_0_is_applied_not_taken_for_the_default(rendered, tmp_path):
    cfg, scene, frames = rendered
    size = {}
    for q in (0, 50):
        root = write_sequence(
            cfg, tmp_path / f"q{q}", jpeg=True, jpeg_quality=q, scene=scene, frames=iter(frames)
        )
        size[q] = (root / "left" / "frame_000000.jpg").stat().st_size
    assert size[0] < size[50]
