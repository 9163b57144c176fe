"""Field pruning: a smaller steerable network initialised from a trained larger one.

A RIDE network's channels come in regular fields of the cyclic group (8 channels each).
Keeping a subset of a layer's output fields, and the matching input fields of the layer
after it, gives a network of the same shape with fewer fields whose every kept filter is
exactly the trained one: e2cnn stores an R2Conv's coefficients as
``[out_fields, in_fields, basis]`` (one block per field pair when all fields share one
representation), so selecting fields is an index selection, and the pruned network is still
exactly equivariant. What the dropped fields contributed is lost; fine-tuning (with the
larger network as a teacher, ``ride_vo.ride.train``) recovers it.

Which fields to keep: per layer, the fields whose activations carry the most energy into
the next layer (``field_importance``: the RMS of the field's post-ReLU activation on sample
images times the norm of the next layer's coefficients that read it).
"""

from __future__ import annotations

import numpy as np
import torch

from ride_vo.ride.network import RideConfig, build_model, get_config


def _layers(cfg: RideConfig) -> list[dict]:
    """The network's convolutions in order: state-dict prefix, BatchNorm prefix (or None),
    the index of the field group their output belongs to, and their input's group.

    Field groups: ``b0`` .. ``b7`` the backbone convs' outputs, ``kh`` / ``dh`` the heads'
    5x5 outputs, ``kp`` / ``desc`` the heads' 1x1 outputs (never pruned: the score's group
    pooling and the descriptor size depend on them), ``in`` the image."""
    out, prev = [], "in"
    for i in range(2 * len(cfg.fields)):
        conv = f"backbone.{3 * i}"
        out.append({"conv": conv, "bn": f"backbone.{3 * i + 1}", "group": f"b{i}", "in": prev})
        prev = f"b{i}"
    for head, g, last in (("keypoint_head", "kh", "kp"), ("descriptor_head", "dh", "desc")):
        out.append({"conv": f"{head}.0", "bn": f"{head}.1", "group": g, "in": prev})
        out.append({"conv": f"{head}.3", "bn": None, "group": last, "in": g})
    return out


def group_sizes(cfg: RideConfig) -> dict[str, int]:
    """Fields per group (see ``_layers``)."""
    sizes = {"in": 1, "kp": 1, "desc": cfg.desc_fields, "kh": cfg.head_fields,
             "dh": cfg.head_fields}  # fmt: skip
    for i in range(2 * len(cfg.fields)):
        sizes[f"b{i}"] = cfg.fields[i // 2]
    return sizes


def check_prunable(src: RideConfig, dst: RideConfig) -> None:
    """Raise ValueError unless ``dst`` is ``src`` with fewer (or as many) fields per layer."""
    if not (src.equivariant and dst.equivariant):
        raise ValueError("field pruning needs equivariant (RIDE) configurations")
    if (src.group_order, src.kernel_size, src.desc_fields) != (
        dst.group_order,
        dst.kernel_size,
        dst.desc_fields,
    ):
        raise ValueError(
            f"{dst.name} is not a pruned {src.name}: group order, kernel size and descriptor "
            "fields must be equal"
        )
    ss, ds = group_sizes(src), group_sizes(dst)
    if any(ds[g] > ss[g] for g in ss):
        raise ValueError(f"{dst.name} has more fields than {src.name} in some layer")


def _coefficients(state: dict, conv: str, n_out: int, n_in: int) -> torch.Tensor:
    w = state[f"{conv}.weights"]
    return w.view(n_out, n_in, -1)


@torch.no_grad()
def field_importance(model: torch.nn.Module, images: torch.Tensor) -> dict[str, np.ndarray]:
    """Per prunable group, one score per field: the RMS of the field's activation (after
    BatchNorm and ReLU, in eval mode) over ``images`` [B,1,H,W] in [0, 1], times the norm of
    the coefficients of every layer that reads the field."""
    from e2cnn import nn as enn

    cfg = model.config
    G = cfg.group_order
    sizes = group_sizes(cfg)
    was = model.training
    model.eval()
    rms: dict[str, np.ndarray] = {}
    mods = dict(model.named_modules())
    hooks = []

    def hook_for(group: str):
        def hook(_m, _inp, out):
            t = out.tensor if isinstance(out, enn.GeometricTensor) else out
            B, C, H, W = t.shape
            e = t.view(B, C // G, G, H, W).pow(2).mean(dim=(0, 2, 3, 4)).sqrt()
            rms[group] = e.cpu().numpy()

        return hook

    for layer in _layers(cfg):
        if layer["bn"] is not None:
            relu = mods[_relu_name(layer["bn"])]
            hooks.append(relu.register_forward_hook(hook_for(layer["group"])))
    try:
        model(images)
    finally:
        for h in hooks:
            h.remove()
        model.train(was)
    state = {k: v for k, v in model.state_dict().items() if k.endswith(".weights")}
    reads: dict[str, np.ndarray] = {}
    for layer in _layers(cfg):
        src = layer["in"]
        if src == "in":
            continue
        c = _coefficients(state, layer["conv"], sizes[layer["group"]], sizes[src])
        n = c.pow(2).sum(dim=(0, 2)).cpu().numpy()
        reads[src] = reads.get(src, 0.0) + n
    return {g: rms[g] * np.sqrt(reads[g]) for g in rms}


def _relu_name(bn: str) -> str:
    prefix, idx = bn.rsplit(".", 1)
    return f"{prefix}.{int(idx) + 1}"


def keep_fields(importance: dict[str, np.ndarray], dst: RideConfig) -> dict[str, np.ndarray]:
    """The fields to keep per group: the most important ``dst`` has room for, in their
    original order."""
    sizes = group_sizes(dst)
    keep = {}
    for g, score in importance.items():
        top = np.argsort(-np.asarray(score), kind="stable")[: sizes[g]]
        keep[g] = np.sort(top)
    return keep


def prune_state(
    state: dict, src: str | RideConfig | dict, dst: str | RideConfig | dict, keep: dict
) -> dict:
    """The learned state of ``dst`` from ``src``'s (``eval_state_dict`` form: coefficients
    and BatchNorm statistics), keeping the fields ``keep[group]`` of every pruned group.
    The BatchNorms' channel-index buffers follow from the layout, not from training: load
    the result with ``load_pruned``, which takes them from the network it loads into."""
    src, dst = get_config(src), get_config(dst)
    check_prunable(src, dst)
    ss = group_sizes(src)
    full = {g: np.arange(n) for g, n in ss.items()}
    sel = {g: np.asarray(keep.get(g, full[g])) for g in ss}
    ds = group_sizes(dst)
    for g, idx in sel.items():
        if len(idx) != ds[g]:
            raise ValueError(f"group {g}: keeping {len(idx)} fields, {dst.name} has {ds[g]}")
    out = {}
    for layer in _layers(src):
        g, gi = layer["group"], layer["in"]
        c = _coefficients(state, layer["conv"], ss[g], ss[gi])
        c = c[torch.as_tensor(sel[g])][:, torch.as_tensor(sel[gi])]
        out[f"{layer['conv']}.weights"] = c.reshape(-1).clone()
        if layer["bn"] is None:
            continue
        for key, v in state.items():
            if key.startswith(layer["bn"] + ".batch_norm_"):
                leaf = key.rsplit(".", 1)[1]
                out[key] = v.clone() if leaf == "num_batches_tracked" else v[sel[g]].clone()
    return out


def load_pruned(model: torch.nn.Module, state: dict) -> None:
    """Load a ``prune_state`` result into ``model`` (a network of its configuration), with
    the BatchNorms' channel-index buffers of ``model``'s own layout."""
    from ride_vo.ride.train.trainer import load_eval_state_dict

    own = model.state_dict()
    derived = {k: v.clone() for k, v in own.items() if ".indices_" in k}
    load_eval_state_dict(model, {**derived, **state})


def pruned_model(
    model: torch.nn.Module, dst: str | RideConfig | dict, images: torch.Tensor
) -> tuple[torch.nn.Module, dict[str, np.ndarray]]:
    """``dst`` built and initialised from the trained ``model`` by field pruning, keeping
    each layer's most important fields on ``images``. Returns the model (eval mode) and
    the kept fields per group."""
    small = build_model(dst)
    keep = prune_into(small, model, images)
    return small.eval(), keep


def prune_into(small: torch.nn.Module, model: torch.nn.Module, images: torch.Tensor) -> dict:
    """Initialise ``small`` from the trained ``model`` by field pruning, keeping each
    layer's most important fields on ``images``. Returns the kept fields per group."""
    from ride_vo.ride.train.trainer import eval_state_dict

    keep = keep_fields(field_importance(model, images), small.config)
    load_pruned(small, prune_state(eval_state_dict(model), model.config, small.config, keep))
    return keep
