"""The RIDE network: output geometry, configurations, MACs, alignment functions."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.network import (  # noqa: E402
    CONFIGS,
    align_descriptors,
    build_model,
    count_macs,
    count_macs_per_pixel,
    count_parameters,
    describe_configs,
    format_config_table,
    get_config,
    orientation_index,
    random_model,
)


@pytest.mark.parametrize("name", ["ride-tiny", "silk-tiny"])
def test_output_size_is_input_minus_twice_border(name):
    m = random_model(name)
    b = get_config(name).border
    assert b == (18 if name.startswith("ride") else 9)
    with torch.no_grad():
        for h, w in [(40, 41), (67, 53)]:
            logits, raw = m(torch.rand(1, 1, h, w))
            assert logits.shape == (1, 1, h - 2 * b, w - 2 * b)
            cfg = get_config(name)
            G = cfg.group_order if cfg.equivariant else 1
            assert raw.shape == (1, cfg.desc_fields, G, h - 2 * b, w - 2 * b)


def test_map_pixel_sits_at_image_pixel_plus_18():
    """An impulse at image pixel (x0, y0) changes exactly the map pixels whose 37 x 37
    receptive field contains it: u in [x0 - 36, x0], centred on u = x0 - 18."""
    m = random_model("ride-tiny").export_plain().double()  # (e2cnn shares basis caches)
    h, w = 90, 100
    x0, y0 = 61, 47
    base = torch.rand(1, 1, h, w, dtype=torch.float64)
    bumped = base.clone()
    bumped[0, 0, y0, x0] += 1.0
    with torch.no_grad():
        _, r0 = m(base)
        _, r1 = m(bumped)
    changed = (r1 - r0).abs().amax(dim=(0, 1, 2)) > 0
    vs, us = torch.nonzero(changed, as_tuple=True)
    assert (us.min().item(), us.max().item()) == (x0 - 36, x0)
    assert (vs.min().item(), vs.max().item()) == (y0 - 36, y0)
    assert (us.min() + us.max()).item() / 2 == x0 - 18
    assert (vs.min() + vs.max()).item() / 2 == y0 - 18


def test_macs_and_parameters_per_configuration(capsys):
    # (building ride and ride-l takes e2cnn 5-15 s: `ride-vo export --info` prints them all)
    rows = {r["name"]: r for r in describe_configs(["ride-t", "ride-tiny"])}
    with capsys.disabled():
        print("\n" + format_config_table(list(rows.values())))
    ride = count_macs_per_pixel("ride")
    assert count_macs_per_pixel("ride-t") <= 0.25 * ride  # the budget for ride-t
    assert rows["ride-t"]["ratio_to_ride"] <= 0.25
    assert count_macs_per_pixel("ride-l") == pytest.approx(4.0 * ride, rel=0.01)
    assert get_config("ride").descriptor_dim == 128 and get_config("ride-l").descriptor_dim == 256
    assert rows["ride-t"]["descriptor_dim"] == 64
    assert rows["ride-t"]["params"] < rows["ride-t"]["plain_params"]
    # exact count agrees with the dense count for large images
    r = count_macs("ride", 4036, 4036) / (4000 * 4000 * count_macs_per_pixel("ride"))
    assert 1.0 < r < 1.03


def test_mac_count_known_answer():
    # ride-tiny by hand: fields 1,1,2,2 -> 8,8,16,16 channels, 5x5 kernels, heads 2 fields
    per_px = 25 * (1 * 8 + 3 * 8 * 8 + 8 * 16 + 3 * 16 * 16)
    per_px += 2 * 25 * 16 * 16 + 16 * 8 + 16 * 16
    assert count_macs_per_pixel("ride-tiny") == per_px
    # a 1x1-only check on the exact count: first conv on a 10x10 input gives 6x6 outputs
    assert count_macs("ride-tiny", 37, 37) > count_macs_per_pixel("ride-tiny")


def test_parameters_are_steerable_coefficients():
    m = build_model("ride-tiny")
    plain = m.eval().export_plain()
    n_plain = sum(p.numel() for p in plain.parameters())
    assert count_parameters(m) < n_plain  # weight sharing over the group


def test_plain_export_matches_equivariant_network():
    m = random_model("ride-tiny", seed=4)
    p = m.export_plain()
    x = torch.rand(1, 1, 50, 60)
    with torch.no_grad():
        a, b = m(x), p(x)
    assert (a[0] - b[0]).abs().max() < 1e-5 and (a[1] - b[1]).abs().max() < 1e-5


def test_align_descriptors_definition():
    raw = torch.randn(2, 3, 8, 4, 5)
    o = orientation_index(raw)
    assert o.shape == (2, 4, 5) and torch.equal(o, raw[:, 0].argmax(1))
    al = align_descriptors(raw, o).view(2, 3, 8, 4, 5)
    b, y, x = 1, 2, 3
    expect = torch.roll(raw[b, :, :, y, x], -int(o[b, y, x]), dims=1)
    assert torch.equal(al[b, :, :, y, x], expect)
    assert torch.all(orientation_index(al) == 0)


def test_configs_and_errors():
    assert set(CONFIGS) >= {"ride", "ride-l", "ride-t", "silk", "ride-tiny", "silk-tiny"}
    assert get_config(get_config("ride").to_dict()) == get_config("ride")
    with pytest.raises(ValueError, match="unknown network configuration"):
        get_config("nope")
