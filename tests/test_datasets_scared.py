"""SCARED keyframe reader on fake keyframe folders built here, and the genuine d8 frame_data."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from ride_vo.datasets import open_sequence
from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import write_calibration_yaml
from ride_vo.datasets.conventions import SCARED_POSE_CONVENTION, encode_scared_pose
from ride_vo.datasets.scared import (
    ScaredKeyframeSequence,
    depth_from_points,
    frame_data_dict,
    read_frame_data,
    write_frame_data,
)
from ride_vo.errors import InputError

W, H = 64, 48  # one eye; the stacked video is W x 2H


def calib() -> StereoCalibration:
    K1 = np.array([[70.0, 0, 31.0], [0, 70.5, 23.0], [0, 0, 1]])
    K2 = np.array([[70.2, 0, 33.0], [0, 70.1, 24.0], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.001, -0.002, 0.0005]))[0]
    return StereoCalibration(
        K1,
        np.array([0.01, -0.02, 0.0, 0.0, 0.001]),
        (0, 0),  # SCARED yaml files carry no image size
        K2,
        np.array([0.005, -0.01, 0.0, 0.0, 0.0]),
        R,
        np.array([-4.3, 0.03, -0.001]),
    )


def truth_pose(k: int) -> np.ndarray:
    """The camera-to-world pose (mm) we choose for frame k; world = keyframe camera."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.02 * k, -0.03 * k, 0.01 * k]))[0]
    T[:3, 3] = [0.8 * k, -0.5 * k, 1.2 * k]
    return T


def frame_data_json(c: StereoCalibration, camera_pose: np.ndarray, k: int) -> bytes:
    """A frame_data file in SCARED's exact layout (D as [[...]], T as [[x],[y],[z]])."""
    d = {
        "camera-calibration": {
            "DL": [c.D_left.tolist()],
            "DR": [c.D_right.tolist()],
            "KL": c.K_left.tolist(),
            "KR": c.K_right.tolist(),
            "R": c.R.tolist(),
            "T": [[v] for v in c.T.tolist()],
        },
        "camera-pose": camera_pose.tolist(),
        "timestamp": 1566350071557156 + 40000 * k,
    }
    return json.dumps(d, indent=4).encode()


def stereo_images(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Left bright with a moving square, right dark: easy to tell apart after mp4v."""
    left = np.full((H, W, 3), 200, np.uint8)
    right = np.full((H, W, 3), 40, np.uint8)
    x = 4 + 4 * k
    left[10:26, x : x + 16] = 20
    return left, right


def make_tar(path: Path, files: dict[str, bytes]) -> None:
    with tarfile.open(path, "w:gz") as tf:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))


def tiff_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="rgb")
    return buf.getvalue()


def scene_points(k: int) -> np.ndarray:
    """2H x W x 3 XYZ (mm): left half (top) has Z = 50 + k, right half Z = 999; a hole of 0."""
    xyz = np.zeros((2 * H, W, 3), np.float32)
    xyz[:H, :, 0], xyz[:H, :, 1], xyz[:H, :, 2] = 1.0, 2.0, 50.0 + k
    xyz[H:, :, 2] = 999.0
    xyz[:5, :5] = 0.0
    return xyz


def make_scared(
    root: Path,
    n: int = 5,
    convention: str = SCARED_POSE_CONVENTION,
    frame_data: str | None = "tar",
    scene: str | None = "tar",
    video: bool = True,
    yaml: bool = True,
    scene_frames: tuple[int, ...] = (1, 2, 3),
) -> Path:
    root.mkdir(parents=True)
    (root / "data").mkdir()
    c = calib()
    if yaml:
        write_calibration_yaml(root / "endoscope_calibration.yaml", c)
    l0, r0 = stereo_images(0)
    cv2.imwrite(str(root / "Left_Image.png"), l0)
    cv2.imwrite(str(root / "Right_Image.png"), r0)
    kd = np.zeros((H, W, 3), np.float32)
    kd[..., 2] = 40.0
    kd[0, 0] = np.nan
    tifffile.imwrite(root / "left_depth_map.tiff", kd, photometric="rgb")
    if video:
        vw = cv2.VideoWriter(
            str(root / "data" / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, (W, 2 * H)
        )
        assert vw.isOpened()
        for k in range(n):
            vw.write(np.vstack(stereo_images(k)))
        vw.release()
    fd = {
        f"frame_data{k:06d}.json": frame_data_json(
            c, encode_scared_pose(truth_pose(k), convention), k
        )
        for k in range(n)
    }
    if frame_data == "tar":
        make_tar(root / "data" / "frame_data.tar.gz", {f"frame_data/{k}": v for k, v in fd.items()})
    elif frame_data == "dir":
        (root / "data" / "frame_data").mkdir()
        for k, v in fd.items():
            (root / "data" / "frame_data" / k).write_bytes(v)
    sp = {f"scene_points{k:06d}.tiff": tiff_bytes(scene_points(k)) for k in scene_frames}
    if scene == "tar":
        make_tar(root / "data" / "scene_points.tar.gz", sp)
    elif scene == "dir":
        (root / "data" / "scene_points").mkdir()
        for k, v in sp.items():
            (root / "data" / "scene_points" / k).write_bytes(v)
    return root


def listing(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize("convention", ["T_cw", "T_wc"])
def test_pose_convention_round_trip(tmp_path, convention):
    root = make_scared(tmp_path / "dataset_1" / "keyframe_1", convention=convention)
    before = listing(root)
    seq = open_sequence(root, pose_convention=convention)
    assert isinstance(seq, ScaredKeyframeSequence)
    assert len(seq) == 5 and seq.has_ground_truth
    for k in range(5):
        np.testing.assert_allclose(seq[k].T_wc, truth_pose(k), atol=1e-12)
    t, T = seq.ground_truth()
    np.testing.assert_allclose(t, np.arange(5) / 25.0)
    np.testing.assert_allclose(T, np.stack([truth_pose(k) for k in range(5)]), atol=1e-12)
    # the other reading gives the inverse: the option matters
    other = "T_wc" if convention == "T_cw" else "T_cw"
    wrong = open_sequence(root, pose_convention=other)
    np.testing.assert_allclose(wrong[3].T_wc, np.linalg.inv(truth_pose(3)), atol=1e-12)
    assert listing(root) == before  # archives were read in memory, nothing unpacked


def test_default_convention_means_world_to_camera(tmp_path):
    """camera-pose written by hand as the map world (keyframe camera) -> camera k."""
    root = make_scared(tmp_path / "kf", frame_data=None, scene=None)
    (root / "data" / "frame_data").mkdir()
    c = calib()
    for k in range(5):
        M = np.linalg.inv(truth_pose(k))  # X_cam_k = M @ X_world
        (root / "data" / "frame_data" / f"frame_data{k:06d}.json").write_bytes(
            frame_data_json(c, M, k)
        )
    seq = open_sequence(root)
    assert SCARED_POSE_CONVENTION == "T_cw"
    np.testing.assert_allclose(seq[4].T_wc, truth_pose(4), atol=1e-12)
    X_w = np.array([3.0, -2.0, 60.0, 1.0])
    X_c = np.linalg.inv(seq[4].T_wc) @ X_w
    np.testing.assert_allclose(X_c, np.linalg.inv(truth_pose(4)) @ X_w)
    with pytest.raises(InputError, match="pose_convention"):
        open_sequence(root, pose_convention="sideways")


def test_video_split_calibration_and_frame_meta(tmp_path):
    root = make_scared(tmp_path / "kf")
    seq = open_sequence(root)
    assert seq.calibration.image_size == (W, H)
    np.testing.assert_allclose(seq.calibration.K_left, calib().K_left)
    for k in (0, 3, 1):  # includes a backward seek
        f = seq[k]
        left, right = stereo_images(k)
        assert f.left.shape == (H, W, 3) and f.right.shape == (H, W, 3)
        assert np.abs(f.left.astype(int) - left).mean() < 8  # mp4v is lossy
        assert np.abs(f.right.astype(int) - right).mean() < 8
        assert f.meta["frame_data_timestamp_us"] == 1566350071557156 + 40000 * k
        fc = f.meta["frame_calibration"]
        np.testing.assert_allclose(fc.T, calib().T)
    rect = seq.rectification
    assert rect.baseline_mm == pytest.approx(np.linalg.norm(calib().T), rel=1e-9)


def test_depth_from_scene_points_and_keyframe(tmp_path):
    for mode in ("tar", "dir"):
        root = make_scared(tmp_path / mode, scene=mode, frame_data="dir")
        seq = open_sequence(root)
        d0 = seq[0].depth_mm  # no scene_points000000: keyframe depth map (Z channel)
        assert seq[0].meta["depth_source"] == "keyframe"
        assert d0[10, 10] == pytest.approx(40.0) and np.isnan(d0[0, 0])
        for k in (1, 3, 2):
            d = seq[k].depth_mm
            assert d.shape == (H, W) and d.dtype == np.float32
            assert d[20, 30] == pytest.approx(50.0 + k)  # top (left) half, Z channel
            assert np.isnan(d[2, 2])  # 0 = unknown -> NaN
        assert seq[4].depth_mm is None


def test_keyframe_only_and_calibration_from_frame_data(tmp_path):
    root = make_scared(tmp_path / "kf", video=False, scene=None, yaml=False, frame_data="tar")
    seq = open_sequence(root)
    assert len(seq) == 1
    f = seq[0]
    np.testing.assert_array_equal(f.left, stereo_images(0)[0])
    np.testing.assert_allclose(seq.calibration.K_right, calib().K_right)
    assert seq.calibration.image_size == (W, H)
    np.testing.assert_allclose(f.T_wc, truth_pose(0), atol=1e-12)


def test_point_cloud_depth(tmp_path):
    c = calib()
    c.image_size = (W, H)
    # points straight down known pixels (zero distortion for the check)
    c.D_left = np.zeros(5)
    pts = np.array([[0.0, 0.0, 50.0], [0.0, 0.0, 70.0], [10 * 50 / 70.0, 0.0, 50.0]])
    d = depth_from_points(pts, c)
    u0, v0 = round(c.K_left[0, 2]), round(c.K_left[1, 2])
    assert d[v0, u0] == pytest.approx(50.0)  # nearest of the two points on the same ray
    assert d[v0, u0 + 10] == pytest.approx(50.0)
    assert np.isfinite(d).sum() == 2
    root = make_scared(tmp_path / "kf", scene=None)
    (root / "left_depth_map.tiff").unlink()
    lines = [f"v {x} {y} {z}" for x, y, z in pts] + ["f 1 2 3"]
    (root / "point_cloud.obj").write_text("\n".join(lines) + "\n")
    seq = open_sequence(root)
    dk = seq[0].depth_mm
    assert np.isfinite(dk).sum() >= 1 and np.nanmin(dk) == pytest.approx(50.0)


def test_bad_scared_inputs(tmp_path):
    root = make_scared(tmp_path / "kf", scene=None)
    (root / "data" / "frame_data.tar.gz").write_bytes(b"\x1f\x8b not really gzip")
    with pytest.raises(InputError, match=r"frame_data\.tar\.gz: cannot read archive"):
        open_sequence(root)
    root3 = make_scared(tmp_path / "kf3", video=False, scene=None)
    (root3 / "data" / "rgb.mp4").mkdir()  # not quietly the keyframe pair alone
    with pytest.raises(InputError, match=r"rgb\.mp4: not a video file"):
        open_sequence(root3)
    root2 = make_scared(tmp_path / "kf2", scene=None, yaml=False)
    c = calib()
    c.image_size = (2 * W, 2 * H)
    write_calibration_yaml(root2 / "endoscope_calibration.yaml", c)
    with pytest.raises(InputError, match=f"image size {2 * W}x{2 * H} does not match"):
        open_sequence(root2)
    ds = tmp_path / "dataset_3"
    make_scared(ds / "keyframe_2", scene=None)
    with pytest.raises(InputError, match="SCARED dataset folder: open one keyframe folder"):
        open_sequence(ds)


def test_read_frame_data_sources_agree(tmp_path):
    c = calib()
    raw = frame_data_json(c, truth_pose(2), 2)
    p = tmp_path / "frame_data000002.json"
    p.write_bytes(raw)
    a = read_frame_data(p)
    b = read_frame_data(raw)
    d = read_frame_data(json.loads(raw))
    for cal, pose in (a, b, d):
        np.testing.assert_array_equal(pose, truth_pose(2))
        np.testing.assert_array_equal(cal.K_left, c.K_left)
        np.testing.assert_array_equal(cal.T, c.T)
    with pytest.raises(InputError, match="no 'camera-calibration'"):
        read_frame_data(b'{"camera-pose": []}')
    with pytest.raises(InputError, match="not valid JSON"):
        read_frame_data(b"{")


def test_frame_data_writer_matches_scared_layout(tmp_path):
    c = calib()
    hand = json.loads(frame_data_json(c, encode_scared_pose(truth_pose(3), "T_cw"), 3))
    made = frame_data_dict(c, truth_pose(3), "T_cw", timestamp_us=1566350071557156 + 40000 * 3)
    assert made == hand  # same keys, nesting and values as SCARED's files
    write_frame_data(tmp_path / "frame_data000003.json", c, truth_pose(3), "T_wc")
    cal, pose = read_frame_data(tmp_path / "frame_data000003.json")
    np.testing.assert_array_equal(pose, truth_pose(3))
    np.testing.assert_array_equal(cal.R, c.R)


@pytest.mark.shared_data
def test_genuine_d8_frame_data_parses_exactly(shared_data: Path):
    path = shared_data / "scared_d8_frame_data" / "frame_data000000.json"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    data = json.loads(path.read_text())
    cc = data["camera-calibration"]
    c, pose = read_frame_data(path)
    np.testing.assert_array_equal(c.K_left, np.array(cc["KL"]))
    np.testing.assert_array_equal(c.K_right, np.array(cc["KR"]))
    np.testing.assert_array_equal(c.D_left, np.array(cc["DL"]).ravel())
    np.testing.assert_array_equal(c.D_right, np.array(cc["DR"]).ravel())
    np.testing.assert_array_equal(c.R, np.array(cc["R"]))
    np.testing.assert_array_equal(c.T, np.array(cc["T"]).ravel())
    np.testing.assert_array_equal(pose, np.array(data["camera-pose"]))
    assert c.T[0] == -4.348184585571289 and c.K_left[0, 0] == 1024.0877685546875
    assert c.baseline_mm == pytest.approx(4.348, abs=0.001)
    # our writer produces the genuine file's structure (keys, nesting, shapes)
    made = frame_data_dict(c, np.eye(4), timestamp_us=data["timestamp"])
    assert made.keys() == data.keys() and made["camera-calibration"].keys() == cc.keys()
    for k in cc:
        assert np.shape(made["camera-calibration"][k]) == np.shape(cc[k]), k
    again = frame_data_dict(c, np.linalg.inv(pose), "T_cw")["camera-pose"]
    np.testing.assert_allclose(again, pose, atol=1e-12)
    # the left image of that frame is 1280x1024: the calibration fits it
    img = cv2.imread(str(shared_data / "scared_d8_frame_data" / "frame_data000000_left.png"))
    if img is not None:
        from ride_vo.datasets.calibration import check_image_size

        assert check_image_size(c, (img.shape[1], img.shape[0]), path).image_size == (1280, 1024)


def test_a_corrupt_archive_is_one_line_and_said_once(tmp_path):
    """A scene_points.tar.gz that does not open: one line (tarfile's ReadError lists every
    compression it tried on lines of its own), raised for the first frame only."""
    from ride_vo.datasets.scared import _ScenePoints

    (tmp_path / "scene_points.tar.gz").write_text("junk\n")
    sp = _ScenePoints(tmp_path)
    with pytest.raises(InputError, match="cannot read archive") as exc:
        sp.get(0)
    assert "\n" not in str(exc.value) and "not a tar archive, or truncated" in str(exc.value)
    assert sp.get(1) is None  # the later frames: no depth, no second error
