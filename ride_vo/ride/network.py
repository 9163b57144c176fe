"""RIDE: a rotation-equivariant VGG-np-4 on the cyclic group C8 (paper, Method section).

Layout (SiLK's VGG-np-4 with the RIDE changes): 4 blocks of two 5x5 steerable convs, no
padding, no pooling, no bias, BatchNorm before ReLU; a keypoint head and a descriptor head
(5x5 conv -> BN -> ReLU -> 1x1 conv) on the shared backbone. Nine 5x5 convs on every path
shrink each side by 2 px, so an H x W input gives (H - 36) x (W - 36) maps and map pixel
(u, v) sits at image pixel (u + 18, v + 18) (integer = pixel-centre coordinates, OpenCV's
convention; add 0.5 for the corner-origin convention).

Field layout (e2cnn): channel = field * G + g, the G channels of a regular field contiguous.
Rotating the image counter-clockwise (as displayed) by k * 360/G degrees rolls each field by
+k along the group axis, so group alignment is ``roll(field, -argmax(V))``, where V is the
first descriptor field (the orientation histogram).

``SiLKNet`` is the upright baseline (SiLK-dagger): the same layout with ordinary 3x3 convs,
conv -> ReLU -> BN with bias, 64-64-128-128 channels, 128-d descriptors, border 9 px.
"""

from __future__ import annotations

import numbers
import warnings
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

GROUP_ORDER = 8

# e2cnn 0.2.3 indexes with uint8 masks while building its bases (harmless, noisy)
warnings.filterwarnings("ignore", message="indexing with dtype torch.uint8", category=UserWarning)


@dataclass(frozen=True)
class RideConfig:
    name: str
    fields: tuple[int, int, int, int]  # regular fields per backbone block
    head_fields: int  # fields of the 5x5 conv in each head
    desc_fields: int  # C_D: descriptor fields (descriptor dim = C_D * G)
    group_order: int = GROUP_ORDER
    kernel_size: int = 5
    equivariant: bool = True

    @property
    def descriptor_dim(self) -> int:
        return self.desc_fields * (self.group_order if self.equivariant else 1)

    @property
    def border(self) -> int:
        """Pixels lost per side: 9 convs, (k - 1) / 2 each."""
        return 9 * (self.kernel_size - 1) // 2

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS: dict[str, RideConfig] = {
    # the paper's RIDE: channels = fields x 8 = SiLK's 64, 64, 128, 128; 128-d descriptors
    "ride": RideConfig("ride", (8, 8, 16, 16), 16, 16),
    # RIDE-L: twice the fields, 256-d descriptors
    "ride-l": RideConfig("ride-l", (16, 16, 32, 32), 32, 32),
    # ours for CPU: half the fields (heads 7 fields, so that the MACs stay under a quarter of
    # ride's: with heads of 8 the first conv and the keypoint 1x1 make it 25.03 %), 64-d
    "ride-t": RideConfig("ride-t", (4, 4, 8, 8), 7, 8),
    # SiLK-dagger baseline: plain 3x3 convs, channels as SiLK's VGG-np-4
    "silk": RideConfig("silk", (64, 64, 128, 128), 128, 128, 1, 3, False),
    # ride-t with 5 fields in the last backbone block and the heads (51 % of ride-t's trunk
    # MACs): for CPUs without VNNI; initialised by field pruning from ride-t (ride.prune)
    "ride-n": RideConfig("ride-n", (4, 4, 5, 5), 5, 8),
    # ride-t with 4 fields everywhere after the first block, heads of 4 (39 % of ride-t's
    # trunk MACs): the same, one step smaller
    "ride-p": RideConfig("ride-p", (4, 4, 4, 4), 4, 8),
    # the upright counterpart of ride-t for CPU: ride-t's channels (fields x 8), 64-d
    "silk-t": RideConfig("silk-t", (32, 32, 64, 64), 56, 64, 1, 3, False),
    # a very small network for tests
    "ride-tiny": RideConfig("ride-tiny", (1, 1, 2, 2), 2, 2),
    "silk-tiny": RideConfig("silk-tiny", (8, 8, 16, 16), 16, 16, 1, 3, False),
}


def get_config(name_or_config: str | RideConfig | dict) -> RideConfig:
    """The configuration of a name in ``CONFIGS``, or of a ``RideConfig.to_dict()`` (as
    stored in checkpoints); ValueError naming the problem for anything else."""
    if isinstance(name_or_config, RideConfig):
        return name_or_config
    if isinstance(name_or_config, dict):
        return _config_from_dict(name_or_config)
    if isinstance(name_or_config, str) and name_or_config in CONFIGS:
        return CONFIGS[name_or_config]
    raise ValueError(
        f"unknown network configuration {name_or_config!r}; choose from {sorted(CONFIGS)}"
    )


def _config_from_dict(d: dict) -> RideConfig:
    """``RideConfig(**d)`` after checking every key and value, so that a damaged or foreign
    configuration is one clear ValueError, not a KeyError or an e2cnn error at build time."""
    import dataclasses

    name = d.get("name")
    what = f"network configuration {name!r}" if isinstance(name, str) else "network configuration"
    known = [f.name for f in dataclasses.fields(RideConfig)]
    required = [f.name for f in dataclasses.fields(RideConfig)
                if f.default is dataclasses.MISSING]  # fmt: skip
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{what}: missing {', '.join(map(repr, missing))}")
    unknown = sorted(str(k) for k in d if k not in known)
    if unknown:
        raise ValueError(f"{what}: unknown keys {', '.join(map(repr, unknown))}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what}: 'name' must be a non-empty string, not {name!r}")

    def count(key: str, value) -> int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{what}: {key!r} must be an integer >= 1, not {value!r}")
        return int(value)

    fields = d["fields"]
    if not isinstance(fields, (list, tuple)) or len(fields) != 4:
        raise ValueError(
            f"{what}: 'fields' must be 4 integers >= 1 (one per block), not {fields!r}"
        )
    out = {"name": name, "fields": tuple(count("fields", v) for v in fields)}
    for key in ("head_fields", "desc_fields", "group_order", "kernel_size"):
        if key in d:
            out[key] = count(key, d[key])
    out["equivariant"] = d.get("equivariant", True)
    if not isinstance(out["equivariant"], bool):
        raise ValueError(f"{what}: 'equivariant' must be true or false, not {out['equivariant']!r}")
    return RideConfig(**out)


class RideNet(nn.Module):
    """Steerable backbone + heads. ``forward`` returns
    ``(score_logits [B,1,H',W'], desc_raw [B,C_D,G,H',W'])``: keypoint logits after group
    max-pooling, and the unaligned descriptor fields (field 0 = orientation histogram logits).
    """

    def __init__(self, config: str | RideConfig = "ride") -> None:
        super().__init__()
        from e2cnn import gspaces
        from e2cnn import nn as enn

        self.config = cfg = get_config(config)
        if not cfg.equivariant:
            raise ValueError(f"{cfg.name} is not an equivariant configuration; use SiLKNet")
        self.gspace = gs = gspaces.Rot2dOnR2(N=cfg.group_order)
        k = cfg.kernel_size

        def regular(n: int):
            return enn.FieldType(gs, n * [gs.regular_repr])

        def conv_bn_relu(t_in, t_out, ks):
            return [
                enn.R2Conv(t_in, t_out, kernel_size=ks, padding=0, bias=False),
                enn.InnerBatchNorm(t_out),
                enn.ReLU(t_out, inplace=True),
            ]

        self.in_type = enn.FieldType(gs, [gs.trivial_repr])
        layers = []
        t = self.in_type
        for n in cfg.fields:
            for _ in range(2):
                t_out = regular(n)
                layers += conv_bn_relu(t, t_out, k)
                t = t_out
        self.backbone = enn.SequentialModule(*layers)
        head_t = regular(cfg.head_fields)
        self.keypoint_head = enn.SequentialModule(
            *conv_bn_relu(t, head_t, k),
            enn.R2Conv(head_t, regular(1), kernel_size=1, padding=0, bias=False),
        )
        self.descriptor_head = enn.SequentialModule(
            *conv_bn_relu(t, head_t, k),
            enn.R2Conv(head_t, regular(cfg.desc_fields), kernel_size=1, padding=0, bias=False),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from e2cnn import nn as enn

        G = self.config.group_order
        f = self.backbone(enn.GeometricTensor(x, self.in_type))
        k = self.keypoint_head(f).tensor  # B, G, H', W'
        d = self.descriptor_head(f).tensor  # B, C_D*G, H', W'
        B, _, H, W = d.shape
        score_logits = k.amax(dim=1, keepdim=True)  # group pooling
        return score_logits, d.view(B, self.config.desc_fields, G, H, W)

    def export_plain(self) -> PlainRideNet:
        """The same network as plain Conv2d/BatchNorm2d/ReLU (eval mode, identical output)."""
        self.eval()
        return PlainRideNet(
            self.config,
            self.backbone.export(),
            self.keypoint_head.export(),
            self.descriptor_head.export(),
        ).eval()


class PlainRideNet(nn.Module):
    """RIDE after ``e2cnn`` export: ordinary convolutions, same outputs as ``RideNet``."""

    def __init__(self, config: RideConfig, backbone, keypoint_head, descriptor_head) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone
        self.keypoint_head = keypoint_head
        self.descriptor_head = descriptor_head

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        G = self.config.group_order
        f = self.backbone(x)
        k = self.keypoint_head(f)
        d = self.descriptor_head(f)
        B, _, H, W = d.shape
        return k.amax(dim=1, keepdim=True), d.view(B, self.config.desc_fields, G, H, W)


class SiLKNet(nn.Module):
    """SiLK-dagger: VGG-np-4 with 3x3 convs (conv -> ReLU -> BN, bias), upright descriptors.

    Same output signature as ``RideNet`` with G = 1 and no orientation field semantics.
    """

    def __init__(self, config: str | RideConfig = "silk") -> None:
        super().__init__()
        self.config = cfg = get_config(config)
        if cfg.equivariant:
            raise ValueError(f"{cfg.name} is an equivariant configuration; use RideNet")
        k = cfg.kernel_size

        def conv_relu_bn(c_in, c_out):
            return [
                nn.Conv2d(c_in, c_out, k, padding=0, bias=True),
                nn.ReLU(True),
                nn.BatchNorm2d(c_out),
            ]

        layers, c = [], 1
        for n in cfg.fields:
            for _ in range(2):
                layers += conv_relu_bn(c, n)
                c = n
        self.backbone = nn.Sequential(*layers)
        self.keypoint_head = nn.Sequential(
            *conv_relu_bn(c, cfg.head_fields), nn.Conv2d(cfg.head_fields, 1, 1)
        )
        self.descriptor_head = nn.Sequential(
            *conv_relu_bn(c, cfg.head_fields), nn.Conv2d(cfg.head_fields, cfg.desc_fields, 1)
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.backbone(x)
        k = self.keypoint_head(f)
        d = self.descriptor_head(f)
        B, C, H, W = d.shape
        return k, d.view(B, C, 1, H, W)

    def export_plain(self) -> SiLKNet:
        return self.eval()


def is_rebuildable(key: str) -> bool:
    """State-dict entries that the network rebuilds from its configuration and parameters:
    e2cnn's sampled steerable bases and the expanded filters / biases (eval mode only).
    A checkpoint without them loads exactly (see ``strip_rebuildable``)."""
    return key.endswith((".filter", ".expanded_bias")) or "sampled_basis" in key


def strip_rebuildable(state: dict) -> dict:
    """``state`` without the entries :func:`is_rebuildable` names (ride-t: 3.2 MB -> 0.15 MB)."""
    return {k: v for k, v in state.items() if not is_rebuildable(k)}


def build_model(config: str | RideConfig | dict) -> nn.Module:
    """A fresh ``RideNet`` or ``SiLKNet`` for a configuration name (see ``CONFIGS``)."""
    cfg = get_config(config)
    return RideNet(cfg) if cfg.equivariant else SiLKNet(cfg)


def calibrate_batchnorm(model: nn.Module, images: torch.Tensor) -> nn.Module:
    """Set every BatchNorm's running statistics to those of ``images`` [B,1,H,W] (one
    cumulative pass, no gradient) and return the model in eval mode.

    Gives random-weight networks (tests, speed benchmarks) normalised activations instead
    of the default mean 0 / variance 1 statistics, under which deep ReLU stacks die or blow up.
    """
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        model(images)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    return model.eval()


def random_model(config: str | RideConfig | dict, seed: int = 0, size: int = 96) -> nn.Module:
    """A random-weight network (eval mode) with BatchNorm calibrated on smooth random images
    (deterministic for a seed): for tests and timing, not for features that mean anything."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = build_model(config)
    x = torch.rand(4, 1, size, size, generator=gen)
    x = F.avg_pool2d(F.pad(x, (2, 2, 2, 2), mode="reflect"), 5, stride=1)  # smooth a little
    return calibrate_batchnorm(model, x)


# ---- orientation and group alignment (pure tensor functions, ONNX-exportable) ----------


def orientation_index(desc_raw: torch.Tensor) -> torch.Tensor:
    """argmax of the orientation histogram (field 0): [B,C_D,G,H,W] -> [B,H,W] int64."""
    return desc_raw[:, 0].argmax(dim=1)


def align_descriptors(desc_raw: torch.Tensor, orient: torch.Tensor) -> torch.Tensor:
    """Group alignment: roll every field by -orient along the group axis, flatten.

    desc_raw [B,C_D,G,H,W], orient [B,H,W] integer shifts -> [B, C_D*G, H, W] (not yet
    normalised). ``aligned[:, f, g] = desc_raw[:, f, (g + orient) % G]``.
    """
    B, C, G, H, W = desc_raw.shape
    g = torch.arange(G, device=desc_raw.device).view(1, 1, G, 1, 1)
    idx = (g + orient.view(B, 1, 1, H, W)) % G
    aligned = torch.gather(desc_raw, 2, idx.expand(B, C, G, H, W))
    return aligned.reshape(B, C * G, H, W)


def dense_outputs(model: nn.Module, image: torch.Tensor):
    """Inference outputs: score map (sigmoid) [B,1,H',W'], orientation index [B,H',W'],
    L2-normalised aligned descriptors [B,D,H',W']."""
    logits, raw = model(image)
    if raw.shape[2] > 1:
        orient = orientation_index(raw)
        desc = align_descriptors(raw, orient)
    else:
        orient = torch.zeros_like(logits[:, 0], dtype=torch.long)
        desc = raw.flatten(1, 2)
    return torch.sigmoid(logits), orient, F.normalize(desc, dim=1)


def _conv_layers(config: str | RideConfig) -> list[tuple[int, int, int, int]]:
    """Every convolution of the dense network as (c_in, c_out, kernel, depth) where depth is
    the number of size-reducing convs before it (its output is input - 2*depth*r - 2r)."""
    cfg = get_config(config)
    G = cfg.group_order if cfg.equivariant else 1
    k = cfg.kernel_size
    layers, c, depth = [], 1, 0
    for n in cfg.fields:
        for _ in range(2):
            layers.append((c, n * G, k, depth))
            c, depth = n * G, depth + 1
    h = cfg.head_fields * G
    layers.append((c, h, k, depth))  # keypoint head 5x5
    layers.append((h, G, 1, depth + 1))  # keypoint 1x1 (G channels, then group pooling)
    layers.append((c, h, k, depth))  # descriptor head 5x5
    layers.append((h, cfg.desc_fields * G, 1, depth + 1))  # descriptor 1x1
    return layers


def count_macs_per_pixel(config: str | RideConfig) -> float:
    """Multiply-accumulates per output pixel of the dense network (convolutions only),
    ignoring that early layers' maps are slightly larger (see ``count_macs``)."""
    return float(sum(ci * co * k * k for ci, co, k, _ in _conv_layers(config)))


def count_macs(config: str | RideConfig, height: int, width: int) -> int:
    """Exact multiply-accumulates of the convolutions for one ``height`` x ``width`` input
    (every conv evaluated on its own, larger-than-final output map)."""
    cfg = get_config(config)
    r = (cfg.kernel_size - 1) // 2
    total = 0
    for ci, co, k, depth in _conv_layers(cfg):
        shrink = 2 * r * depth + (k - 1)
        total += ci * co * k * k * max(height - shrink, 0) * max(width - shrink, 0)
    return total


def count_parameters(model: nn.Module) -> int:
    """Learnable parameters (for ``RideNet``: the steerable basis coefficients + BatchNorm
    affine; the exported plain network has more weights, tied by the constraint)."""
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def describe_configs(names: list[str] | None = None) -> list[dict]:
    """Parameter counts and MACs of each configuration (builds each network once).

    Returns dicts with name, descriptor_dim, border (px per side), params (learnable),
    plain_params (weights of the exported plain network), macs_per_mpix (dense count per
    megapixel of output, in GMAC), macs_640x512 (exact, GMAC) and ratio_to_ride.
    """
    names = list(CONFIGS) if names is None else names
    ride_macs = count_macs_per_pixel("ride")
    rows = []
    for name in names:
        cfg = get_config(name)
        model = build_model(cfg).eval()
        plain = model.export_plain()
        rows.append(
            {
                "name": cfg.name,
                "descriptor_dim": cfg.descriptor_dim,
                "border": cfg.border,
                "params": count_parameters(model),
                "plain_params": int(sum(p.numel() for p in plain.parameters())),
                "macs_per_mpix": count_macs_per_pixel(cfg) * 1e6 / 1e9,
                "macs_640x512": count_macs(cfg, 512, 640) / 1e9,
                "ratio_to_ride": count_macs_per_pixel(cfg) / ride_macs,
            }
        )
    return rows


def format_config_table(rows: list[dict]) -> str:
    """A plain-text table of ``describe_configs`` rows."""
    head = f"{'config':<10} {'D':>4} {'border':>6} {'params':>10} {'plain':>10} {'GMAC/Mpx':>9} {'GMAC@640x512':>13} {'x ride':>7}"
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['name']:<10} {r['descriptor_dim']:>4} {r['border']:>6} {r['params']:>10,} "
            f"{r['plain_params']:>10,} {r['macs_per_mpix']:>9.1f} {r['macs_640x512']:>13.1f} "
            f"{r['ratio_to_ride']:>7.3f}"
        )
    return "\n".join(lines)
