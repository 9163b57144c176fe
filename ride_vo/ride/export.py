"""Checkpoints and ONNX export of the RIDE network (needs torch, e2cnn and onnx).

Checkpoint format (a ``torch.save`` of a plain dict; keep it simple so that training and
export agree)::

    {"format": "ride-vo-checkpoint/1",
     "config": RideConfig.to_dict(),        # e.g. get_config("ride-t").to_dict()
     "model": state_dict,                   # saved with the model in eval() mode
     "info": {...}}                         # optional: step, loss, data, date ...

``save_checkpoint(model, path, info=...)`` and ``load_checkpoint(path) -> model`` (eval mode)
are the only two functions training needs. e2cnn's ``R2Conv`` keeps an expanded ``filter``
buffer in eval mode only, so ``save_checkpoint`` switches the model to eval before reading
its state dict, and ``load_checkpoint`` accepts both kinds (it recomputes the filters from
the basis coefficients after loading).

ONNX graph (``export_onnx``): input ``image`` float32 [B, 1, H, W] (dynamic B, H, W),
grayscale in [0, 1] (uint8 / 255, then (x - mean) / std with the sidecar's mean and std).
Two output layouts:

- ``"raw"`` (default, fastest, see docs/benchmarks/extract.md): ``score`` [B,1,H',W']
  (sigmoid of the group-pooled keypoint logits) and ``desc_raw`` [B, C_D*G, H', W'], the
  unaligned descriptor fields, channel = field*G + g (field 0 = orientation histogram).
  Orientation, group alignment and L2 normalisation are done in numpy at the selected
  keypoints only (``ride_vo.features.ride``).
- ``"dense"``: ``score``, ``orientation`` int64 [B,H',W'] (argmax of the histogram, in
  units of 360/G degrees counter-clockwise) and ``descriptors`` [B, D, H', W'] aligned and
  L2-normalised at every pixel.

H' = H - 2*border, W' = W - 2*border; map pixel (u, v) is image pixel (u + border, v + border).
The JSON sidecar ``<name>.json`` beside ``<name>.onnx`` carries the configuration and the
preprocessing (see ``sidecar_dict``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ride_vo.errors import InputError
from ride_vo.ride.network import (
    PlainRideNet,
    RideConfig,
    SiLKNet,
    build_model,
    get_config,
    is_rebuildable,
    orientation_index,
    random_model,
)

CHECKPOINT_FORMAT = "ride-vo-checkpoint/1"
SIDECAR_FORMAT = "ride-vo-onnx/1"
OUTPUT_LAYOUTS = {
    "raw": ["score", "desc_raw"],
    "dense": ["score", "orientation", "descriptors"],
}


# ---- checkpoints -------------------------------------------------------------------------


def save_checkpoint(
    model: nn.Module, path: str | Path, info: dict[str, Any] | None = None, **extra: Any
) -> Path:
    """Save ``model`` (RideNet or SiLKNet) as a ride-vo checkpoint.

    The model is put in eval mode for the state dict and returned to its previous mode.
    ``info`` (JSON-friendly: step, losses, data) is kept and copied into the ONNX sidecar on
    export; ``extra`` keys (e.g. ``optimizer=opt.state_dict()``) are stored alongside.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    model.train(was_training)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "config": model.config.to_dict(),
        "model": state,
        "info": dict(info or {}),
    }
    ckpt.update(extra)
    torch.save(ckpt, path)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict; InputError when the file is missing or not a checkpoint."""
    path = Path(path)
    if path.is_dir():
        raise InputError(
            f"checkpoint {path}: is a folder; expected a checkpoint file (the .pt that "
            "`ride-vo train` writes)"
        )
    if not path.is_file():
        raise InputError(f"checkpoint {path}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is an input problem
        raise InputError(f"checkpoint {path}: cannot read ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt or "model" not in ckpt:
        raise InputError(
            f"checkpoint {path}: not a ride-vo checkpoint (needs 'config' and 'model')"
        )
    return ckpt


def model_from_checkpoint_dict(ckpt: dict, source: str = "checkpoint") -> nn.Module:
    """Build the network of ``ckpt['config']`` and load ``ckpt['model']`` (eval mode)."""
    try:
        cfg = get_config(ckpt["config"])
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source}: bad configuration ({exc})") from None
    model = build_model(cfg).eval()
    state = ckpt["model"]
    # R2Conv: 'filter' buffers exist in eval mode only, and stripped checkpoints carry no
    # rebuildable entries at all; load what is there, then recompute every filter from the
    # loaded basis coefficients (train() -> eval()).
    expected = set(model.state_dict())
    missing = [k for k in expected - set(state) if not is_rebuildable(k)]
    unexpected = [k for k in set(state) - expected if not is_rebuildable(k)]
    if missing or unexpected:
        raise InputError(
            f"{source}: weights do not match configuration {cfg.name!r} "
            f"(missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})"
        )
    try:
        model.load_state_dict({k: v for k, v in state.items() if k in expected}, strict=False)
    except RuntimeError as exc:
        raise InputError(
            f"{source}: weights do not fit configuration {cfg.name!r}: {exc}"
        ) from None
    model.train()
    model.eval()
    return model


def load_checkpoint(path: str | Path) -> nn.Module:
    """Load a checkpoint written by ``save_checkpoint``: the network in eval mode, with its
    ``info`` dict attached as ``model.checkpoint_info``."""
    ckpt = read_checkpoint(path)
    model = model_from_checkpoint_dict(ckpt, f"checkpoint {path}")
    model.checkpoint_info = checkpoint_info(ckpt)
    return model


def checkpoint_info(ckpt: dict) -> dict:
    """``ckpt['info']`` plus the JSON-friendly top-level training keys of other writers'
    checkpoints (``iteration``, ``best``, ``elapsed_s``, ``data``, ``data_history``, ``train_config``)."""
    info = dict(ckpt.get("info") or {})
    for key in ("iteration", "best", "elapsed_s", "data", "data_history", "train_config"):
        if key in ckpt and key not in info:
            try:
                json.dumps(ckpt[key])
            except (TypeError, ValueError):
                continue
            info[key] = ckpt[key]
    return info


# ---- ONNX --------------------------------------------------------------------------------


class _ExportWrapper(nn.Module):
    """Plain network + the chosen output layout, as one traced module."""

    def __init__(self, plain: nn.Module, config: RideConfig, layout: str) -> None:
        super().__init__()
        self.plain = plain
        self.config = config
        self.layout = layout

    def forward(self, x: torch.Tensor):
        logits, raw = self.plain(x)
        return self.heads(logits, raw)

    def heads(self, logits: torch.Tensor, raw: torch.Tensor):
        """The graph's tail: (logits [B,1,H,W], raw [B,C_D,G,H,W]) -> the layout's outputs."""
        score = torch.sigmoid(logits)
        B, _, _, H, W = raw.shape
        C = self.config.desc_fields
        G = self.config.group_order if self.config.equivariant else 1
        if self.layout == "raw":
            return score, raw.reshape(B, C * G, H, W)
        if G > 1:
            orient = orientation_index(raw)
            # alignment as a gather over a doubled group axis (ONNX-friendly, no modulo)
            doubled = torch.cat([raw, raw], dim=2)
            g = torch.arange(G, device=raw.device).view(1, 1, G, 1, 1)
            idx = (g + orient.view(B, 1, 1, H, W)).expand(B, C, G, H, W)
            desc = torch.gather(doubled, 2, idx).reshape(B, C * G, H, W)
        else:
            orient = torch.zeros_like(logits[:, 0], dtype=torch.long)
            desc = raw.reshape(B, C * G, H, W)
        return score, orient, F.normalize(desc, dim=1)


def plain_network(
    model_or_checkpoint: nn.Module | str | Path,
) -> tuple[nn.Module, RideConfig, dict]:
    """(plain eval-mode network, config, checkpoint info) from a model or a checkpoint path."""
    if isinstance(model_or_checkpoint, (str, Path)):
        model = load_checkpoint(model_or_checkpoint)
    else:
        model = model_or_checkpoint
    info = dict(getattr(model, "checkpoint_info", {}) or {})
    if isinstance(model, PlainRideNet):
        plain = model.eval()
    elif isinstance(model, SiLKNet):
        plain = model.eval()
    else:
        plain = model.export_plain()
    return plain, model.config, info


def sidecar_dict(
    config: RideConfig,
    layout: str,
    mean: float = 0.0,
    std: float = 1.0,
    training: dict | None = None,
    opset: int | None = None,
) -> dict:
    """What a runtime needs besides the graph: configuration and preprocessing.

    ``input``: grayscale (BGR is converted with cv2.COLOR_BGR2GRAY), uint8 -> float32
    ``x / 255``, then ``(x - mean) / std``; layout [B, 1, H, W]. ``border``: map pixel
    (u, v) = image pixel (u + border, v + border), integer pixel centres.
    """
    G = config.group_order if config.equivariant else 1
    return {
        "format": SIDECAR_FORMAT,
        "name": config.name,
        "config": config.to_dict(),
        "equivariant": config.equivariant,
        "border": config.border,
        "group_order": G,
        "desc_fields": config.desc_fields,
        "descriptor_dim": config.descriptor_dim,
        "orientation_unit_deg": 360.0 / G if config.equivariant else None,
        "orientation_sense": "counter-clockwise as displayed (image y down)",
        "input": {
            "name": "image",
            "layout": "NCHW",
            "channels": "gray",
            "bgr_to_gray": "cv2.COLOR_BGR2GRAY",
            "scale": 1.0 / 255.0,
            "mean": float(mean),
            "std": float(std),
        },
        "output_layout": layout,
        "outputs": OUTPUT_LAYOUTS[layout],
        "desc_channel_order": "field * group_order + g",
        "opset": opset,
        "training": dict(training or {}),
    }


def sidecar_path(onnx_path: str | Path) -> Path:
    from ride_vo.ride.onnx_split import model_files

    return model_files(Path(onnx_path))["sidecar"]


def export_onnx(
    model_or_checkpoint: nn.Module | str | Path,
    out_path: str | Path,
    layout: str = "raw",
    opset: int = 17,
    mean: float = 0.0,
    std: float = 1.0,
    training: dict | None = None,
    sample_size: tuple[int, int] = (96, 80),
    sparse_head: bool = True,
) -> Path:
    """Write ``out_path`` (one ONNX file, dynamic B, H, W) and its JSON sidecar.

    model_or_checkpoint: a RideNet/SiLKNet/PlainRideNet or a checkpoint path.
    layout: "raw" or "dense" (see the module docstring). mean/std: input normalisation
    after /255 (the network must have been trained with the same). training: extra info
    for the sidecar (merged over the checkpoint's ``info``). sample_size: (w, h) of the
    tracing input; any size >= 2*border+1 works at run time. sparse_head: for the raw
    layout, also write the trunk/head split (:func:`write_sparse_head`).
    """
    from ride_vo.ride.onnx_split import model_files

    if layout not in OUTPUT_LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(OUTPUT_LAYOUTS)}, not {layout!r}")
    out_path = Path(out_path)
    if out_path.suffix != ".onnx":
        # its companions are named from its stem: x.bin's sidecar would be x.onnx's
        raise InputError(f"export {out_path}: the output must end in .onnx")
    plain, cfg, info = plain_network(model_or_checkpoint)
    info.update(training or {})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = _ExportWrapper(plain, cfg, layout).eval()
    w, h = sample_size
    x = torch.rand(1, 1, h, w)
    names = OUTPUT_LAYOUTS[layout]
    dyn = {"image": {0: "batch", 2: "height", 3: "width"}}
    for n in names:
        hw = (1, 2) if n == "orientation" else (2, 3)
        dyn[n] = {0: "batch", hw[0]: "out_height", hw[1]: "out_width"}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            (x,),
            str(out_path),
            input_names=["image"],
            output_names=names,
            dynamic_axes=dyn,
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
            external_data=False,
        )
    side = sidecar_dict(cfg, layout, mean, std, info, opset)
    sidecar_path(out_path).write_text(json.dumps(side, indent=2) + "\n")
    # an int8 copy quantised from the file this export replaces is stale now
    files = model_files(out_path)
    for role in ("int8", "int8_sidecar", "int8_trunk", "int8_trunk_sidecar"):
        files[role].unlink(missing_ok=True)
    if sparse_head and layout == "raw":
        write_sparse_head(out_path)
    return out_path


def write_sparse_head(out_path: Path) -> bool:
    """Split a raw-layout export into ``<stem>.trunk.onnx`` + ``<stem>.head.onnx``
    (:mod:`ride_vo.ride.onnx_split`; the extractor then runs the descriptor head at the
    kept keypoints only); a split left from an earlier export of that path is removed
    first. False where the graph has no Conv -> Relu -> Conv descriptor head to split."""
    from ride_vo.ride.onnx_split import head_path, split_descriptor_head, trunk_path

    t = trunk_path(out_path)
    for stale in (t, t.with_suffix(".json"), head_path(out_path)):
        stale.unlink(missing_ok=True)
    try:
        split_descriptor_head(out_path)
    except ValueError:
        return False
    return True


def export_random(config: str | RideConfig, out_path: str | Path, seed: int = 0, **kw: Any) -> Path:
    """Export random weights of a configuration (for tests and speed benchmarks), with
    BatchNorm statistics calibrated on smooth noise (``network.random_model``)."""
    model = random_model(config, seed)
    training = {"weights": "random", "seed": seed}
    training.update(kw.pop("training", None) or {})
    return export_onnx(model, out_path, training=training, **kw)
