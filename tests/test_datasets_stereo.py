"""Stereo-folder reader on tiny self-made folders, plus the real scared_d9_640 folder."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from tracker_scene import break_png_pixels

from ride_vo.datasets import open_sequence
from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import write_calibration_yaml
from ride_vo.datasets.conventions import write_tum
from ride_vo.datasets.images import PendingImage, header_size
from ride_vo.datasets.stereo_folder import StereoFolderSequence
from ride_vo.errors import InputError

W, H = 64, 48


def tiny_calib(size=(W, H)) -> StereoCalibration:
    K = np.array([[80.0, 0, size[0] / 2 - 0.5], [0, 80.0, size[1] / 2 - 0.5], [0, 0, 1]])
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        image_size=size,
        K_right=K.copy(),
        D_right=np.zeros(5),
        R=np.eye(3),
        T=np.array([-4.0, 0.0, 0.0]),
    )


def pose(k: int) -> np.ndarray:
    """A made-up camera-to-world pose (mm) for frame k."""
    a = 0.05 * k
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1 * a, a, -0.5 * a]))[0]
    T[:3, 3] = [1.5 * k, -0.7 * k, 0.3 * k * k]
    return T


def make_folder(root: Path, n: int = 4, ext: str = ".png", calib: bool = True) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    lefts = []
    for k in range(n):
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "left" / f"frame_{k}{ext}"), img)
        cv2.imwrite(str(root / "right" / f"frame_{k}{ext}"), np.roll(img, -3, axis=1))
        lefts.append(img)
    if calib:
        write_calibration_yaml(root / "endoscope_calibration.yaml", tiny_calib())
    return lefts


def test_stereo_folder_reads_frames_calibration_and_timestamps(tmp_path):
    lefts = make_folder(tmp_path, n=12)  # frame_2 must sort before frame_10
    seq = open_sequence(tmp_path)
    assert isinstance(seq, StereoFolderSequence)
    assert len(seq) == 12
    assert seq.calibration.image_size == (W, H)
    assert seq.calibration.baseline_mm == pytest.approx(4.0)
    for k in (0, 2, 10):
        f = seq[k]
        assert f.index == k and f.ok
        np.testing.assert_array_equal(f.left, lefts[k])
        np.testing.assert_array_equal(f.right, np.roll(lefts[k], -3, axis=1))
        assert f.timestamp == pytest.approx(k / 25.0)
        assert f.depth_mm is None and f.T_wc is None
    assert not seq.has_ground_truth and seq.ground_truth() is None
    assert [f.index for f in seq] == list(range(12))
    assert open_sequence(tmp_path, fps=10)[3].timestamp == pytest.approx(0.3)
    (tmp_path / "fps.txt").write_text("5\n")
    assert open_sequence(tmp_path)[3].timestamp == pytest.approx(0.6)
    assert open_sequence(tmp_path, fps=10)[3].timestamp == pytest.approx(0.3)
    (tmp_path / "fps.txt").unlink()
    rect = seq.rectification
    assert rect is seq.rectification  # computed once
    assert rect.baseline_mm == pytest.approx(4.0, abs=1e-6)


def test_stereo_folder_times_ground_truth_and_depth(tmp_path):
    make_folder(tmp_path, n=5)
    times = np.array([10.0, 10.04, 10.08, 10.12, 10.16])
    (tmp_path / "times.txt").write_text("# seconds\n" + "\n".join(f"{t:.3f}" for t in times))
    # ground truth for frames 1..3 only, TUM in metres
    write_tum(
        tmp_path / "groundtruth.txt", times[1:4] + 0.001, np.stack([pose(k) for k in (1, 2, 3)])
    )
    depth = np.full((H, W), 42.5, np.float32)
    depth[0, 0] = np.nan
    import tifffile

    (tmp_path / "depth").mkdir()
    tifffile.imwrite(tmp_path / "depth" / "frame_2.tiff", depth)
    png = np.full((H, W), 5000, np.uint16)
    png[1, 1] = 0
    cv2.imwrite(str(tmp_path / "depth" / "frame_3.png"), png)
    (tmp_path / "depth" / "scale.txt").write_text("0.02\n")

    seq = open_sequence(tmp_path)
    assert seq[4].timestamp == pytest.approx(10.16)
    assert seq.has_ground_truth
    t, T = seq.ground_truth()
    np.testing.assert_allclose(t, times[1:4])
    for k in (1, 2, 3):
        np.testing.assert_allclose(seq[k].T_wc, pose(k), atol=1e-5)  # mm, from metres
    assert seq[0].T_wc is None and seq[4].T_wc is None
    np.testing.assert_allclose(T[0], pose(1), atol=1e-5)
    d2 = seq[2].depth_mm
    assert d2.dtype == np.float32 and np.isnan(d2[0, 0]) and d2[5, 5] == pytest.approx(42.5)
    d3 = seq[3].depth_mm
    assert d3[5, 5] == pytest.approx(100.0) and np.isnan(d3[1, 1])
    assert seq[1].depth_mm is None
    # rectify_frame: identity rig (same K, R = I, no distortion) up to the alpha=0 zoom
    rf = seq.rectification.rectify_frame(seq[2])
    assert rf.meta["rectified"] and rf.left.shape == (H, W, 3) and rf.right.shape == (H, W, 3)
    assert np.nanmedian(rf.depth_mm) == pytest.approx(42.5, rel=1e-5)
    np.testing.assert_allclose(rf.T_wc, seq[2].T_wc)


def test_explicit_ground_truth_in_mm_with_frame_rule(tmp_path):
    make_folder(tmp_path, n=6)
    header = "pose = LEFT camera-to-world; translation unit: mm; timestamp = (frame_index-1)*0.2 s (5 fps)"
    # file names are frame_0..frame_5 -> frame numbers 0..5; rows for frame numbers 1..3
    write_tum(
        tmp_path / "gt_mm.txt",
        np.array([0.0, 0.2, 0.4]),
        np.stack([pose(k) for k in (1, 2, 3)]),
        unit_mm=True,
        header=header,
    )
    seq = open_sequence(tmp_path, ground_truth=tmp_path / "gt_mm.txt")
    assert [i for i in range(6) if seq[i].T_wc is not None] == [1, 2, 3]
    np.testing.assert_allclose(seq[2].T_wc, pose(2), atol=1e-6)
    assert seq[1].timestamp == pytest.approx(0.0) and seq[3].timestamp == pytest.approx(0.4)


def test_left_right_count_mismatch(tmp_path):
    make_folder(tmp_path, n=3)
    (tmp_path / "right" / "frame_2.png").unlink()
    with pytest.raises(InputError, match="left/ has 3 images but right/ has 2"):
        open_sequence(tmp_path)


def test_missing_and_unparsable_calibration(tmp_path):
    make_folder(tmp_path, n=2, calib=False)
    with pytest.raises(InputError, match="no calibration file"):
        open_sequence(tmp_path)
    bad = tmp_path / "endoscope_calibration.yaml"
    bad.write_text("%YAML:1.0\n---\nM1: [ this is : not { valid\n")
    with pytest.raises(InputError, match=r"endoscope_calibration\.yaml"):
        open_sequence(tmp_path)
    bad.write_text("%YAML:1.0\n---\nD1: [1, 2]\n")
    with pytest.raises(InputError, match="missing key 'M1'"):
        open_sequence(tmp_path)
    bad.unlink()
    (tmp_path / "calibration.json").write_text("{ not json")
    with pytest.raises(InputError, match=r"calibration\.json: not valid JSON"):
        open_sequence(tmp_path)


def test_calibration_image_size_mismatch(tmp_path):
    make_folder(tmp_path, n=2, calib=False)
    write_calibration_yaml(tmp_path / "endoscope_calibration.yaml", tiny_calib(size=(2 * W, 2 * H)))
    with pytest.raises(InputError, match=f"image size {2 * W}x{2 * H} does not match the {W}x{H}"):
        open_sequence(tmp_path)
    # no size in the file, but a principal point made for 2x larger images
    c = tiny_calib(size=(2 * W, 2 * H))
    c.image_size = (0, 0)
    write_calibration_yaml(tmp_path / "endoscope_calibration.yaml", c)
    with pytest.raises(InputError, match="principal point"):
        open_sequence(tmp_path)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_truncated_image_is_skipped_and_recorded(tmp_path, caplog, ext):
    make_folder(tmp_path, n=4, ext=ext)
    f = tmp_path / "left" / f"frame_2{ext}"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    seq = open_sequence(tmp_path)
    with caplog.at_level(logging.WARNING):
        frames = list(seq)
    assert [fr.index for fr in frames] == [0, 1, 3]
    assert 2 in seq.skipped and "truncated" in seq.skipped[2]
    assert "frame 2 skipped" in caplog.text
    bad = seq[2]
    assert not bad.ok and bad.left is None and "truncated" in bad.meta["error"]


def test_unreadable_first_image_and_all_unreadable(tmp_path):
    make_folder(tmp_path, n=3)
    (tmp_path / "left" / "frame_0.png").write_bytes(b"garbage")
    seq = open_sequence(tmp_path)  # size taken from the first readable image
    assert not seq[0].ok and "not a decodable image" in seq[0].meta["error"]
    for k in (1, 2):
        (tmp_path / "left" / f"frame_{k}.png").write_bytes(b"")
    with pytest.raises(InputError, match="no readable image"):
        open_sequence(tmp_path)


def test_path_matching_no_format(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(InputError, match="matches no known sequence format: expected"):
        open_sequence(tmp_path)
    with pytest.raises(InputError, match="matches no known sequence format"):
        open_sequence(tmp_path / "notes.txt")
    with pytest.raises(InputError, match="no such file"):
        open_sequence(tmp_path / "absent")
    (tmp_path / "left").mkdir()
    with pytest.raises(InputError, match="no right/"):
        open_sequence(tmp_path)


# ---- the right image read without decoding (the tracker's intake) --------------------------


def _with_exif(jpeg: bytes) -> bytes:
    """The JPEG with an (empty) APP1 Exif segment after SOI."""
    body = b"Exif\x00\x00" + b"\x00" * 8
    return jpeg[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[2:]


def test_header_size_reads_jpeg_and_png_headers_only():
    img = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    progressive = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    png = cv2.imencode(".png", img)[1].tobytes()
    for data in (jpg, progressive, png):
        assert header_size(data) == (W, H)
        assert header_size(data[:700]) == (W, H)  # the header alone is enough
    gray = cv2.imencode(".png", img[..., 0])[1].tobytes()
    assert header_size(gray) == (W, H)
    # other formats, garbage, a cut header, a JPEG with EXIF (may rotate): not known
    for data in (cv2.imencode(".bmp", img)[1].tobytes(), b"garbage", b"", jpg[:10], png[:20]):
        assert header_size(data) is None
    assert header_size(_with_exif(jpg)) is None
    assert cv2.imdecode(np.frombuffer(_with_exif(jpg), np.uint8), cv2.IMREAD_COLOR).shape == (
        H,
        W,
        3,
    )


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_deferred_right_image_decodes_to_the_same_frame(tmp_path, ext):
    make_folder(tmp_path, n=3, ext=ext)
    seq = open_sequence(tmp_path)
    for k in range(3):
        eager, lazy = seq[k], seq.load(k, defer_right=True)
        assert lazy.ok and lazy.right is None and lazy.right_pending is not None
        right, why = lazy.right_pending.decode()
        assert why is None
        np.testing.assert_array_equal(right, eager.right)
        np.testing.assert_array_equal(lazy.left, eager.left)
        assert right.dtype == eager.right.dtype
        assert (lazy.index, lazy.timestamp, lazy.meta) == (eager.index, eager.timestamp, eager.meta)
    assert seq.load(1).right is not None  # without defer_right: seq[i]
    with pytest.raises(IndexError):
        seq.load(3, defer_right=True)


def test_deferred_right_keeps_the_up_front_checks_and_their_messages(tmp_path):
    make_folder(tmp_path, n=6)
    right = tmp_path / "right"
    (right / "frame_1.png").write_bytes(b"")  # empty
    data = (right / "frame_2.png").read_bytes()
    (right / "frame_2.png").write_bytes(data[: len(data) // 2])  # truncated
    cv2.imwrite(str(right / "frame_3.png"), np.full((10, 12), 128, np.uint8))  # wrong size
    (right / "frame_4.png").write_text("not an image\n")  # no header: decoded now
    expected = {
        1: "empty file",
        2: "truncated image file",
        3: "image is 12x10, calibration 64x48",
        4: "not a decodable image",
        5: "cannot read (No such file or directory)",
    }
    eager = open_sequence(tmp_path)
    lazy = open_sequence(tmp_path)
    (right / "frame_5.png").unlink()  # gone since the folder was listed
    for k, what in expected.items():
        a, b = eager[k], lazy.load(k, defer_right=True)
        assert not b.ok and b.left is None and b.right_pending is None
        assert b.meta["error"] == a.meta["error"], k  # today's message, word for word
        assert f"frame_{k}.png" in b.meta["error"] and what in b.meta["error"]
    assert lazy.skipped == eager.skipped
    assert lazy.load(0, defer_right=True).ok


def test_a_right_image_that_only_a_decode_finds_bad_says_why(tmp_path):
    make_folder(tmp_path, n=2)
    f = tmp_path / "right" / "frame_1.png"
    break_png_pixels(f)
    seq = open_sequence(tmp_path)
    eager = seq[1]
    assert not eager.ok and "not a decodable image" in eager.meta["error"]
    lazy = seq.load(1, defer_right=True)  # its header is fine: the decode is deferred
    assert lazy.ok and lazy.right_pending is not None
    img, why = lazy.right_pending.decode()
    assert img is None and why == eager.meta["error"] == f"{f}: not a decodable image"
    # a decoded size other than the header's is reported as an eager read reports it
    ok = seq.load(0, defer_right=True).right_pending
    img, why = PendingImage(ok.path, ok.data, (W + 1, H)).decode()
    assert img is None and why == f"{ok.path}: image is {W}x{H}, calibration {W + 1}x{H}"


def test_a_right_jpeg_with_exif_is_decoded_up_front(tmp_path):
    make_folder(tmp_path, n=2, ext=".jpg")
    f = tmp_path / "right" / "frame_1.jpg"
    f.write_bytes(_with_exif(f.read_bytes()))
    seq = open_sequence(tmp_path)
    lazy = seq.load(1, defer_right=True)
    assert lazy.ok and lazy.right_pending is None
    np.testing.assert_array_equal(lazy.right, seq[1].right)


# ---- real data ---------------------------------------------------------------------------


@pytest.mark.shared_data
def test_scared_d9_loads_and_rectifies(scared_d9: Path):
    seq = open_sequence(scared_d9)
    assert len(seq) == 191
    assert seq.calibration.image_size == (640, 512)
    rect = seq.rectification
    assert rect.baseline_mm == pytest.approx(4.13, abs=0.05)
    f = seq[50]
    left, right = rect.rectify_pair(f.left, f.right)
    g1 = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    g2 = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create(nfeatures=1500)
    k1, d1 = sift.detectAndCompute(g1, None)
    k2, d2 = sift.detectAndCompute(g2, None)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in pairs if m.distance < 0.7 * n.distance]
    assert len(good) > 100
    dy = np.array([k1[m.queryIdx].pt[1] - k2[m.trainIdx].pt[1] for m in good])
    dx = np.array([k1[m.queryIdx].pt[0] - k2[m.trainIdx].pt[0] for m in good])
    assert np.median(np.abs(dy)) < 1.0
    assert np.median(dx) > 0  # left sees points further right: positive disparity
    # the folder states 5 fps (EXTRACTION_INFO.txt): frame_0000n.jpg at (n - 1) * 0.2 s
    assert seq[1].timestamp == pytest.approx(0.2) and seq[190].timestamp == pytest.approx(38.0)
    # its right JPEGs are deferred by their header and decode to the same image
    lazy = seq.load(50, defer_right=True)
    assert lazy.right is None and lazy.right_pending is not None
    np.testing.assert_array_equal(lazy.right_pending.decode()[0], f.right)


@pytest.mark.shared_data
def test_scared_d9_pseudo_ground_truth_frames_1_to_100(scared_d9: Path):
    gt_file = scared_d9 / "pseudo_gt_frames_001-100_tum_mm.txt"
    seq = open_sequence(scared_d9, ground_truth=gt_file)
    assert seq.has_ground_truth
    with_pose = [i for i in range(len(seq)) if seq.poses.get(i) is not None]
    assert with_pose == list(range(100))  # frame_00001 .. frame_00100
    t, T = seq.ground_truth()
    assert len(t) == 100 and t[0] == 0.0 and t[99] == pytest.approx(19.8)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-9)  # world = left camera of frame 1
    # second row of the file: 0.2 s, translation (mm) 0.861357390 0.523347639 -0.061765464
    np.testing.assert_allclose(T[1][:3, 3], [0.861357390, 0.523347639, -0.061765464], atol=1e-9)
    assert seq[1].timestamp == pytest.approx(0.2)
    assert seq[150].T_wc is None
