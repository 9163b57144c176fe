"""load_extractor / available_extractors: names, options, errors, a learned model end to end."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from blob_images import blob_image, rot90_ccw

from ride_vo.errors import InputError, NotAvailableError
from ride_vo.features import (
    CLASSICAL_NAMES,
    LEARNED,
    NAMES,
    available_extractors,
    default_model_path,
    load_extractor,
)
from ride_vo.features.base import Features
from ride_vo.matching import match


def test_names_and_availability() -> None:
    learned = {"ride", "ride-l", "ride-t", "ride-n", "ride-p", "silk", "silk-t"}
    assert set(NAMES) == learned | {"sift", "orb", "akaze"}
    info = {i.name: i for i in available_extractors()}
    assert set(info) == set(NAMES)
    for name in CLASSICAL_NAMES:
        assert info[name].available and info[name].kind == "classical"
    for name in LEARNED:
        assert info[name].kind == "learned"
        assert info[name].available == default_model_path(name).is_file()


@pytest.mark.parametrize("name", CLASSICAL_NAMES)
def test_classical_by_name_case_insensitive(name: str) -> None:
    f = load_extractor(name.upper(), max_keypoints=5)(blob_image())
    assert isinstance(f, Features) and 0 < len(f) <= 5


def test_unknown_name_and_options() -> None:
    with pytest.raises(InputError, match="unknown extractor 'surf'"):
        load_extractor("surf")
    with pytest.raises(InputError, match="learned"):
        load_extractor("sift", model_path="x.onnx")


@pytest.mark.parametrize("name", LEARNED)
def test_missing_model_says_which_file_and_how(name: str, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    with pytest.raises(NotAvailableError) as e:
        load_extractor(name)
    msg = str(e.value)
    assert str(tmp_path / f"{name}.onnx") in msg
    assert "ride-vo train" in msg and "ride-vo export" in msg
    info = {i.name: i for i in available_extractors()}
    assert not info[name].available and str(tmp_path) in info[name].detail
    with pytest.raises(NotAvailableError, match="elsewhere.onnx"):
        load_extractor(name, model_path=tmp_path / "elsewhere.onnx")


def test_default_model_dir_is_the_packaged_models_folder(monkeypatch, tmp_path) -> None:
    from pathlib import Path

    from ride_vo.features import model_dir, packaged_model_dir

    monkeypatch.delenv("RIDE_VO_MODEL_DIR", raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert packaged_model_dir() == repo / "ride_vo" / "models"
    assert model_dir() == packaged_model_dir()
    assert default_model_path("ride") == repo / "ride_vo" / "models" / "ride.onnx"
    for name in ("ride-t", "silk-t"):  # the shipped models and their sidecars
        assert (packaged_model_dir() / f"{name}.onnx").is_file()
        assert (packaged_model_dir() / f"{name}.json").is_file()
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    assert default_model_path("ride-t") == tmp_path / "ride-t.onnx"


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    pytest.importorskip("onnx")
    from ride_vo.ride.export import export_random

    d = tmp_path_factory.mktemp("models")
    return export_random("ride-tiny", d / "ride-t.onnx", seed=0)


def test_learned_extractor_end_to_end(tiny_model, monkeypatch) -> None:
    """A random-weight equivariant network through load_extractor: the interface, and
    90-degree rotation matching (exact equivariance, so almost all MNN matches hold)."""
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tiny_model.parent))
    info = {i.name: i for i in available_extractors()}
    assert info["ride-t"].available
    ex = load_extractor("ride-t", max_keypoints=200, threads=1)
    with pytest.raises(InputError, match="bad option"):
        load_extractor("ride-t", no_such_option=1)
    img = blob_image()
    f0 = ex(img)
    f1 = ex(np.ascontiguousarray(np.rot90(img)))
    assert len(f0) == 200 and f0.descriptors.dtype == np.float32
    assert f0.image_size == (160, 128)
    m = match(f0, f1, "mnn")
    err = np.linalg.norm(rot90_ccw(f0.keypoints[m[:, 0]], 160) - f1.keypoints[m[:, 1]], axis=1)
    assert len(m) >= 100
    assert (err < 1.0).mean() > 0.9


def test_runtime_imports_without_torch() -> None:
    code = (
        "import sys; import ride_vo.features, ride_vo.features.classical, ride_vo.matching; "
        "import ride_vo.features.ride; assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.fixture
def packaged_models(monkeypatch):
    monkeypatch.delenv("RIDE_VO_MODEL_DIR", raising=False)
    for name in ("ride-t", "ride-p"):
        if not default_model_path(name).is_file():
            pytest.skip(f"{name} is not shipped in this checkout")


@pytest.mark.parametrize("name", ["ride-t", "ride-p"])
def test_learned_extractors_check_images_as_the_classical_ones(name, packaged_models) -> None:
    """Float images were taken as [0, 1] (a 0-255 float64 frame gave a few matches, uint16
    garbage), lists and bools raised cv2.error: now the classical extractors' check, with
    its messages; BGRA is accepted as there, and an empty image gives no features."""
    ex, orb = load_extractor(name, max_keypoints=50, threads=1), load_extractor("orb")
    img = blob_image()
    bad = [
        img.astype(np.float64),
        img.astype(np.float32) / 255,
        img.astype(np.uint16) * 256,
        img > 100,
        img.tolist(),
        None,
        "frame.png",
        np.zeros((64, 64, 2), np.uint8),
        np.zeros((1, 64, 64, 3), np.uint8),
    ]
    for image in bad:
        messages = []
        for e in (ex, orb):
            with pytest.raises(InputError, match="^image: expected") as err:
                e(image)
            messages.append(str(err.value))
        assert messages[0] == messages[1]
    with pytest.raises(InputError, match=r"got float64 \(scale it to 0-255"):
        ex(img.astype(np.float64))
    gray = ex(img)
    bgra = ex(np.dstack([img, img, img, np.full_like(img, 255)]))
    np.testing.assert_array_equal(gray.keypoints, bgra.keypoints)
    for empty in (np.zeros((0, 0), np.uint8), np.zeros((0, 5, 3), np.uint8)):
        f, fo = ex(empty), orb(empty)
        assert len(f) == len(fo) == 0
        assert f.descriptors.shape == (0, ex.descriptor_dim) and f.image_size == fo.image_size


@pytest.mark.parametrize("name", ["ride-t", "ride-p"])
def test_a_uniform_image_has_no_learned_keypoints(name, packaged_models) -> None:
    """A uniform image gives a flat score map; it gave max_keypoints keypoints of one
    score. Now none, as ORB and SIFT give none (the tracker handles frames without
    features)."""
    ex = load_extractor(name, max_keypoints=2000, threads=1)
    for v in (0, 128, 255):
        img = np.full((96, 128), v, np.uint8)
        f = ex(img)
        assert len(f) == 0 and f.image_size == (128, 96)
        assert f.descriptors.shape == (0, ex.descriptor_dim)
        assert len(load_extractor("orb")(img)) == len(load_extractor("sift")(img)) == 0
        assert len(ex(np.dstack([img] * 3))) == 0
    img = np.zeros((96, 128), np.uint8)
    img[40:60, 50:80] = 200  # one bright patch: corners to find
    assert len(ex(img)) > 0


def test_extractor_names_and_learned_options_of_the_wrong_type(packaged_models) -> None:
    """load_extractor(None) / (5) gave AttributeError 'strip'; ride-p's max_keypoints="a"
    a ValueError; threads=-1 was taken while ORB refused 0; a provider given as one string
    was split into letters."""
    for name in (None, 5):
        with pytest.raises(InputError, match="expected a string.*choose from ride,.*orb"):
            load_extractor(name)
    for option, value in [
        ("max_keypoints", "a"),
        ("input_size", "320"),
        ("input_size", -1),
        ("nms_radius", "a"),
        ("border_margin", 1.5),
        ("score_threshold", "x"),
        ("threads", 0),
        ("threads", -1),
        ("providers", 5),
        ("providers", ["CPUExecutionProvider", 5]),
    ]:
        with pytest.raises(InputError, match=f"^{option}: "):
            load_extractor("ride-p", **{option: value})
    with pytest.raises(InputError, match="threads: must be >= 1 or None, got 0"):
        load_extractor("orb", threads=0)  # the same rule, and message, for both kinds
    with warnings.catch_warnings():  # onnxruntime warns of each unknown provider ("C", ...)
        warnings.simplefilter("error")
        ex = load_extractor("ride-p", providers="CPUExecutionProvider", threads=1)
    assert ex.session.get_providers() == ["CPUExecutionProvider"]
    assert len(load_extractor("ride-p", max_keypoints=None, threads=None)(blob_image())) > 0
