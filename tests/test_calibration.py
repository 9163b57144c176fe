"""Calibration files: FileStorage YAML and the JSON layouts, the writer, and the checks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import (
    check_image_size,
    read_calibration,
    write_calibration_yaml,
)
from ride_vo.errors import InputError


def made_up(size=(640, 512)) -> StereoCalibration:
    return StereoCalibration(
        K_left=np.array([[511.7, 0, 297.9], [0, 511.6, 255.3], [0, 0, 1]]),
        D_left=np.array([1e-4, -2e-3, 0, 0, 2.6e-3]),
        image_size=size,
        K_right=np.array([[511.6, 0, 342.9], [0, 511.5, 255.7], [0, 0, 1]]),
        D_right=np.array([4e-4, -2.3e-3, 0, 0, 2.3e-3]),
        R=cv2.Rodrigues(np.array([3e-5, -1.7e-4, -1.9e-5]))[0],
        T=np.array([-4.132, -0.042, -0.0026]),
    )


def assert_same(a: StereoCalibration, b: StereoCalibration, atol=1e-12) -> None:
    for name in ("K_left", "D_left", "K_right", "D_right", "R", "T"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)


def test_yaml_round_trip_readable_by_filestorage(tmp_path):
    c = made_up()
    p = tmp_path / "endoscope_calibration.yaml"
    write_calibration_yaml(p, c)
    back = read_calibration(p)
    assert back.image_size == (640, 512)
    assert_same(back, c)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("M1").mat(), c.K_left)
    np.testing.assert_allclose(fs.getNode("T").mat().ravel(), c.T)
    assert fs.getNode("T").mat().shape == (1, 3)  # SCARED's layout
    assert int(fs.getNode("image_width").real()) == 640
    fs.release()
    # no size written when unknown; the reader takes the caller's
    c.image_size = (0, 0)
    write_calibration_yaml(p, c)
    assert read_calibration(p).image_size == (0, 0)
    assert read_calibration(p, image_size=(320, 256)).image_size == (320, 256)


def test_scared_style_yaml_float_matrices_and_rodrigues(tmp_path):
    text = """%YAML:1.0
---
R: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0.0, 0.1, 0.0 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: f
   data: [ -4.0, 0.0, 0.0 ]
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: f
   data: [ 500, 0, 320, 0, 500, 256, 0, 0, 1 ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: f
   data: [ 0, 0, 0, 0, 0 ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: f
   data: [ 500, 0, 320, 0, 500, 256, 0, 0, 1 ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: f
   data: [ 0, 0, 0, 0, 0 ]
image_size: [ 640, 512 ]
"""
    p = tmp_path / "c.yaml"
    p.write_text(text)
    c = read_calibration(p)
    np.testing.assert_allclose(c.R, cv2.Rodrigues(np.array([0.0, 0.1, 0.0]))[0], atol=1e-12)
    assert c.T.shape == (3,) and c.baseline_mm == pytest.approx(4.0)
    assert c.image_size == (640, 512) and c.is_stereo


def test_json_layouts_agree(tmp_path):
    c = made_up()
    project = {
        "image_size": [640, 512],
        "unit": "mm",
        "left": {"K": c.K_left.tolist(), "distortion": c.D_left.tolist()},
        "right": {"K": c.K_right.tolist(), "distortion": c.D_right.tolist()},
        "stereo": {"R": c.R.tolist(), "T": c.T.tolist()},
    }
    fd = {
        "camera-calibration": {
            "KL": c.K_left.tolist(),
            "KR": c.K_right.tolist(),
            "DL": [c.D_left.tolist()],
            "DR": [c.D_right.tolist()],
            "R": c.R.tolist(),
            "T": [[v] for v in c.T],
        }
    }
    flat = {
        k: v.tolist()
        for k, v in zip(
            ("M1", "D1", "M2", "D2", "R", "T"), (c.K_left, c.D_left, c.K_right, c.D_right, c.R, c.T)
        )
    }
    metres = dict(project, unit="m", stereo={"R": c.R.tolist(), "T": (c.T / 1000).tolist()})
    for name, obj in (
        ("a", project),
        ("b", fd),
        ("c", fd["camera-calibration"]),
        ("d", flat),
        ("e", metres),
    ):
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(obj))
        assert_same(read_calibration(p), c)
    assert read_calibration(tmp_path / "a.json").image_size == (640, 512)
    assert read_calibration(tmp_path / "b.json").image_size == (0, 0)


def test_monocular_file(tmp_path):
    p = tmp_path / "mono.json"
    p.write_text(json.dumps({"left": {"K": [[100, 0, 50], [0, 100, 40], [0, 0, 1]]}}))
    c = read_calibration(p)
    assert not c.is_stereo and c.baseline_mm == 0.0
    np.testing.assert_array_equal(c.D_left, np.zeros(5))


@pytest.mark.parametrize(
    "obj, message",
    [
        ({"left": {"K": [[1, 0], [0, 1]]}}, "not a 3x3 matrix"),
        ({"left": {"K": [[-5, 0, 1], [0, 5, 1], [0, 0, 1]]}}, "non-positive"),
        (
            {
                "M1": [[5, 0, 1], [0, 5, 1], [0, 0, 1]],
                "M2": [[5, 0, 1], [0, 5, 1], [0, 0, 1]],
                "R": np.eye(3).tolist(),
            },
            "lacks T",
        ),
        (
            {
                "M1": [[5, 0, 1], [0, 5, 1], [0, 0, 1]],
                "M2": [[5, 0, 1], [0, 5, 1], [0, 0, 1]],
                "R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]],
                "T": [1, 0, 0],
            },
            "not a rotation",
        ),
        ({"KL": [[5, 0, 1], [0, 5, 1], [0, 0, 1]]}, "lacks KR"),
        ({"foo": 1}, "no known calibration keys"),
        ([1, 2], "JSON object"),
        ({"left": {"K": np.eye(3).tolist()}, "unit": "inch"}, "unit 'inch'"),
    ],
)
def test_bad_json_names_file_and_problem(tmp_path, obj, message):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=message) as exc:
        read_calibration(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_missing_or_unknown_files(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_calibration(tmp_path / "nope.yaml")
    (tmp_path / "c.txt").write_text("M1 = 1")
    with pytest.raises(InputError, match="unknown calibration format"):
        read_calibration(tmp_path / "c.txt")
    (tmp_path / "c.yaml").write_text("")
    with pytest.raises(InputError, match="c.yaml: empty file"):
        read_calibration(tmp_path / "c.yaml")


def test_check_image_size():
    c = made_up()
    assert check_image_size(c, (640, 512), "x").image_size == (640, 512)
    with pytest.raises(InputError, match="image size 640x512 does not match the 1280x1024 images"):
        check_image_size(c, (1280, 1024), "x")
    c.image_size = (0, 0)
    assert check_image_size(c, (640, 512), "x").image_size == (640, 512)
    c.image_size = (0, 0)
    with pytest.raises(InputError, match="principal point"):
        check_image_size(c, (320, 256), "x")  # cx 297.9 of 320: calibration at another size


@pytest.mark.shared_data
def test_scared_d9_yaml_and_json_agree(scared_d9: Path):
    a = read_calibration(scared_d9 / "endoscope_calibration.yaml")
    b = read_calibration(scared_d9 / "calibration.json")
    assert_same(a, b, atol=1e-4)  # the YAML stores float32
    assert b.image_size == (640, 512) and a.image_size == (0, 0)
    assert a.baseline_mm == pytest.approx(4.13, abs=0.01)


SAMPLE_YAML = (
    Path(__file__).resolve().parents[1] / "sequences/synth_gentle/endoscope_calibration.yaml"
)


def _entry_data(text: str, key: str, data: str, rows: int | None = None) -> str:
    """The sample's YAML with ``key``'s opencv-matrix ``data`` (and ``cols``) replaced."""
    head, rest = text.split(f"{key}: !!opencv-matrix", 1)
    block, tail = rest.split("data:", 1)
    if rows is not None:
        block = block.replace("cols: 5", f"cols: {rows}").replace("cols: 1", f"cols: {rows}")
    return f"{head}{key}: !!opencv-matrix{block}data: {data}\n" + tail.split("\n", 1)[1]


@pytest.mark.parametrize(
    "key, data, cols, message",
    [
        ("T", "[ .nan, 0., 0. ]", None, "'T' has a NaN or infinite value"),
        ("T", "[ .inf, 0., 0. ]", None, "'T' has a NaN or infinite value"),
        ("D1", "[ .nan, 0., 0., 0., 0. ]", None, "'left distortion' has a NaN or infinite"),
        ("D1", "[ 0., 0. ]", 2, "'left distortion' has 2 coefficients"),
        ("M1", "[ 512., 0., 319.5, 0., 512., 255.5 ]", None, "'M1' is malformed"),
        ("D1", "[ 0., 0. ]", None, "'D1' is malformed"),
        ("T", "[ abc, 0., 0. ]", None, "'T' is malformed"),
    ],
)
def test_bad_filestorage_entry_is_named(tmp_path, key, data, cols, message):
    p = tmp_path / "endoscope_calibration.yaml"
    p.write_text(_entry_data(SAMPLE_YAML.read_text(), key, data, cols))
    with pytest.raises(InputError, match=message) as exc:
        read_calibration(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)
    assert "OpenCV" not in str(exc.value) and "Assertion" not in str(exc.value)
