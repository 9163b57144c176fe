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


def test_cycle_labels():
    ia = torch.tensor([0, 1, 2])
    ib = torch.tensor([2, 1, 0])
    nn_ab = torch.tensor([2, 0, 0])  # A0->B2 ok, A1->B0 wrong, A2->B0 ok
    nn_ba = torch.tensor([2, 1, 1])  # B0->A2 ok, B2->A1 (A0's round trip fails)
    assert losses.cycle_labels(ia, ib, nn_ab, nn_ba).tolist() == [0.0, 0.0, 1.0]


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
