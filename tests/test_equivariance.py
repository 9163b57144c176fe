"""Rotation equivariance of RIDE, tested on ride-tiny with random (BatchNorm-calibrated)
weights in eval mode.

e2cnn convention (checked here): rotating the image counter-clockwise as displayed by
k * 45 degrees rolls every regular field by +k along the group axis at the matching pixel;
torch.rot90(x, 1, dims=(-2, -1)) is a 90-degree counter-clockwise rotation as displayed
(row 0 goes to the left column), i.e. k = 2.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.network import (  # noqa: E402
    align_descriptors,
    orientation_index,
    random_model,
)

G = 8


@pytest.fixture(scope="module")
def net():
    return random_model("ride-tiny", seed=0)


def _smooth_image(h, w, seed, sigma=2.5):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma)
    return (img - img.min()) / (img.max() - img.min())


def _clear_max(hist, rel=0.3):
    """Pixels whose histogram top-1 exceeds top-2 by ``rel`` histogram std (no argmax ties)."""
    s = torch.sort(hist, dim=0).values
    return (s[-1] - s[-2]) > rel * hist.std(dim=0)


def test_rot90_is_ccw_as_displayed():
    a = torch.zeros(3, 4)
    a[0, 3] = 1  # top-right corner
    assert torch.rot90(a, 1, dims=(0, 1))[0, 0] == 1  # goes to top-left: counter-clockwise


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_multiples_are_exact(net, k):
    x = torch.from_numpy(_smooth_image(75, 91, seed=k))[None, None]
    xr = torch.rot90(x, k, dims=(2, 3))
    with torch.no_grad():
        l0, r0 = net(x)
        l1, r1 = net(xr)
    scale = l0.abs().max()
    # score map rotates exactly with the image (same map-to-image offset of 18 px)
    assert l1.shape[-2:] == torch.rot90(l0, k, dims=(2, 3)).shape[-2:]
    assert (l1 - torch.rot90(l0, k, dims=(2, 3))).abs().max() < 1e-5 * scale
    s0, s1 = torch.sigmoid(l0), torch.sigmoid(l1)
    assert (s1 - torch.rot90(s0, k, dims=(2, 3))).abs().max() < 1e-5
    # raw fields: spatially rotated and rolled by +2k along the group axis
    r0r = torch.roll(torch.rot90(r0, k, dims=(3, 4)), 2 * k, dims=2)
    assert (r1 - r0r).abs().max() < 1e-5 * r0.abs().max()
    # aligned descriptors at corresponding pixels agree where the histogram max is clear
    o0 = torch.rot90(orientation_index(r0), k, dims=(1, 2))
    o1 = orientation_index(r1)
    d0 = torch.nn.functional.normalize(
        torch.rot90(align_descriptors(r0, orientation_index(r0)), k, dims=(2, 3)), dim=1
    )
    d1 = torch.nn.functional.normalize(align_descriptors(r1, o1), dim=1)
    clear = _clear_max(r1[0, 0])
    assert clear.float().mean() > 0.5  # most pixels are tested
    assert torch.all(((o1 - o0) % G)[0][clear] == (2 * k) % G)
    cos = (d0 * d1).sum(1)[0]
    assert cos[clear].min() > 0.999


def test_rot45_is_close_but_not_exact(net):
    """45 degrees needs interpolation of the image (cv2.warpAffine, bilinear) and the 5x5
    filters are only approximately steerable by 45 degrees: agreement is high, not exact.

    Measured on this fixture (ride-tiny seed 0, 129 px smooth noise, interior disc, run with
    ``pytest -s``): score-logit correlation 0.854, orientation shifted by +1 at 81 % of
    clear pixels, aligned-descriptor cosine with the true shift 0.924 (mean) against 0.393
    for unrelated pixels. Bounds are set a little below the measured values. (A trained
    network, smoother than random weights, should do better.)
    """
    N = 129
    img = _smooth_image(N, N, seed=10)
    c = (N - 1) / 2
    M = cv2.getRotationMatrix2D((c, c), 45, 1.0)  # positive = counter-clockwise as displayed
    rot = cv2.warpAffine(img, M, (N, N), flags=cv2.INTER_LINEAR)
    with torch.no_grad():
        l0, r0 = net(torch.from_numpy(img)[None, None])
        l1, r1 = net(torch.from_numpy(rot)[None, None])
    l0, l1, r0, r1 = l0[0, 0].numpy(), l1[0, 0].numpy(), r0[0].numpy(), r1[0].numpy()
    Hm = l0.shape[0]
    ys, xs = np.mgrid[:Hm, :Hm]
    cm = (Hm - 1) / 2
    inside = (xs - cm) ** 2 + (ys - cm) ** 2 < (Hm / 2 - 12) ** 2
    P = np.stack([xs[inside] + 18, ys[inside] + 18, np.ones(inside.sum())])  # image px
    Q = (M @ P) - 18  # map px in the rotated map
    qx, qy = Q[0].astype(np.float32)[None], Q[1].astype(np.float32)[None]
    l1s = cv2.remap(l1, qx, qy, cv2.INTER_LINEAR)[0]
    corr = np.corrcoef(l0[inside], l1s)[0, 1]
    qi = np.round(Q).astype(int)
    h0 = r0[0][:, inside]
    h1 = r1[0][:, qi[1], qi[0]]
    o0, o1 = h0.argmax(0), h1.argmax(0)
    srt = np.sort(h0, 0)
    clear = (srt[-1] - srt[-2]) > 0.3 * h0.std(0)
    shift_ok = ((o1 - o0) % G == 1)[clear].mean()

    def aligned(r, o):
        idx = (np.arange(G)[None, :, None] + o[None, None, :]) % G
        d = np.take_along_axis(r, np.broadcast_to(idx, (r.shape[0], G, o.size)), axis=1)
        d = d.reshape(r.shape[0] * G, -1)
        return d / np.linalg.norm(d, axis=0)

    d0 = aligned(r0[:, :, inside], o0)
    d1 = aligned(r1[:, :, qi[1], qi[0]], (o0 + 1) % G)  # the true shift for +45 degrees
    cos = (d0 * d1).sum(0)
    unrelated = (d0 * d1[:, np.random.default_rng(0).permutation(d1.shape[1])]).sum(0)
    print(
        f"45 deg: corr {corr:.3f} shift {shift_ok:.3f} cos {cos.mean():.3f} vs {unrelated.mean():.3f}"
    )
    assert corr > 0.80
    assert shift_ok > 0.75
    assert cos.mean() > 0.88 and cos.mean() > unrelated.mean() + 0.3
    assert cos.mean() < 0.9999  # not exact: interpolation and 45-degree steering error
