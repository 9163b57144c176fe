"""Losses of RIDE's training: known answers on tiny inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.train import losses, pairs  # noqa: E402


@pytest.mark.parametrize("method", ["fused", "checkpoint"])
def test_dual_softmax_blocks_match_dense_and_gradients(method):
    g = torch.Generator().manual_seed(0)
    da = torch.nn.functional.normalize(torch.randn(37, 8, generator=g), dim=1).requires_grad_()
    db = torch.nn.functional.normalize(torch.randn(29, 8, generator=g), dim=1).requires_grad_()
    ia = torch.tensor([0, 3, 5, 36])
    ib = torch.tensor([1, 3, 28, 0])
    loss, nn_ab, nn_ba = losses.description_loss(da, db, ia, ib, 20.0, block=5, method=method)
    s = da @ db.t() * 20
    p = torch.softmax(s, 1) * torch.softmax(s, 0)
    ref = -torch.log(p[ia, ib]).mean()
    assert torch.allclose(loss, ref, atol=1e-5)
    assert torch.equal(nn_ab, s.argmax(1)) and torch.equal(nn_ba, s.argmax(0))
    ga = torch.autograd.grad(loss, (da, db))
    gr = torch.autograd.grad(ref, (da, db))
    for a, b in zip(ga, gr):
        assert torch.allclose(a, b, atol=1e-5)
        assert a.abs().sum() > 0


def _fused(da, db, ia, ib, block):
    a, b = da.clone().requires_grad_(), db.clone().requires_grad_()
    loss, nn_ab, nn_ba = losses.description_loss(a, b, ia, ib, 20.0, block=block)
    loss.backward()
    return loss.detach(), nn_ab, nn_ba, a.grad, b.grad


def _unit(g, n, d=8):
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g), dim=1)


def test_fused_dual_softmax_work_buffers_leave_no_trace_between_calls():
    """The fused loss computes its blocks into reused buffers: a call's results must not
    point into them (a later call of another size leaves them unchanged), and the same
    inputs give the same bits whatever ran in between."""
    g = torch.Generator().manual_seed(1)
    da, db = _unit(g, 53, 8), _unit(g, 41, 8)
    db[7] = db[2]  # a tie: the first index must win in both directions
    ia, ib = torch.tensor([0, 9, 52, 17]), torch.tensor([2, 40, 7, 0])
    first = _fused(da, db, ia, ib, block=16)
    kept = [t.clone() for t in first]
    big_a, big_b = _unit(g, 90, 8), _unit(g, 77, 8)
    _fused(big_a, big_b, torch.tensor([1, 2]), torch.tensor([3, 4]), block=64)
    for t, k in zip(first, kept):
        assert torch.equal(t, k)
    again = _fused(da, db, ia, ib, block=16)
    for t, k in zip(again, kept):
        assert torch.equal(t, k)
    s = da @ db.t() * 20
    assert torch.equal(first[1], s.argmax(1)) and torch.equal(first[2], s.argmax(0))
    _, nn_ab, nn_ba = losses.description_loss(da, db, ia, ib, 20.0, block=16, method="checkpoint")
    assert torch.equal(first[1], nn_ab) and torch.equal(first[2], nn_ba)


def test_cycle_labels():
    ia = torch.tensor([0, 1, 2])
    ib = torch.tensor([2, 1, 0])
    nn_ab = torch.tensor([2, 0, 0])  # A0->B2 ok, A1->B0 wrong, A2->B0 ok
    nn_ba = torch.tensor([2, 1, 1])  # B0->A2 ok, B2->A1 (A0's round trip fails)
    assert losses.cycle_labels(ia, ib, nn_ab, nn_ba).tolist() == [0.0, 0.0, 1.0]


def test_confidence_keypoint_labels_are_the_round_trips_dual_softmax_probability():
    g = torch.Generator().manual_seed(1)
    da = torch.nn.functional.normalize(torch.randn(12, 8, generator=g), dim=1)
    db = torch.cat([da[:6], torch.nn.functional.normalize(torch.randn(6, 8, generator=g), dim=1)])
    ia = torch.tensor([0, 1, 2, 6, 7])
    ib = torch.tensor([0, 1, 2, 9, 8])  # three exact copies, two random pairs
    _, nn_ab, nn_ba, nll = losses.description_loss(da, db, ia, ib, 20.0, per_pair=True)
    cycle = losses.cycle_labels(ia, ib, nn_ab, nn_ba)
    assert cycle[:3].tolist() == [1.0, 1.0, 1.0]
    s = da @ db.t() * 20
    p = (torch.softmax(s, 1) * torch.softmax(s, 0))[ia, ib]
    conf = losses.keypoint_labels(cycle, nll, "confidence")
    assert torch.allclose(conf, cycle * p, atol=1e-5)
    assert torch.all((conf >= 0) & (conf <= cycle)) and torch.all(conf[:3] > 0)
    assert torch.equal(losses.keypoint_labels(cycle, nll, "cycle"), cycle)
    blend = losses.keypoint_labels(cycle, nll, "blend")
    assert torch.allclose(blend, cycle * (1 + p) / 2, atol=1e-5)
    assert torch.all(blend[cycle > 0] >= 0.5) and torch.all(blend[cycle == 0] == 0)
    with pytest.raises(ValueError, match="keypoint target"):
        losses.keypoint_labels(cycle, nll, "soft")


def test_peaks_labels_keep_the_confidence_only_at_its_local_maxima():
    H, W = 6, 8
    conf_map = torch.zeros(H, W)
    conf_map[1, 1], conf_map[1, 2], conf_map[2, 1] = 0.9, 0.5, 0.4  # one peak and neighbours
    conf_map[4, 6] = 0.3  # a lone weak peak, farther than the radius
    conf_map[4, 3] = 0.6  # a peak 2 px from the weak one's window edge
    ia = torch.arange(H * W)
    vals = conf_map.flatten()
    peaks = losses.local_peaks(vals, ia, (H, W), radius=2)
    assert set(torch.nonzero(peaks).flatten().tolist()) == {1 * W + 1, 4 * W + 3, 4 * W + 6}
    # pixels without a correspondence never win or block: only ia's values count
    sub = torch.tensor([1 * W + 2, 2 * W + 1])
    assert losses.local_peaks(vals[sub], sub, (H, W), radius=2).tolist() == [True, False]
    # through keypoint_labels: the confidence label at the peaks, 0 elsewhere
    cycle = (vals > 0).float()
    nll = -torch.log(vals.clamp_min(1e-6))
    lab = losses.keypoint_labels(cycle, nll, "peaks", ia, (H, W))
    conf = losses.keypoint_labels(cycle, nll, "confidence")
    assert torch.allclose(lab[peaks], conf[peaks]) and torch.all(lab[~peaks] == 0)
    with pytest.raises(ValueError, match="map shape"):
        losses.keypoint_labels(cycle, nll, "peaks")
    # maxima: the same pixels, labelled 1 (a correct round trip) instead of P
    lab1 = losses.keypoint_labels(cycle, nll, "maxima", ia, (H, W))
    assert torch.all(lab1[peaks] == 1) and torch.all(lab1[~peaks] == 0)
    # a wrong round trip is never a maximum's positive, whatever its P
    wrong = cycle.clone()
    wrong[1 * W + 1] = 0
    lab2 = losses.keypoint_labels(wrong, nll, "maxima", ia, (H, W))
    assert lab2[1 * W + 1] == 0 and lab2[1 * W + 2] == 1  # the neighbour becomes the maximum
    with pytest.raises(ValueError, match="map shape"):
        losses.keypoint_labels(cycle, nll, "maxima")


def test_pair_losses_keypoint_target_changes_only_the_keypoint_term():
    g = torch.Generator().manual_seed(2)
    raw_a = torch.randn(4, 8, 30, generator=g)
    raw_b = raw_a + 0.3 * torch.randn(4, 8, 30, generator=g)
    la, lb = torch.randn(30, generator=g), torch.randn(30, generator=g)
    ia = ib = torch.arange(20)
    rot = torch.zeros(20, dtype=torch.long)
    t_cycle = losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot)
    t_conf = losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot, keypoint_target="confidence")
    t_peaks = losses.pair_losses(
        la, lb, raw_a, raw_b, ia, ib, rot, keypoint_target="peaks", map_shape=(5, 6)
    )
    t_max = losses.pair_losses(
        la, lb, raw_a, raw_b, ia, ib, rot, keypoint_target="maxima", map_shape=(5, 6)
    )
    for k in ("orientation", "description", "positives"):
        assert torch.allclose(t_cycle[k], t_conf[k])
        assert torch.allclose(t_cycle[k], t_peaks[k])
        assert torch.allclose(t_cycle[k], t_max[k])
    assert not torch.allclose(t_cycle["keypoint"], t_max["keypoint"])  # fewer positives
    assert t_cycle["positives"] > 0
    assert not torch.allclose(t_cycle["keypoint"], t_conf["keypoint"])
    assert not torch.allclose(t_conf["keypoint"], t_peaks["keypoint"])


def test_rot90_has_target_shift_2():
    size = 40
    h_ab = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, size - 1.0], [0.0, 0.0, 1.0]])  # rot90 CCW
    img = np.random.default_rng(0).random((size, size))
    b = np.rot90(img, 1)  # numpy/torch rot90 turn counter-clockwise as displayed
    x, y = 5, 7
    xb, yb = pairs.apply_h(h_ab, np.array([[x, y]], float))[0]
    assert b[int(yb), int(xb)] == img[y, x]
    theta = pairs.local_rotation(h_ab, np.array([[3.0, 4.0], [10.0, 30.0]]))
    assert np.allclose(theta, math.pi / 2)
    assert pairs.orientation_target(theta).tolist() == [2, 2]
    # and the sampler's own rotation builds the same matrix
    m_a = pairs.view_matrix(size, ((size - 1) / 2, (size - 1) / 2))
    m_b = pairs.view_matrix(size, ((size - 1) / 2, (size - 1) / 2), rotation=math.pi / 2)
    assert np.allclose(np.linalg.inv(m_b) @ m_a, h_ab, atol=1e-9)


def test_e2cnn_sign_rot90_rolls_fields_by_plus_target():
    """A tiny RIDE on an image and its rot90: B's fields = roll(A's, +k) with k = 2, and
    the orientation loss target built from the homography is then exactly right."""
    from ride_vo.ride.network import build_model

    torch.manual_seed(0)
    model = build_model("ride-tiny").eval()
    size = 56
    border = model.config.border
    img = torch.rand(1, 1, size, size)
    img_b = torch.rot90(img, 1, dims=(2, 3))
    with torch.no_grad():
        _, ra = model(img)
        _, rb = model(img_b)
    n = size - 2 * border
    h_ab = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, size - 1.0], [0.0, 0.0, 1.0]])
    ia, ib = pairs.correspondences(h_ab, n, border)
    assert len(ia) == n * n  # a rotation by 90 degrees is a bijection of pixel centres
    pa = np.c_[ia % n, ia // n].astype(float) + border
    k = pairs.orientation_target(pairs.local_rotation(h_ab, pa))
    assert (k == 2).all()
    fa = ra[0].flatten(2)[:, :, torch.from_numpy(ia)]
    fb = rb[0].flatten(2)[:, :, torch.from_numpy(ib)]
    assert torch.allclose(torch.roll(fa, 2, dims=1), fb, atol=1e-4)
    # the loss's alignment undoes it: roll_group(B, k) == A
    kt = torch.from_numpy(k)
    assert torch.allclose(losses.roll_group(fb, kt), fa, atol=1e-4)
    # loss with the right target is the entropy of A (its minimum); a wrong one is larger
    iat, ibt = torch.from_numpy(ia), torch.from_numpy(ib)
    ha, hb = ra[0, 0].flatten(1), rb[0, 0].flatten(1)
    scale = 1.0 / (ha.std() + 1e-12)  # sharpen the near-uniform untrained histograms
    ha, hb = ha * scale, hb * scale
    right = losses.orientation_loss(ha, hb, iat, ibt, kt)
    wrong = losses.orientation_loss(ha, hb, iat, ibt, (kt + 4) % 8)
    va = torch.softmax(ha[:, iat], 0)
    entropy = -(va * torch.log(va)).sum() / (len(ia) * 8)
    assert torch.allclose(right, entropy, atol=1e-5) and wrong > right + 1e-3


def test_orientation_loss_has_gradients():
    torch.manual_seed(0)
    ha = torch.randn(8, 20, requires_grad=True)
    hb = torch.randn(8, 20, requires_grad=True)
    ia = torch.arange(10)
    ib = torch.arange(10, 20)
    loss = losses.orientation_loss(ha, hb, ia, ib, torch.full((10,), 3))
    ga, gb = torch.autograd.grad(loss, (ha, hb))
    assert ga[:, :10].abs().sum() > 0 and gb[:, 10:].abs().sum() > 0
    assert ga[:, 10:].abs().sum() == 0


@pytest.mark.parametrize("deg", [0.0, 30.0, -15.0, 100.0])
def test_continuous_target_of_known_rotations(deg):
    """A view rotated by ``deg`` about the crop centre: the exact target is deg / 45 group
    units (mod 8) at every correspondence; the discrete target is its rounding."""
    size, border = 64, 10
    src = (np.random.default_rng(1).random((200, 200)) * 255).astype(np.uint8)
    c = (99.5, 99.5)
    views = (pairs.view_matrix(size, c), pairs.view_matrix(size, c, rotation=math.radians(deg)))
    p = pairs.make_pair(src, np.random.default_rng(0), size, border, 8, pparams=None, views=views)
    assert len(p.ia) > 100
    want = (deg / 45.0) % 8
    assert np.allclose(p.rot_frac, want, atol=1e-4)
    assert (p.rot == int(np.rint(deg / 45.0)) % 8).all()


def test_fractional_roll_matches_roll_at_integers_and_shifts_a_band_limited_signal():
    x = torch.randn(8, 5, generator=torch.Generator().manual_seed(2))
    k = torch.tensor([0, 1, 3, 7, 9])
    assert torch.allclose(
        losses.roll_group_fractional(x, k.float()), losses.roll_group(x, k), atol=1e-6
    )
    g = torch.arange(8).float().view(8, 1)

    def wave(s):
        return torch.cos(2 * math.pi * (g + s) / 8) + 0.5 * torch.sin(4 * math.pi * (g + s) / 8)

    s = torch.tensor([0.25, 1.6, -0.4])
    got = losses.roll_group_fractional(wave(torch.zeros(1)).expand(8, 3), s)
    assert torch.allclose(got, wave(s.view(1, 3)), atol=1e-5)  # out[g] = x[g + shift]


def test_continuous_orientation_loss_equals_discrete_at_integer_shifts_and_is_minimal_when_the_histogram_turns():
    torch.manual_seed(0)
    ha, hb = torch.randn(8, 6), torch.randn(8, 6)
    ia = ib = torch.arange(6)
    rot = torch.tensor([0, 1, 2, 3, 5, 7])
    d = losses.orientation_loss(ha, hb, ia, ib, rot)
    c = losses.orientation_loss(ha, hb, ia, ib, rot, rot.float(), "continuous")
    assert torch.allclose(d, c, atol=1e-6)
    # A's histogram peaks at bin 2.0; B is rotated by 0.5 bins. The continuous loss prefers
    # B's histogram turned with the image (peak at 2.5) to one that stayed at 2.0, and the
    # discrete one (rounded shift 0 or 1) cannot tell them apart by much
    g = torch.arange(8).float().view(8, 1)
    peak = lambda at: 2 * torch.cos(2 * math.pi * (g - at) / 8)  # noqa: E731
    a, turned, still = peak(2.0), peak(2.5), peak(2.0)
    one = torch.arange(1)
    half = torch.tensor([0.5])
    zero = torch.tensor([0])
    lt = losses.orientation_loss(a, turned, one, one, zero, half, "continuous")
    ls = losses.orientation_loss(a, still, one, one, zero, half, "continuous")
    assert lt < ls
    entropy = -(torch.softmax(a, 0) * torch.log_softmax(a, 0)).sum() / 8
    assert torch.allclose(lt, entropy, atol=1e-5)  # the minimum: B turned back is A exactly
    with pytest.raises(ValueError):
        losses.orientation_loss(ha, hb, ia, ib, rot, None, "continuous")


def _band_limited(g, shape):
    spec = torch.fft.rfft(torch.randn(*shape, generator=g, dtype=torch.float64), dim=-2)
    spec[..., -1, :] = 0  # no Nyquist term: fractional shifts are exactly invertible
    return torch.fft.irfft(spec, n=shape[-2], dim=-2).float()


def test_peak_orientation_matches_the_inference_twin():
    from ride_vo.features.ride import peak_orientation as peak_np

    h = torch.randn(8, 200, generator=torch.Generator().manual_seed(5))
    got = losses.peak_orientation(h).numpy()
    np.testing.assert_allclose(got, peak_np(h.t().numpy()), atol=1e-6)
    assert np.all((got >= 0) & (got < 8))


def test_peak_train_alignment_aligns_fractionally_rotated_fields_exactly():
    """B's fields are A's shifted by a known fraction of an element at every
    correspondence: peak alignment (B by A's peak orientation + rot_frac) gives B the same
    descriptors as A, and a lower L_D than whole rolls by the rounded shift; argmax keeps
    the paper's path (the default)."""
    g = torch.Generator().manual_seed(6)
    C, G, N = 4, 8, 30
    raw_a = _band_limited(g, (C, G, N))
    s = torch.rand(N, generator=g, dtype=torch.float64) * 8.0
    raw_b = losses.roll_group_fractional(raw_a, -s)  # e2cnn: B = A rolled by +s
    oa = losses.peak_orientation(raw_a[0])
    da = losses.aligned_descriptors(raw_a, oa)
    db = losses.aligned_descriptors(raw_b, torch.remainder(oa + s, G))
    torch.testing.assert_close(db, da, atol=1e-5, rtol=0)
    ia = ib = torch.arange(N)
    rot = torch.remainder(torch.round(s), G).long()
    la, lb = torch.zeros(N), torch.zeros(N)
    t_arg = losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot, rot_frac=s)
    t_peak = losses.pair_losses(
        la, lb, raw_a, raw_b, ia, ib, rot, rot_frac=s, train_alignment="peak"
    )
    t_default = losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot)
    assert t_peak["description"] < t_arg["description"]
    torch.testing.assert_close(t_default["description"], t_arg["description"])
    torch.testing.assert_close(t_peak["orientation"], t_arg["orientation"])  # L_O unchanged
    with pytest.raises(ValueError, match="rot_frac"):
        losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot, train_alignment="peak")
    with pytest.raises(ValueError, match="train alignment"):
        losses.pair_losses(la, lb, raw_a, raw_b, ia, ib, rot, train_alignment="round")
