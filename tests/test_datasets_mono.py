"""Monocular reader: image folders and video files, calibration file or focal_px."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ride_vo.datasets import detect_format, open_sequence
from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import write_calibration_yaml
from ride_vo.datasets.conventions import write_tum
from ride_vo.datasets.mono import MonoSequence
from ride_vo.errors import InputError

W, H = 48, 32


def make_images(folder: Path, n: int = 11) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    imgs = []
    for k in range(n):
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"img_{k}.png"), img)
        imgs.append(img)
    return imgs


def make_video(path: Path, n: int = 6, fps: float = 12.5) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    assert vw.isOpened()
    for k in range(n):
        vw.write(np.full((H, W, 3), 20 + 35 * k, np.uint8))
    vw.release()


def test_image_folder_with_focal(tmp_path):
    imgs = make_images(tmp_path / "seq")
    seq = open_sequence(tmp_path / "seq", focal_px=60.0)
    assert isinstance(seq, MonoSequence) and detect_format(tmp_path / "seq") == "mono"
    assert len(seq) == 11
    np.testing.assert_array_equal(seq.calibration.K_left, [[60, 0, 23.5], [0, 60, 15.5], [0, 0, 1]])
    assert not seq.calibration.is_stereo and seq.calibration.image_size == (W, H)
    np.testing.assert_array_equal(seq[10].left, imgs[10])  # natural order: img_10 is last
    assert seq[10].right is None and seq[10].depth_mm is None
    assert seq[4].timestamp == pytest.approx(4 / 25)
    assert seq.rectification.baseline_mm == 0.0
    assert not seq.has_ground_truth


def test_image_folder_calibration_file_times_and_ground_truth(tmp_path):
    make_images(tmp_path, n=4)
    calib = {"left": {"K": [[55, 0, 24], [0, 56, 16], [0, 0, 1]], "distortion": [0.01, 0, 0, 0, 0]}}
    (tmp_path / "calibration.json").write_text(json.dumps(calib))
    (tmp_path / "times.txt").write_text("0.5\n0.6\n0.7\n0.8\n")
    T = np.stack([np.eye(4)] * 2)
    T[1, :3, 3] = [10.0, 0, 0]
    write_tum(tmp_path / "groundtruth.txt", np.array([0.6, 0.8]), T)
    seq = open_sequence(tmp_path)
    assert seq.calibration.K_left[1, 1] == 56 and seq.calibration.D_left[0] == 0.01
    assert seq[2].timestamp == pytest.approx(0.7)
    np.testing.assert_allclose(seq[3].T_wc, T[1])
    assert seq[0].T_wc is None and seq.has_ground_truth
    # explicit calibration wins over focal_px, which wins over the file found beside
    assert open_sequence(tmp_path, focal_px=70.0).calibration.K_left[0, 0] == 70.0
    st = tmp_path / "stereo.yaml"
    K = np.array([[50.0, 0, 23], [0, 50, 15], [0, 0, 1]])
    write_calibration_yaml(
        st,
        StereoCalibration(
            K, np.zeros(5), (W, H), K, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0])
        ),
    )
    s2 = open_sequence(tmp_path, calibration=st, focal_px=70.0)
    assert s2.calibration.K_left[0, 0] == 50.0 and not s2.calibration.is_stereo


def test_video_with_focal_and_with_calibration_beside(tmp_path):
    v = tmp_path / "clip.mp4"
    make_video(v)
    seq = open_sequence(v, focal_px=40.0)
    assert len(seq) == 6 and seq.calibration.image_size == (W, H)
    assert seq[5].timestamp == pytest.approx(5 / 12.5)  # the video's own rate
    assert open_sequence(v, focal_px=40.0, fps=10)[5].timestamp == pytest.approx(0.5)
    for k in (4, 1):
        assert abs(seq[k].left.astype(float).mean() - (20 + 35 * k)) < 4
    K = np.array([[45.0, 0, 23], [0, 45, 15], [0, 0, 1]])
    write_calibration_yaml(tmp_path / "clip.yaml", StereoCalibration(K, np.zeros(5), (W, H)))
    assert open_sequence(v).calibration.K_left[0, 0] == 45.0


def test_mono_bad_inputs(tmp_path):
    make_images(tmp_path / "a", n=3)
    with pytest.raises(InputError, match="needs a calibration file .* or focal_px"):
        open_sequence(tmp_path / "a")
    with pytest.raises(InputError, match="focal_px must be positive"):
        open_sequence(tmp_path / "a", focal_px=-1)
    (tmp_path / "a" / "calibration.json").write_text(
        json.dumps({"left": {"K": [[50, 0, 47], [0, 50, 31], [0, 0, 1]]}})
    )
    with pytest.raises(InputError, match="principal point"):
        open_sequence(tmp_path / "a")  # made for 2x larger images
    data = (tmp_path / "a" / "img_1.png").read_bytes()
    (tmp_path / "a" / "img_1.png").write_bytes(data[:40])
    seq = open_sequence(tmp_path / "a", focal_px=50)
    assert [f.index for f in seq] == [0, 2] and "truncated" in seq.skipped[1]
    (tmp_path / "junk.mp4").write_bytes(b"not a video at all")
    with pytest.raises(InputError, match="junk.mp4"):
        open_sequence(tmp_path / "junk.mp4", focal_px=50)


def test_damaged_video_frame_is_skipped_not_fatal(tmp_path, caplog):
    v = tmp_path / "clip.mp4"
    vw = cv2.VideoWriter(str(v), cv2.VideoWriter_fourcc(*"mp4v"), 25, (64, 96))
    rng = np.random.default_rng(0)
    for _ in range(10):
        vw.write(rng.integers(0, 255, (96, 64, 3), dtype=np.uint8))
    vw.release()
    data = bytearray(v.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 3000] = bytes(3000)  # zero a stretch inside the frame data
    v.write_bytes(bytes(data))
    seq = open_sequence(v, focal_px=50)
    assert len(seq) == 10
    good = [f.index for f in seq]
    assert seq.skipped and "does not decode" in next(iter(seq.skipped.values()))
    assert sorted(good + list(seq.skipped)) == list(range(10)) and len(good) >= 5
    assert "skipped" in caplog.text


@pytest.mark.shared_data
def test_real_laparoscopy_frames_and_video(shared_data: Path):
    d = shared_data / "laparoscopy_cholecystectomy"
    if not d.is_dir():
        pytest.skip(f"{d} is absent")
    seq = open_sequence(d / "frames_320x240", focal_px=300.0)
    assert len(seq) == 20 and seq.calibration.image_size == (320, 240)
    assert seq[19].meta["source"].endswith("frame_19.png")
    vid = open_sequence(d / "endo.mp4", focal_px=900.0)
    assert len(vid) == 250 and vid.calibration.image_size == (1280, 720)
    assert vid[1].timestamp == pytest.approx(1 / 25)


def test_loose_scared_frame_data_files_are_not_taken_for_a_monocular_folder(tmp_path):
    import cv2
    import numpy as np
    import pytest

    from ride_vo.errors import InputError

    (tmp_path / "frame_data000000.json").write_text("{}")
    cv2.imwrite(str(tmp_path / "frame_data000000_left.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(InputError, match="loose SCARED frame_data files"):
        detect_format(tmp_path)
