"""ONNX vs torch parity and the torch-free RideExtractor (ride-tiny, random weights)."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from ride_vo.features.ride import (
    RideExtractor,
    align_sparse,
    net_input_size,
    select_keypoints,
    subpixel_offsets,
    to_image_pixels,
)

BORDER = 18


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(torch model, raw-layout onnx path, dense-layout onnx path)."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    pytest.importorskip("onnx")
    from ride_vo.ride.export import export_onnx
    from ride_vo.ride.network import build_model

    torch.manual_seed(3)
    m = build_model("ride-tiny").train()
    with torch.no_grad():
        m(torch.rand(2, 1, 60, 60))
    m.eval()
    d = tmp_path_factory.mktemp("onnx")
    return m, export_onnx(m, d / "tiny.onnx"), export_onnx(m, d / "tiny_dense.onnx", layout="dense")


def _torch_dense(m, img_u8):
    import torch

    from ride_vo.ride.network import dense_outputs

    x = torch.from_numpy(img_u8.astype(np.float32) / 255.0)[None, None]
    with torch.no_grad():
        s, o, d = dense_outputs(m, x)
        logits, raw = m(x)
    return s[0, 0].numpy(), o[0].numpy(), d[0].numpy(), raw[0].flatten(0, 1).numpy()


@pytest.mark.parametrize("size", [(64, 48), (97, 131)])
def test_onnx_matches_torch(tiny, size):
    import onnxruntime as ort

    m, raw_path, dense_path = tiny
    img = np.random.default_rng(size[0]).integers(0, 256, size, dtype=np.uint8)
    s, o, d, raw = _torch_dense(m, img)
    x = (img.astype(np.float32) / 255.0)[None, None]
    score, desc_raw = ort.InferenceSession(str(raw_path)).run(None, {"image": x})
    assert score.shape == (1, 1, size[0] - 36, size[1] - 36)
    assert np.abs(score[0, 0] - s).max() < 1e-4
    assert np.abs(desc_raw[0] - raw).max() < 1e-4
    score2, orient2, desc2 = ort.InferenceSession(str(dense_path)).run(None, {"image": x})
    assert np.abs(score2[0, 0] - s).max() < 1e-4
    agree = orient2[0] == o
    assert agree.mean() > 0.99  # argmax may flip only at float ties
    assert np.abs(desc2[0] - d)[:, agree].max() < 1e-4


@pytest.mark.parametrize("layout", [0, 1])
def test_extractor_matches_torch_at_keypoints(tiny, layout):
    m = tiny[0]
    path = tiny[1 + layout]
    img = np.random.default_rng(5).integers(0, 256, (70, 90), dtype=np.uint8)
    s, o, d, _ = _torch_dense(m, img)
    f = RideExtractor(path, max_keypoints=40, threads=1)(img)
    assert len(f) == 40 and f.descriptors.shape == (40, 16) and f.descriptors.dtype == np.float32
    assert f.image_size == (90, 70)
    assert np.all(np.diff(f.scores) <= 0)
    c = np.round(f.keypoints[:, 0]).astype(int) - BORDER
    r = np.round(f.keypoints[:, 1]).astype(int) - BORDER
    assert np.allclose(f.keypoints, np.stack([c + BORDER, r + BORDER], 1))
    assert np.abs(f.scores - s[r, c]).max() < 1e-5
    # the 40 highest scores of the torch map
    assert np.allclose(np.sort(f.scores), np.sort(s.ravel())[-40:], atol=1e-5)
    ok = f.orientations == o[r, c] * 45.0
    assert ok.mean() > 0.9
    assert np.abs(f.descriptors - d[:, r, c].T)[ok].max() < 1e-4
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-5)


def test_extractor_bgr_and_resize(tiny):
    path = tiny[1]
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (5, 5), 1.5)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    f_gray = RideExtractor(path, max_keypoints=30)(img)
    f_bgr = RideExtractor(path, max_keypoints=30)(bgr)
    assert np.allclose(f_gray.keypoints, f_bgr.keypoints)
    f = RideExtractor(path, max_keypoints=30, input_size=80)(img)  # longest side 80: 80x60
    assert f.image_size == (160, 120)
    # network pixels (x + 18) map back to image pixels as (x_net + 0.5) * 2 - 0.5
    xn = (f.keypoints + 0.5) / 2.0 - 0.5
    assert np.allclose(xn, np.round(xn), atol=1e-5)
    assert (
        xn.min() >= BORDER
        and xn[:, 0].max() <= 80 - 1 - BORDER
        and xn[:, 1].max() <= 60 - 1 - BORDER
    )
    f = RideExtractor(path, max_keypoints=30, input_size=(100, 90))(img)
    assert len(f) == 30


def test_resize_mapping_known_answer():
    """A blob at (x, y) in the image lies at the mapped position in the resized image."""
    img = np.zeros((200, 300), np.float32)
    x0, y0 = 171.0, 63.0
    yy, xx = np.mgrid[:200, :300]
    img = np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 6.0**2)).astype(np.float32)
    for size in [(150, 100), (100, 67), (450, 300)]:
        interp = cv2.INTER_AREA if size[0] < 300 else cv2.INTER_LINEAR
        small = cv2.resize(img, size, interpolation=interp)
        ys, xs = np.mgrid[: small.shape[0], : small.shape[1]]
        w = small / small.sum()
        cx, cy = (w * xs).sum(), (w * ys).sum()
        back = to_image_pixels(np.array([[cx, cy]]), size, (300, 200))[0]
        assert np.abs(back - [x0, y0]).max() < 0.15, (size, back)
    assert net_input_size((640, 512), 320) == (320, 256)
    assert net_input_size((640, 512), (200, 100)) == (200, 100)
    assert net_input_size((640, 512), None) == (640, 512)


def test_select_keypoints_known_answers():
    s = np.zeros((10, 12), np.float32)
    s[2, 3], s[2, 4], s[7, 9], s[0, 0], s[5, 5] = 0.9, 0.8, 0.7, 0.95, 0.2
    r, c, v = select_keypoints(s, 3)
    assert list(zip(r, c)) == [(0, 0), (2, 3), (2, 4)] and np.allclose(v, [0.95, 0.9, 0.8])
    r, c, v = select_keypoints(s, 10, nms_radius=1)  # (2,4) suppressed by (2,3)
    assert (2, 4) not in list(zip(r, c)) and (2, 3) in list(zip(r, c))
    r, c, v = select_keypoints(s, 10, margin=1, threshold=0.5)
    assert list(zip(r, c)) == [(2, 3), (2, 4), (7, 9)]
    r, c, v = select_keypoints(s, 0, threshold=0.85)  # max_keypoints <= 0 keeps all
    assert len(v) == 2


def test_align_sparse_matches_definition():
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(5, 3 * 8)).astype(np.float32)
    orient, desc = align_sparse(raw, 8)
    f = raw.reshape(5, 3, 8)
    assert np.array_equal(orient, f[:, 0].argmax(1))
    for i in range(5):
        expect = np.roll(f[i], -orient[i], axis=1).ravel()
        assert np.allclose(desc[i], expect / np.linalg.norm(expect), atol=1e-6)
    # after alignment the histogram's maximum sits at g = 0
    assert np.all(desc.reshape(5, 3, 8)[:, 0].argmax(1) == 0)


def test_extractor_errors(tmp_path, tiny):
    from ride_vo.errors import InputError

    with pytest.raises(InputError, match="sidecar"):
        (tmp_path / "x.onnx").write_bytes(b"junk")
        RideExtractor(tmp_path / "x.onnx")
    ex = RideExtractor(tiny[1])
    with pytest.raises(InputError, match="too small"):
        ex(np.zeros((30, 100), np.uint8))


def test_load_extractor_says_a_model_path_is_a_folder(tmp_path, monkeypatch):
    """A folder as the model (model_path=, or <name>.onnx in the model folder) is named as a
    folder (exit 2), not as a missing file; the missing-model message also tells a CLI user
    what to do (RIDE_VO_MODEL_DIR), model_path= being for Python callers."""
    from ride_vo.errors import InputError, NotAvailableError
    from ride_vo.features import load_extractor

    with pytest.raises(InputError, match="is a folder; expected the .onnx file"):
        load_extractor("ride-p", model_path=tmp_path)
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    (tmp_path / "ride.onnx").mkdir()
    with pytest.raises(InputError, match=r"ride\.onnx is a folder"):
        load_extractor("ride")
    with pytest.raises(NotAvailableError) as e:
        load_extractor("ride-t")
    assert "set RIDE_VO_MODEL_DIR" in str(e.value)
    assert "(from Python) pass model_path=" in str(e.value)


def test_runtime_module_imports_without_torch():
    code = (
        "import sys; import ride_vo.features.ride as r; "
        "print('torch' in sys.modules, 'e2cnn' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"


def test_extractor_orientation_convention_under_rot90(tiny):
    """np.rot90 (counter-clockwise as displayed) moves pixel (x, y) to (y, W - 1 - x) and
    adds 90 degrees to the orientation; aligned descriptors stay the same."""
    path = tiny[1]
    rng = np.random.default_rng(9)
    img = cv2.GaussianBlur(rng.integers(0, 256, (80, 100), dtype=np.uint8), (0, 0), 1.5)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    ex = RideExtractor(path, max_keypoints=60)
    f0, f1 = ex(img), ex(np.ascontiguousarray(np.rot90(img)))
    W = img.shape[1]
    mapped = np.stack([f0.keypoints[:, 1], W - 1 - f0.keypoints[:, 0]], 1)
    d = np.linalg.norm(mapped[:, None] - f1.keypoints[None], axis=2)
    j = d.argmin(1)
    same = d[np.arange(len(j)), j] < 1e-3
    assert same.mean() > 0.9  # top-k sets agree up to ties at the cut
    dori = (f1.orientations[j] - f0.orientations)[same] % 360
    ok = dori == 90
    assert ok.mean() > 0.9
    cos = (f0.descriptors[same][ok] * f1.descriptors[j[same]][ok]).sum(1)
    assert cos.min() > 0.999


def test_extractor_on_upright_silk_model(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    pytest.importorskip("onnx")
    import torch

    from ride_vo.ride.export import export_random
    from ride_vo.ride.network import dense_outputs, random_model

    path = export_random("silk-tiny", tmp_path / "silk.onnx")
    img = np.random.default_rng(4).integers(0, 256, (50, 60), dtype=np.uint8)
    f = RideExtractor(path, max_keypoints=25)(img)
    assert len(f) == 25 and f.descriptors.shape == (25, 16)
    assert np.all(np.isnan(f.orientations))
    x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None]
    with torch.no_grad():
        s, _, d = dense_outputs(random_model("silk-tiny"), x)
    c = np.round(f.keypoints[:, 0]).astype(int) - 9  # SiLK's border is 9 px
    r = np.round(f.keypoints[:, 1]).astype(int) - 9
    assert np.abs(f.scores - s[0, 0].numpy()[r, c]).max() < 1e-5
    assert np.abs(f.descriptors - d[0].numpy()[:, r, c].T).max() < 1e-4


def test_subpixel_offsets_recover_a_known_peak():
    yy, xx = np.mgrid[0:21, 0:21].astype(np.float32)
    x0, y0 = 10.3, 9.8  # a parabola's vertex is exact for a quadratic score
    score = 10.0 - (xx - x0) ** 2 - 0.5 * (yy - y0) ** 2
    dx, dy = subpixel_offsets(score, np.array([10, 10, 0]), np.array([10, 20, 5]))
    assert dx[0] == pytest.approx(0.3, abs=1e-4) and dy[0] == pytest.approx(-0.2, abs=1e-4)
    assert dx[1] == 0.0  # on the map's edge: left as is
    assert dy[2] == 0.0 and -0.5 <= dx[2] <= 0.5  # top row: no vertical neighbour
    flat = np.ones((5, 5), np.float32)  # no peak: no offset
    assert subpixel_offsets(flat, np.array([2]), np.array([2])) == (0.0, 0.0)


def test_extractor_subpixel_moves_keypoints_to_the_score_peak(tiny):
    path = tiny[1]
    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (5, 5), 1.5)
    b = RideExtractor(path, max_keypoints=1, subpixel=True)
    real = b.run_network

    def bump(x):  # the real outputs, with one smooth score peak at map (x 30.25, y 20.6)
        outs = real(x)
        i = b.outputs.index("score")
        h, w = outs[i].shape[2:]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        outs[i] = (1.0 - 0.01 * ((xx - 30.25) ** 2 + (yy - 20.6) ** 2))[None, None]
        return outs

    b.run_network = bump
    f = b(img)
    assert f.keypoints[0] == pytest.approx([30.25 + BORDER, 20.6 + BORDER], abs=1e-3)
    a = RideExtractor(path, max_keypoints=1)
    a.run_network = bump
    assert np.array_equal(a(img).keypoints[0], [30.0 + BORDER, 21.0 + BORDER])
    assert np.array_equal(a(img).descriptors, f.descriptors)
