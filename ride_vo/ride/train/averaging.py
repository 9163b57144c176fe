"""Weight averaging of checkpoints of one network: a uniform "soup", optionally with the
BatchNorm statistics measured again on training pairs.

Averaging is linear in every parameter, and RIDE's steerable convolutions are linear in
their basis coefficients, so the average of equivariant networks is exactly as equivariant
as each of them. The average is only useful for checkpoints that share a training
trajectory (fine-tunes of one state, or states of one run), whose weights lie in one basin.

``average_state_dicts(states) -> state``: floating-point entries are averaged (weights and
BatchNorm running statistics); integer entries (e2cnn's index buffers, BatchNorm's batch
counters) must agree and are taken from the first. ``recalibrate_batchnorm(model, batches)``
measures every BatchNorm layer's running statistics again as a cumulative mean over the
given input batches (``torch.optim.swa_utils.update_bn``: train-mode forward passes, no
gradients).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

__all__ = ["average_state_dicts", "recalibrate_batchnorm"]


def average_state_dicts(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The uniform average of state dicts with the same keys and shapes."""
    if not states:
        raise ValueError("nothing to average")
    keys = list(states[0])
    for i, sd in enumerate(states[1:], 1):
        if set(sd) != set(keys):
            diff = sorted(set(sd) ^ set(keys))[:3]
            raise ValueError(f"state {i} has other entries than state 0 ({diff})")
    out: dict[str, torch.Tensor] = {}
    for k in keys:
        vals = [sd[k] for sd in states]
        if any(v.shape != vals[0].shape for v in vals):
            raise ValueError(f"{k}: shapes differ ({[tuple(v.shape) for v in vals]})")
        if vals[0].is_floating_point():
            out[k] = torch.stack([v.float() for v in vals]).mean(0).to(vals[0].dtype)
        elif "num_batches_tracked" in k:
            out[k] = vals[0].clone()
        else:
            if any(not torch.equal(v, vals[0]) for v in vals[1:]):
                raise ValueError(f"{k}: integer entries differ between the states")
            out[k] = vals[0].clone()
    return out


def recalibrate_batchnorm(model: torch.nn.Module, batches: Iterable[torch.Tensor]) -> int:
    """Measure every BatchNorm layer's running mean and variance again over ``batches``
    (cumulative averages: ``torch.optim.swa_utils.update_bn``). Returns the number of
    batches; the model is left in eval mode."""
    from torch.optim.swa_utils import update_bn

    n = 0

    def counted() -> Iterable[torch.Tensor]:
        nonlocal n
        for x in batches:
            n += 1
            yield x

    update_bn(counted(), model)
    model.eval()
    has_bn = any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
    if n == 0 and has_bn:
        raise ValueError("no batches to measure the BatchNorm statistics on")
    return n
