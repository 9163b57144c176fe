"""Group alignment of the learned extractors: argmax (whole roll), continuous (first
circular harmonic + fractional DFT shift along the group axis) and peak (argmax + the
parabola through the peak bin and its neighbours, + the same fractional shift)."""

from __future__ import annotations

import numpy as np
import pytest

from ride_vo.errors import InputError
from ride_vo.features.ride import (
    RideExtractor,
    align_sparse,
    continuous_orientation,
    fractional_group_shift,
    peak_orientation,
)

G = 8


def band_limited(rng, shape, G=G):
    """Random real signals along the last axis without a Nyquist component (so that a
    fractional shift is exactly invertible)."""
    spec = np.fft.rfft(rng.normal(size=shape + (G,)), axis=-1)
    spec[..., -1] = 0.0
    return np.fft.irfft(spec, n=G, axis=-1)


def test_fractional_shift_equals_roll_at_integer_shifts():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 3, G))
    for s in range(-9, 10):
        np.testing.assert_allclose(fractional_group_shift(x, s), np.roll(x, s, axis=-1), atol=1e-12)
    # per-row shifts broadcast over the fields
    s = np.array([0, 1, -3, 5])[:, None]
    y = fractional_group_shift(x, s)
    for i in range(4):
        np.testing.assert_allclose(y[i], np.roll(x[i], s[i, 0], axis=-1), atol=1e-12)


def test_fractional_shift_composes_and_inverts():
    rng = np.random.default_rng(1)
    x = band_limited(rng, (5, 2))
    a, b = 0.37, 1.81
    np.testing.assert_allclose(
        fractional_group_shift(fractional_group_shift(x, a), b),
        fractional_group_shift(x, a + b),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        fractional_group_shift(fractional_group_shift(x, a), -a), x, atol=1e-12
    )
    # a half-element shift lies between its neighbours' rolls, not on either
    h = fractional_group_shift(x, 0.5)
    assert not np.allclose(h, x) and not np.allclose(h, np.roll(x, 1, axis=-1))


def test_continuous_orientation_of_peaks_and_rolls():
    # a one-hot histogram at g0 has orientation g0, raw or softmaxed
    for g0 in range(G):
        h = np.full(G, -1.0)
        h[g0] = 3.0
        assert continuous_orientation(h) == pytest.approx(g0, abs=1e-9)
        assert continuous_orientation(h, softmax=True) == pytest.approx(g0, abs=1e-9)
    # a sampled cosine peaked between bins: the exact fractional peak
    g = np.arange(G)
    for g0 in (0.0, 0.25, 2.5, 6.9, 7.75):
        h = 2.0 * np.cos(2 * np.pi * (g - g0) / G) + 0.3
        assert continuous_orientation(h) == pytest.approx(g0, abs=1e-9)
        # softmax: close, not exact (aliasing of exp(cos) on 8 samples)
        assert continuous_orientation(h, softmax=True) == pytest.approx(g0, abs=0.02)


@pytest.mark.parametrize("shift", [0.3, 1.5, 2.75, 5.2, -0.4])
def test_known_fractional_rotation_is_recovered(shift):
    """Fields shifted by a known fraction of an element: the continuous orientation moves by
    exactly that amount and the aligned descriptors are unchanged; argmax cannot do this."""
    rng = np.random.default_rng(2)
    N, C = 50, 4
    f0 = band_limited(rng, (N, C))
    f1 = fractional_group_shift(f0, shift)
    o0, d0 = align_sparse(f0.reshape(N, C * G), G, "continuous")
    o1, d1 = align_sparse(f1.reshape(N, C * G), G, "continuous")
    assert o0.dtype == np.float64 and np.all((o0 >= 0) & (o0 < G))
    diff = (o1 - o0 - shift + G / 2) % G - G / 2
    np.testing.assert_allclose(diff, 0.0, atol=1e-6)
    np.testing.assert_allclose(d1, d0, atol=1e-5)
    _, a0 = align_sparse(f0.reshape(N, C * G), G, "argmax")
    _, a1 = align_sparse(f1.reshape(N, C * G), G, "argmax")
    assert np.abs(a1 - a0).max() > 1e-2


@pytest.mark.parametrize("mode,seed", [("continuous", 3), ("peak", 5)])
def test_fractional_modes_equal_argmax_at_integer_orientations(mode, seed):
    """Histograms peaked symmetrically at whole bins: continuous and peak alignment give
    argmax's orientations and descriptors."""
    rng = np.random.default_rng(seed)
    N, C = 20, 3
    g = np.arange(G)
    peaks = rng.integers(0, G, size=N)
    fields = rng.normal(size=(N, C, G))
    fields[:, 0] = 3.0 * np.cos(2 * np.pi * (g[None] - peaks[:, None]) / G)
    raw = fields.reshape(N, C * G).astype(np.float32)
    oa, da = align_sparse(raw, G, "argmax")
    om, dm = align_sparse(raw, G, mode)
    assert np.array_equal(oa, peaks)
    np.testing.assert_allclose(om, peaks, atol=1e-5)
    np.testing.assert_allclose(dm, da, atol=1e-5)


def test_peak_orientation_is_the_parabola_vertex_and_ignores_other_modes():
    g = np.arange(G)
    for g0 in (0.0, 0.3, 2.5, 3.9, 7.6, 7.95):
        d = (g - g0 + G / 2) % G - G / 2  # circular distance to g0
        h = 4.0 - d**2  # a parabola around g0: its vertex exactly
        assert peak_orientation(h) == pytest.approx(g0 % G, abs=1e-9)
        assert 0.0 <= peak_orientation(h) < G
    # two modes: the first harmonic is pulled between them, the peak is not
    h = np.array([0.0, 1.0, 5.0, 1.0, 0.0, 4.0, 0.0, 0.0])
    assert peak_orientation(h) == pytest.approx(2.0, abs=1e-12)
    assert abs(continuous_orientation(h) - 2.0) > 0.3
    # a flat histogram: the argmax (bin 0), no offset
    assert peak_orientation(np.zeros(G)) == 0.0


def test_peak_orientation_adds_integer_rolls_exactly():
    rng = np.random.default_rng(4)
    h = rng.normal(size=(200, G))
    o = peak_orientation(h)
    for s in (1, 3, 4, 7):
        o_s = peak_orientation(np.roll(h, s, axis=-1))
        np.testing.assert_allclose((o_s - o - s + G / 2) % G - G / 2, 0.0, atol=1e-12)


def test_unknown_alignment_is_an_input_error():
    with pytest.raises(InputError, match="alignment"):
        align_sparse(np.zeros((2, 16), np.float32), G, "nearest")


# ---- the shipped network on a real frame ------------------------------------------------


@pytest.fixture(scope="module", params=["ride-t", "ride-p"])
def shipped_ride_t(request):
    """The shipped equivariant networks: ride-t and the lighter ride-p (the CPU default)."""
    from ride_vo.features import default_model_path

    path = default_model_path(request.param)
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture(scope="module")
def real_crop(scared_d9):
    import cv2

    from ride_vo.eval.data import open_eval_sequence

    img = open_eval_sequence(scared_d9).left(1)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    h, w = gray.shape
    return np.ascontiguousarray(gray[h // 2 - 56 : h // 2 + 56, w // 2 - 72 : w // 2 + 72])


@pytest.mark.parametrize("alignment", ["argmax", "continuous", "peak"])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_quarter_turn_invariance_on_a_real_frame(shipped_ride_t, real_crop, alignment, k):
    """np.rot90 by k (counter-clockwise as displayed): every pixel's descriptor is the same
    after the turn and its orientation grows by k * 90 degrees, in both modes."""
    ex = RideExtractor(shipped_ride_t, max_keypoints=0, threads=1, alignment=alignment)
    img = real_crop
    f0 = ex(img)
    f1 = ex(np.ascontiguousarray(np.rot90(img, k)))
    h, w = img.shape
    # (x, y) -> after one CCW quarter turn of an image of width w: (y, w - 1 - x)
    xy = f0.keypoints.astype(np.int64)
    for i in range(k):
        width = w if i % 2 == 0 else h
        xy = np.stack([xy[:, 1], width - 1 - xy[:, 0]], axis=1)
    index1 = {tuple(p): j for j, p in enumerate(f1.keypoints.astype(np.int64))}
    j = np.array([index1[tuple(p)] for p in xy])
    assert len(f0) == len(f1) == (h - 36) * (w - 36)
    np.testing.assert_allclose(f1.descriptors[j], f0.descriptors, atol=2e-4)
    dori = (f1.orientations[j] - f0.orientations - 90.0 * k + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(dori, 0.0, atol=1e-2)
    if alignment != "argmax":  # continuous degrees, not multiples of 45
        assert np.mean(np.abs((f0.orientations + 22.5) % 45.0 - 22.5) > 1.0) > 0.5
    else:
        assert np.all(f0.orientations % 45.0 == 0.0)


def test_extractor_rejects_bad_alignment(shipped_ride_t):
    with pytest.raises(InputError, match="alignment"):
        RideExtractor(shipped_ride_t, alignment="round")


# ---- eval rotation's grouping by the distance to the nearest multiple of 45 -----------


def test_rotation_offset_groups():
    from ride_vo.eval.rotation import group_by_offset, offset_from_group, offset_group

    assert [offset_from_group(a) for a in (0, 10, 20, 25, 40, 50, 135, 340, 355)] == [
        0,
        10,
        20,
        20,
        5,
        5,
        0,
        20,
        5,
    ]
    assert [offset_group(a) for a in (0, 90, 270, 45, 315, 15, 30, 22.5)] == [
        "quarter turns",
        "quarter turns",
        "quarter turns",
        "0",
        "0",
        "15",
        "15",
        "22.5",
    ]
    pairs = [
        {"angle": float(a), "matches": 10, "mma": {3.0: acc}}
        for a, acc in ((0, 1.0), (90, 1.0), (45, 0.8), (20, 0.2), (25, 0.4), (10, 0.6))
    ]
    g = group_by_offset(pairs, [3.0])
    assert list(g) == ["quarter turns", "0", "10", "20", "off-grid", "all"]
    assert g["20"]["angles"] == [20.0, 25.0] and g["20"]["mma"][3.0] == pytest.approx(0.3)
    assert g["off-grid"]["pairs"] == 2 and g["off-grid"]["correct"] == pytest.approx(3.0)
    assert g["all"]["mma"][3.0] == pytest.approx(4.0 / 6)


def test_tracker_alignment_setting_reaches_learned_extractors_only():
    from ride_vo.tracking.config import TrackerConfig
    from ride_vo.tracking.extraction import extractor_options

    cfg = TrackerConfig.from_dict({"alignment": "continuous"})
    assert extractor_options(cfg, "ride-t", 320)["alignment"] == "continuous"
    assert "alignment" not in extractor_options(cfg, "sift", 320)
    assert "alignment" not in extractor_options(TrackerConfig(), "ride-t", 320)  # argmax


def test_tracker_alignment_auto_picks_each_networks_measured_best():
    from ride_vo.errors import InputError
    from ride_vo.tracking.config import TrackerConfig
    from ride_vo.tracking.extraction import AUTO_ALIGNMENT, extractor_options, resolve_alignment

    auto = TrackerConfig()
    assert auto.alignment == "auto"
    assert resolve_alignment(auto, "ride-p") == "peak" == AUTO_ALIGNMENT["ride-p"]
    assert extractor_options(auto, "ride-p", 320)["alignment"] == "peak"
    assert resolve_alignment(auto, "ride-t") == "argmax"
    assert resolve_alignment(auto, "sift") == ""
    # an explicit setting wins over auto, for ride-p too
    argmax = TrackerConfig.from_dict({"alignment": "argmax"})
    assert resolve_alignment(argmax, "ride-p") == "argmax"
    assert "alignment" not in extractor_options(argmax, "ride-p", 320)
    with pytest.raises(InputError, match="alignment 'round'"):
        resolve_alignment(TrackerConfig.from_dict({"alignment": "round"}), "ride-p")


def test_eval_alignment_option_runs_each_learned_method_per_mode():
    import argparse

    from ride_vo.commands.eval import _learned_options
    from ride_vo.eval.methods import expand_methods

    ms = expand_methods(["ride-t", "sift"], ["mnn"], max_keypoints=100)
    args = argparse.Namespace(alignment=["argmax", "continuous"], input_size=320, threads=1)
    out = _learned_options(ms, args)
    assert [m.label for m in out] == ["ride-t:mnn", "ride-t[continuous]:mnn", "sift:mnn"]
    cache = out[0].options.pop("network_cache")
    assert out[0].options == {"max_keypoints": 100, "input_size": 320, "threads": 1}
    assert out[1].options["alignment"] == "continuous"
    assert out[1].options["network_cache"] is cache  # the two modes share one network pass
    assert out[2].options == {"max_keypoints": 100}  # classical: untouched
    one = _learned_options(
        expand_methods(["ride-t"], ["mnn"]),
        argparse.Namespace(alignment=["argmax"], input_size=None, threads=1),
    )
    assert "network_cache" not in one[0].options  # one mode: nothing to share


def test_shared_network_pass_gives_the_same_features(shipped_ride_t, real_crop):
    """Extractors sharing a NetworkCache run the network once per image and return exactly
    what extractors of their own return, in each alignment mode."""
    from ride_vo.features.ride import NetworkCache

    cache = NetworkCache()
    shared = {
        a: RideExtractor(
            shipped_ride_t, max_keypoints=300, threads=1, alignment=a, network_cache=cache
        )
        for a in ("argmax", "continuous")
    }
    alone = {
        a: RideExtractor(shipped_ride_t, max_keypoints=300, threads=1, alignment=a)
        for a in ("argmax", "continuous")
    }
    runs = []
    for ex in shared.values():
        run = ex.run_network
        ex.run_network = lambda x, run=run: runs.append(1) or run(x)
    images = [real_crop, np.ascontiguousarray(np.rot90(real_crop)), real_crop[:, ::-1].copy()]
    for img in images:
        for a in ("argmax", "continuous"):
            f, g = shared[a](img), alone[a](img)
            for name in ("keypoints", "scores", "descriptors", "orientations"):
                np.testing.assert_array_equal(getattr(f, name), getattr(g, name))
    assert len(runs) == len(images)  # the continuous mode never ran the network
    assert (cache.hits, cache.misses) == (len(images), len(images))
    other = RideExtractor(shipped_ride_t, max_keypoints=100, threads=1, network_cache=cache)
    assert len(other(real_crop)) == 100  # other keypoint settings: not a hit
    assert cache.hits == len(images)
    with pytest.raises(InputError, match="NetworkCache"):
        RideExtractor(shipped_ride_t, network_cache={})


def test_dense_layout_refuses_continuous_alignment(tmp_path):
    """The dense graph outputs argmax-aligned descriptors, not the raw fields a fractional
    shift needs: continuous alignment is refused with one clear error, argmax works."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    pytest.importorskip("onnx")
    from ride_vo.ride.export import export_onnx
    from ride_vo.ride.network import build_model

    torch.manual_seed(0)
    m = build_model("ride-tiny").eval()
    dense = export_onnx(m, tmp_path / "tiny_dense.onnx", layout="dense")
    with pytest.raises(InputError, match="raw output layout"):
        RideExtractor(dense, alignment="continuous")
    f = RideExtractor(dense, max_keypoints=10)(np.full((48, 48), 128, np.uint8))
    assert np.all(f.orientations % 45.0 == 0.0)
