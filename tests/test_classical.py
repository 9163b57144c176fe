"""Classical extractors (OpenCV SIFT, ORB, AKAZE) under the shared Features interface."""

from __future__ import annotations

import numpy as np
import pytest
from blob_images import blob_image, rot90_ccw

from ride_vo.errors import InputError
from ride_vo.features import load_extractor
from ride_vo.matching import match

CLASSICAL = ("sift", "orb", "akaze")
DIMS = {"sift": (128, np.float32), "orb": (32, np.uint8), "akaze": (61, np.uint8)}


@pytest.mark.parametrize("name", CLASSICAL)
def test_structure_and_dtypes(name: str) -> None:
    img = blob_image()
    f = load_extractor(name)(img)
    dim, dtype = DIMS[name]
    n = len(f)
    assert n >= 10
    assert f.keypoints.shape == (n, 2) and f.keypoints.dtype == np.float32
    assert f.scores.shape == (n,) and f.scores.dtype == np.float32
    assert f.descriptors.shape == (n, dim) and f.descriptors.dtype == dtype
    assert f.orientations.shape == (n,) and f.orientations.dtype == np.float32
    assert f.image_size == (160, 128)
    assert f.is_binary == (dtype == np.uint8)
    assert np.all(f.keypoints >= 0) and np.all(f.keypoints[:, 0] <= 159)
    assert np.all(f.keypoints[:, 1] <= 127)
    ori = f.orientations
    assert np.all((ori >= 0) & (ori < 360))
    if name == "sift":
        np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", CLASSICAL)
def test_bgr_equals_gray(name: str) -> None:
    img = blob_image()
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    a, b = load_extractor(name)(img), load_extractor(name)(bgr)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


@pytest.mark.parametrize(
    ("name", "min_matches", "min_correct"),
    # measured on this fixture (2-core CPU): sift 39/39 and 40/40, orb 16/16, akaze 11/11
    [("sift", 25, 0.9), ("orb", 10, 0.9), ("akaze", 8, 0.9)],
)
@pytest.mark.parametrize("method", ["mnn", "ratio"])
def test_rotation_90_matches_are_correct(
    name: str, method: str, min_matches: int, min_correct: float
) -> None:
    img = blob_image()
    rot = np.ascontiguousarray(np.rot90(img))
    ex = load_extractor(name)
    f0, f1 = ex(img), ex(rot)
    assert f1.image_size == (128, 160)
    m = match(f0, f1, method)
    assert len(m) >= min_matches
    pred = rot90_ccw(f0.keypoints[m[:, 0]], img.shape[1])
    err = np.linalg.norm(pred - f1.keypoints[m[:, 1]], axis=1)
    correct = err < 3.0
    assert correct.mean() >= min_correct
    # orientations are counter-clockwise as displayed (as RIDE's): a counter-clockwise
    # turn of the image by 90 deg raises them by 90 deg (mod 360)
    d = (f1.orientations[m[correct, 1]] - f0.orientations[m[correct, 0]] - 90.0) % 360.0
    d = np.minimum(d, 360.0 - d)
    assert np.median(d) < 5.0


@pytest.mark.parametrize(
    ("name", "min_matches", "min_correct"),
    # measured on this fixture (2-core CPU), mnn / ratio: sift 35 at 1.00 / 36 at 0.92,
    # orb 8 at 0.62 / 7 at 0.71, akaze 12 at 0.75 / 9 at 0.89 (few keypoints in 160x128)
    [("sift", 25, 0.85), ("orb", 5, 0.5), ("akaze", 7, 0.6)],
)
@pytest.mark.parametrize("method", ["mnn", "ratio"])
def test_rotation_45_interpolated(name: str, method: str, min_matches: int, min_correct: float):
    import cv2

    img = blob_image()
    h, w = img.shape
    a = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 45.0, 1.0)  # + = CCW on screen
    rot = cv2.warpAffine(img, a, (w, h), flags=cv2.INTER_LINEAR, borderValue=90)
    ex = load_extractor(name)
    f0, f1 = ex(img), ex(rot)
    m = match(f0, f1, method)
    assert len(m) >= min_matches
    pred = f0.keypoints[m[:, 0]] @ a[:, :2].T + a[:, 2]
    correct = np.linalg.norm(pred - f1.keypoints[m[:, 1]], axis=1) < 3.0
    assert correct.mean() >= min_correct
    d = (f1.orientations[m[correct, 1]] - f0.orientations[m[correct, 0]] - 45.0) % 360.0
    assert np.median(np.minimum(d, 360.0 - d)) < 6.0  # measured 1.8-3.9 deg


def test_input_size_returns_given_image_pixels() -> None:
    """A single Gaussian blob at a known sub-pixel position, found by SIFT after a 2x
    down-scale, is reported at its position in the given image."""
    h, w, cx, cy = 300, 400, 211.0, 137.0
    yy, xx = np.mgrid[0:h, 0:w]
    img = 40 + 180 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 8.0**2))
    img = img.astype(np.uint8)
    for size in (None, 200, (200, 150), (400, 300)):
        f = load_extractor("sift", input_size=size)(img)
        assert f.image_size == (w, h)
        assert len(f) >= 1
        best = f.keypoints[np.argmax(f.scores)]
        assert np.hypot(best[0] - cx, best[1] - cy) < 0.5, (size, best)


@pytest.mark.parametrize("name", CLASSICAL)
def test_input_size_upscaled_image(name: str) -> None:
    """Extracting a 2x-upscaled image at input_size = the original size finds the
    original keypoints at 2x their coordinates (pixel centres: x' = 2x + 0.5)."""
    import cv2

    img = blob_image()
    big = cv2.resize(img, (320, 256), interpolation=cv2.INTER_LINEAR)
    f_small = load_extractor(name)(img)
    f_big = load_extractor(name, input_size=160)(big)
    assert f_big.image_size == (320, 256)
    expect = 2.0 * f_small.keypoints + 0.5
    d = np.linalg.norm(expect[:, None, :] - f_big.keypoints[None, :, :], axis=2).min(1)
    assert np.median(d) < 1.0
    assert f_big.keypoints[:, 0].max() > 200  # really in the big image's pixels


@pytest.mark.parametrize("name", CLASSICAL)
@pytest.mark.parametrize("shape", [(128, 160), (128, 160, 3), (0, 0), (1, 1)])
def test_empty_images(name: str, shape: tuple[int, ...]) -> None:
    img = np.zeros(shape, np.uint8)
    f = load_extractor(name)(img)
    dim, dtype = DIMS[name]
    assert len(f) == 0
    assert f.descriptors.shape == (0, dim) and f.descriptors.dtype == dtype
    assert f.keypoints.shape == (0, 2)
    assert f.image_size == (shape[1], shape[0])
    assert match(f, f).shape == (0, 2)


def test_max_keypoints_keeps_strongest() -> None:
    img = blob_image(n=150)
    full = load_extractor("sift", max_keypoints=None)(img)
    top = load_extractor("sift", max_keypoints=10)(img)
    assert len(full) > 10 and len(top) == 10
    np.testing.assert_array_equal(top.scores, np.sort(full.scores)[::-1][:10])
    assert np.all(np.diff(full.scores) <= 0)  # strongest first
    assert len(load_extractor("sift", max_keypoints=0)(img)) == len(full)


def test_border_threshold_and_nms() -> None:
    img = blob_image(n=150)
    f = load_extractor("sift", border_margin=20)(img)
    x, y = f.keypoints[:, 0], f.keypoints[:, 1]
    assert np.all((x >= 20) & (y >= 20) & (x <= 139) & (y <= 107))
    f = load_extractor("sift", nms_radius=10)(img)
    d = np.linalg.norm(f.keypoints[:, None] - f.keypoints[None], axis=2)
    assert d[~np.eye(len(f), dtype=bool)].min() > 10
    full = load_extractor("sift")(img)
    t = float(np.median(full.scores))
    f = load_extractor("sift", score_threshold=t)(img)
    assert np.all(f.scores > t) and 0 < len(f) < len(full)


def test_rootsift_unit_norm() -> None:
    f = load_extractor("sift", rootsift=True)(blob_image())
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(f.descriptors >= 0)


def test_threads_option_restores_opencv_setting() -> None:
    import cv2

    before = cv2.getNumThreads()
    f = load_extractor("orb", threads=1)(blob_image())
    assert len(f) > 0 and cv2.getNumThreads() == before


def test_bad_inputs() -> None:
    ex = load_extractor("sift")
    with pytest.raises(InputError, match="uint8"):
        ex(np.zeros((10, 10), np.float32))
    with pytest.raises(InputError, match="shape"):
        ex(np.zeros((10, 10, 2), np.uint8))
    with pytest.raises(InputError):
        load_extractor("orb", no_such_option=3)


@pytest.mark.parametrize("name", CLASSICAL)
def test_options_of_the_wrong_type_are_named(name: str) -> None:
    """Options of the wrong type gave TypeError / ValueError / UFuncTypeError, some only
    at the first image; now an InputError naming the option, when the extractor is made."""
    for option, value in [
        ("max_keypoints", "a"),
        ("max_keypoints", 1.5),
        ("max_keypoints", True),
        ("input_size", "320"),
        ("input_size", 0),
        ("input_size", (320, "a")),
        ("nms_radius", "a"),
        ("border_margin", float("nan")),
        ("score_threshold", "x"),
        ("threads", "2"),
        ("threads", 0),
        ("threads", -1),
    ]:
        with pytest.raises(InputError, match=f"^{option}: "):
            load_extractor(name, **{option: value})
    img = blob_image()
    for ok in ({"max_keypoints": np.int64(5)}, {"input_size": [120, 96]}, {"threads": None}):
        assert len(load_extractor(name, **ok)(img)) > 0
