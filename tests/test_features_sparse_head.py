"""The trunk/head split (ride_vo.ride.onnx_split): the descriptor head run at the kept
keypoints only gives the dense graph's features."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ride_vo.features import packaged_model_dir
from ride_vo.features.ride import RideExtractor, sparse_head_split

SHIPPED = packaged_model_dir() / "ride-t.onnx"
# the shipped equivariant networks: ride-t and the lighter ride-p (the CPU default)
SHIPPED_RIDE = ["ride-t", "ride-p"]
MAX_INT8_ERROR = {"ride-t": 0.03, "ride-p": 0.05}  # fused int8 against the exact QDQ graph


def _pair(path: Path, **kw):
    dense = RideExtractor(path, sparse_head=False, threads=1, **kw)
    sparse = RideExtractor(path, threads=1, **kw)
    return dense, sparse


def _assert_same(fa, fb, desc_tol=1e-5, deg_tol=1e-3):
    assert np.array_equal(fa.keypoints, fb.keypoints)
    assert np.abs(fa.scores - fb.scores).max(initial=0) <= 1e-5
    assert np.abs(fa.descriptors - fb.descriptors).max(initial=0) <= desc_tol
    assert np.array_equal(np.isnan(fa.orientations), np.isnan(fb.orientations))
    turn = np.abs((fa.orientations - fb.orientations + 180.0) % 360.0 - 180.0)  # wrap-aware
    assert np.nanmax(turn, initial=0) <= deg_tol


@pytest.mark.parametrize("name", SHIPPED_RIDE)
def test_shipped_split_is_current_and_used(name):
    path = packaged_model_dir() / f"{name}.onnx"
    trunk = sparse_head_split(path)
    assert trunk is not None and trunk.name == f"{name}.trunk.onnx"
    ex = RideExtractor(path)
    assert ex.model_path == trunk and ex.head_session is not None
    assert RideExtractor(path, sparse_head=False).model_path == path
    assert RideExtractor(path, precision="int8").model_path.name == f"{name}.int8.trunk.onnx"


@pytest.mark.parametrize("name", SHIPPED_RIDE)
@pytest.mark.parametrize("alignment", ["argmax", "continuous"])
def test_shipped_split_matches_dense_graph_on_a_real_frame(scared_d9, alignment, name):
    img = cv2.imread(str(sorted((scared_d9 / "left").iterdir())[0]))
    dense, sparse = _pair(
        packaged_model_dir() / f"{name}.onnx", max_keypoints=2000, input_size=320,
        nms_radius=2, alignment=alignment,
    )  # fmt: skip
    fa, fb = dense(img), sparse(img)
    assert len(fa.keypoints) > 500
    # the raw fields, which the split computes (one GEMM instead of the dense conv): equal
    # to float32 rounding, relative to their magnitude. The two sum each field's window
    # products in different orders; on this frame the largest difference is 0.8e-6 (ride-t
    # 35,400) and 2.2e-6 (ride-p 69,000) of the largest field,
    # against 64 float32 epsilons (7.6e-6) allowed; a wrong window or weight is O(1)
    ra, rb = dense._keypoints_and_raw(img)[4], sparse._keypoints_and_raw(img)[4]
    assert np.abs(ra - rb).max() <= 64 * np.finfo(np.float32).eps * np.abs(ra).max()
    # the continuous angle of a nearly flat histogram amplifies that rounding (about 4x on
    # this frame: 2.6e-6 in the raw fields, 1.1e-5 in the descriptors, 0.0015 degrees in
    # the orientation); argmax does not
    tol = {"desc_tol": 5e-5, "deg_tol": 1e-2} if alignment == "continuous" else {}
    _assert_same(fa, fb, **tol)


def test_export_writes_split_and_a_stale_split_is_ignored(tmp_path):
    pytest.importorskip("torch")
    from ride_vo.ride import export as ex

    p = tmp_path / "ride-tiny.onnx"
    ex.export_random("ride-tiny", p, seed=0)
    assert (tmp_path / "ride-tiny.trunk.onnx").is_file()
    assert (tmp_path / "ride-tiny.head.onnx").is_file()
    side = json.loads((tmp_path / "ride-tiny.trunk.json").read_text())
    assert side["outputs"] == ["score", "trunk"] and side["head_model"] == "ride-tiny.head.onnx"
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (96, 112), dtype=np.uint8), (0, 0), 2.0)
    for kw in ({}, {"max_keypoints": 50, "nms_radius": 1}):
        _assert_same(*(e(img) for e in _pair(p, **kw)))
    # no keypoints at all: an empty descriptor array of the right width
    f = RideExtractor(p, score_threshold=1.0)(img)
    assert f.descriptors.shape == (0, 16) and len(f.keypoints) == 0
    # the dense file replaced behind the split's back: the split is not used
    shutil.copy(p, tmp_path / "keep.onnx")
    ex.export_random("ride-tiny", tmp_path / "other.onnx", seed=1, sparse_head=False)
    shutil.copy(tmp_path / "other.onnx", p)
    assert sparse_head_split(p) is None
    assert RideExtractor(p).model_path == p
    # re-exporting rewrites it
    ex.export_random("ride-tiny", p, seed=1)
    assert sparse_head_split(p) == tmp_path / "ride-tiny.trunk.onnx"


def test_cli_splits_an_onnx_file(tmp_path, capsys):
    pytest.importorskip("onnx")
    from ride_vo.cli import main as cli_main

    for name in ("ride-t.onnx", "ride-t.json"):
        shutil.copy(SHIPPED.with_name(name), tmp_path / name)
    assert cli_main(["export", str(tmp_path / "ride-t.onnx")]) == 0
    assert "ride-t.trunk.onnx" in capsys.readouterr().out
    assert sparse_head_split(tmp_path / "ride-t.onnx") == tmp_path / "ride-t.trunk.onnx"
    assert (tmp_path / "ride-t.head.onnx").is_file()


def test_int8_export_keeps_the_score_tail_float_and_quantises_the_trunk(tmp_path, capsys):
    pytest.importorskip("torch")
    import onnx

    from ride_vo.cli import main as cli_main
    from ride_vo.ride import export as ex

    p = tmp_path / "ride-tiny.onnx"
    ex.export_random("ride-tiny", p, seed=0)
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(1)
    for i in range(4):
        img = cv2.GaussianBlur(rng.integers(0, 256, (80, 96), dtype=np.uint8), (0, 0), 2.0)
        cv2.imwrite(str(frames / f"f{i:02d}.png"), img)
    args = ["export", str(p), "--int8", str(frames), "--calibration-frames", "1-4"]
    assert cli_main(args + ["--calibration-size", "0"]) == 0
    q, qt = tmp_path / "ride-tiny.int8.onnx", tmp_path / "ride-tiny.int8.trunk.onnx"
    assert q.is_file() and qt.is_file()
    assert sparse_head_split(q) == qt
    for path in (q, qt):
        g = onnx.load(str(path)).graph
        producers = {o: n for n in g.node for o in n.output}
        for n in g.node:  # group max and sigmoid read float logits, not a dequantised 8-bit map
            if n.op_type in ("ReduceMax", "Sigmoid"):
                assert producers[n.input[0]].op_type in ("Conv", "ReduceMax"), n.name
        first = [n for n in g.node if n.op_type == "Conv" and n.input[0] == "image"]
        assert len(first) == 1  # the first conv reads the float image
    img = cv2.imread(str(frames / "f00.png"), cv2.IMREAD_GRAYSCALE)
    d8, s8 = _pair(p, precision="int8", max_keypoints=200)
    assert d8.model_path == q and s8.model_path == qt and s8.head_session is not None
    fa, fb = d8(img), s8(img)
    assert len(fb.keypoints) > 20 and len(np.unique(fb.scores)) > 0.9 * len(fb.scores)
    assert np.array_equal(fa.keypoints, fb.keypoints)  # the same trunk, quantised alike
    ref = RideExtractor(p, max_keypoints=200)(img)
    common = len({tuple(k) for k in ref.keypoints} & {tuple(k) for k in fb.keypoints})
    assert common > 0.5 * len(ref.keypoints)
    # a different fp32 file under the same name: its old int8 copy is refused, not used
    ex.export_random("ride-tiny", tmp_path / "other.onnx", seed=2, sparse_head=False)
    shutil.copy(tmp_path / "other.onnx", p)
    from ride_vo.errors import InputError

    with pytest.raises(InputError, match="quantised from another"):
        RideExtractor(p, precision="int8")
    # re-exporting removes the int8 copies it would make stale
    ex.export_random("ride-tiny", p, seed=3)
    assert not q.exists() and not qt.exists()
    from ride_vo.errors import NotAvailableError

    with pytest.raises(NotAvailableError, match="missing"):  # exit 3, as a missing model
        RideExtractor(p, precision="int8")


def test_an_older_split_is_not_used_and_is_refused_when_named(tmp_path):
    """A split whose sidecar predates the gather/GEMM head (no ``head_input``): the
    extractor runs the dense graph instead, and naming its trunk file is an input error."""
    from ride_vo.errors import InputError

    for name in ("ride-t.onnx", "ride-t.json", "ride-t.trunk.onnx", "ride-t.head.onnx"):
        shutil.copy(SHIPPED.with_name(name), tmp_path / name)
    side = json.loads(SHIPPED.with_name("ride-t.trunk.json").read_text())
    assert side.pop("head_input") == "index"
    (tmp_path / "ride-t.trunk.json").write_text(json.dumps(side))
    assert sparse_head_split(tmp_path / "ride-t.onnx") is None
    assert RideExtractor(tmp_path / "ride-t.onnx").model_path == tmp_path / "ride-t.onnx"
    with pytest.raises(InputError, match="older export"):
        RideExtractor(tmp_path / "ride-t.trunk.onnx")


@pytest.mark.parametrize("name", SHIPPED_RIDE)
def test_shipped_int8_trunk_runs_its_integer_kernels_without_saturating(scared_d9, name):
    """onnxruntime's fused int8 convolutions on this CPU give what the QDQ graph means.

    Without VNNI (AVX2 only) the uint8 x int8 kernels sum products in 16-bit pairs, which
    can saturate; the unoptimised graph instead dequantises and convolves in float, the
    exact arithmetic of the quantised model. On a real frame the two must agree to within
    a few quantisation steps at every pixel and closely on average."""
    import onnxruntime as ort

    path = packaged_model_dir() / f"{name}.int8.trunk.onnx"

    def session(level):
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.graph_optimization_level = level
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    files = sorted((scared_d9 / "left").iterdir())
    img = cv2.imread(str(files[len(files) // 2]), cv2.IMREAD_GRAYSCALE)
    img = cv2.resize(img, (320, 256), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    x = np.pad(img, 18, mode="reflect")[None, None]
    fused = session(ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
    exact_graph = session(ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    feed = {fused.get_inputs()[0].name: x}
    for got, exact in zip(fused.run(None, feed), exact_graph.run(None, feed)):
        span = float(np.abs(exact).max())
        assert span > 0
        err = np.abs(got - exact) / span
        # a handful of 1/255 steps, nowhere more: ride-t's largest is 4 steps (0.016);
        # ride-p's 8 (0.033) at 77 of its 2.7 M trunk values, where rounding one step
        # differently in an early layer grows through the four-field layers after it
        assert err.max() < MAX_INT8_ERROR[name], err.max()
        assert np.mean(err > 0.01) < 1e-4, np.mean(err > 0.01)  # saturation: many, not few
        assert err.mean() < 5e-4, err.mean()  # quantisation of fp32 itself: ~1.4e-3


def test_an_untrained_network_splits_too(tmp_path):
    """A network saved before any training step: BatchNorm folding gives equal biases,
    which the exporter stores once behind Identity nodes; the split follows them."""
    pytest.importorskip("torch")
    import torch

    from ride_vo.cli import main as cli_main
    from ride_vo.ride import export as ex
    from ride_vo.ride.network import RideNet, get_config

    torch.manual_seed(0)
    ex.save_checkpoint(RideNet(get_config("ride-tiny")), tmp_path / "fresh.pt")
    p = tmp_path / "fresh.onnx"
    assert cli_main(["export", str(tmp_path / "fresh.pt"), "-o", str(p)]) == 0
    assert sparse_head_split(p) == tmp_path / "fresh.trunk.onnx"
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (96, 112), dtype=np.uint8), (0, 0), 2.0)
    _assert_same(*(e(img) for e in _pair(p, max_keypoints=50)))
