"""RIDE's training losses (paper, Method: L = lambda_O L_O + L_D + L_K).

Shapes: ``desc_raw`` [C_D, G, N] for one image (N = H' * W' map pixels, row-major), the
correspondences ``ia``, ``ib`` [M] flat map indices, ``rot`` [M] the ground-truth C_G shift
of B relative to A at each correspondence (e2cnn: B's fields are A's rolled by +rot).

* ``orientation_loss``: histogram alignment on the UNaligned first field:
  ``V_A' = softmax(V_A)``, ``V_B' = roll(softmax(V_B), -rot)`` and
  ``L_O = -1/(M G) sum V_A' log V_B'`` (RELF's released code compares already aligned
  tensors, which makes the target wrong; here the histograms are the raw field 0).
  That is the paper's discrete target: ``rot`` is the local rotation rounded to the
  nearest group element, so under the training rotations (+-22.5 deg) it is 0 almost
  everywhere. The continuous target (``orientation_target="continuous"``) shifts B's
  logits back by the exact local rotation ``rot_frac`` in group units (a fractional DFT
  shift along the group axis) before the softmax, so the target stays a distribution and
  asks the histogram to turn with the image between the elements too.
* ``description_loss``: ``-log P(i_A, i_B)`` averaged over the correspondences, with
  ``P = softmax_rows(S) * softmax_cols(S)``, ``S = D_A D_B^T / T`` on L2-normalised
  descriptors and T = 1/20. S is never held whole: it is built in row blocks, and each
  block is recomputed in backward (``torch.utils.checkpoint``, or the equivalent fused
  backward that is the default), so memory is O(block * N) instead of O(N^2). The same
  pass gives the mutual nearest neighbours.
* ``keypoint_loss``: BCE of the score logits against the cycle-consistency labels (a
  correspondence is positive when A's and B's mutual nearest neighbours are each other and
  equal the ground truth), over the pixels that have a correspondence, A's and B's terms
  summed. That is SiLK's and the paper's target (``keypoint_target="cycle"``). With
  ``keypoint_target="confidence"`` the label of a correct round trip is the dual-softmax
  probability ``P(i_A, i_B)`` of the correspondence (detached) instead of 1, so the score
  ranks pixels by how distinctive their correct match is, not only whether it is correct;
  ``"blend"`` labels it (1 + P) / 2; ``"peaks"`` keeps the confidence label only where it is
  the largest within the tracker's NMS window on A's map (the other pixels get 0), so the
  score map is asked for separate local maxima at the most distinctive pixels instead of a
  smooth confidence surface.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint


def roll_group(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``out[..., g, m] = x[..., (g + shift[m]) % G, m]`` = torch.roll(x, -shift) per column.

    ``x`` [..., G, M], ``shift`` [M] integer.
    """
    G = x.shape[-2]
    g = torch.arange(G, device=x.device).view(G, 1)
    idx = (g + shift.view(1, -1)) % G
    return torch.gather(x, -2, idx.expand(x.shape))


def roll_group_fractional(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``roll_group`` by a real ``shift`` [M], band-limited: a DFT along the group axis,
    ``out = irfft(rfft(x) * exp(2 pi i k shift / G))`` (so ``out[g] = x[g + shift]`` for the
    trigonometric interpolant of ``x``; the Nyquist term keeps its real part). Equal to
    ``roll_group`` at integer shifts. Applied to logits, a softmax after it stays a
    distribution that is as sharp as before, unlike interpolating probabilities.
    """
    G = x.shape[-2]
    k = torch.arange(G // 2 + 1, device=x.device, dtype=torch.float64).view(-1, 1)
    phase = torch.exp(2j * torch.pi * k * shift.to(torch.float64).view(1, -1) / G)
    spec = torch.fft.rfft(x.to(torch.float64), dim=-2) * phase
    return torch.fft.irfft(spec, n=G, dim=-2).to(x.dtype)


ORIENTATION_TARGETS = ("discrete", "continuous")


def orientation_loss(
    hist_a: torch.Tensor,
    hist_b: torch.Tensor,
    ia: torch.Tensor,
    ib: torch.Tensor,
    rot: torch.Tensor,
    rot_frac: torch.Tensor | None = None,
    target: str = "discrete",
) -> torch.Tensor:
    """Histogram alignment loss. ``hist_*`` [G, N] raw logits of field 0 (unaligned).

    ``target="discrete"`` (the paper): B's histogram is rolled back by the nearest element
    ``rot``; ``"continuous"``: by the exact shift ``rot_frac`` (group units).
    """
    G = hist_a.shape[0]
    va = torch.softmax(hist_a[:, ia].float(), dim=0)
    if target == "discrete":
        log_vb = torch.log_softmax(hist_b[:, ib].float(), dim=0)
        log_vb = roll_group(log_vb, rot)  # roll(softmax(V_B), -rot): back into A's frame
    elif target == "continuous":
        if rot_frac is None:
            raise ValueError("orientation target 'continuous' needs rot_frac")
        shifted = roll_group_fractional(hist_b[:, ib].float(), rot_frac)  # B's logits, back
        log_vb = torch.log_softmax(shifted, dim=0)
    else:
        raise ValueError(f"orientation target {target!r} is not one of {ORIENTATION_TARGETS}")
    return -(va * log_vb).sum() / (max(ia.numel(), 1) * G)


def aligned_descriptors(desc_raw: torch.Tensor, orient: torch.Tensor) -> torch.Tensor:
    """[C_D, G, N] raw fields, [N] orientation -> [N, C_D*G] aligned, L2-normalised.

    An integer ``orient`` rolls every field by -orient (argmax alignment); a floating one
    shifts them fractionally (``roll_group_fractional``: peak alignment)."""
    C, G, N = desc_raw.shape
    if orient.is_floating_point():
        d = roll_group_fractional(desc_raw, orient)
    else:
        d = roll_group(desc_raw, orient)  # every field rolled by -orient
    return F.normalize(d.reshape(C * G, N).t().float(), dim=1)


TRAIN_ALIGNMENTS = ("argmax", "peak")


def peak_orientation(hist: torch.Tensor) -> torch.Tensor:
    """[G, N] histograms -> [N] float orientation in [0, G): the argmax bin plus the vertex
    of the parabola through it and its two circular neighbours (clipped to +-0.5), the
    torch twin of ``ride_vo.features.ride.peak_orientation``."""
    G = hist.shape[0]
    v = hist.detach().to(torch.float64)
    g = v.argmax(0)
    left = v.gather(0, ((g - 1) % G).view(1, -1))[0]
    mid = v.gather(0, g.view(1, -1))[0]
    right = v.gather(0, ((g + 1) % G).view(1, -1))[0]
    den = left - 2.0 * mid + right
    off = torch.where(den < 0, 0.5 * (left - right) / torch.where(den < 0, den, -1.0), 0.0)
    return torch.remainder(g + off.clamp(-0.5, 0.5), G)


def _block_stats(da: torch.Tensor, db: torch.Tensor, inv_temp: float):
    """One row block: (row_lse [blk], col_lse [N_B], row argmax [blk], col max, col argmax)."""
    s = (da @ db.t()) * inv_temp  # [blk, N_B]
    with torch.no_grad():
        vmax, imax = s.max(dim=0)
        amax = s.argmax(dim=1)
    return torch.logsumexp(s, dim=1), torch.logsumexp(s, dim=0), amax, vmax, imax


_SCRATCH: dict[tuple, torch.Tensor] = {}


def _scratch(slot: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
    """A reusable [rows, cols] work buffer (contents undefined) of ``like``'s dtype and device.

    The dual-softmax blocks are tens of MB each: on the CPU a fresh tensor of that size
    comes from ``mmap`` and is paged in on first touch, which cost more than the arithmetic
    (an elementwise pass over 2,048 x 4,096 floats: ~30-50 ms fresh against 2-12 ms into a
    kept buffer). The buffers are scratch only: nothing returned or saved for backward
    points into them."""
    key = (slot, like.device, like.dtype)
    buf = _SCRATCH.get(key)
    if buf is None or buf.numel() < rows * cols:
        buf = torch.empty(rows * cols, dtype=like.dtype, device=like.device)
        _SCRATCH[key] = buf
    return buf[: rows * cols].view(rows, cols)


class _FusedDualSoftmaxLSE(torch.autograd.Function):
    """Row/column log-sum-exp of S = da db^T * t in row blocks, S recomputed in backward.

    The same memory bound as checkpointing each block, with fewer passes over S: the
    forward keeps no block; the backward rebuilds each block once and forms
    dL/dS = g_row * softmax_rows(S) + g_col * softmax_cols(S) from the saved LSEs. Each
    block is computed into reused work buffers (:func:`_scratch`), with the same operations
    as the plain expressions, so the results are the same to the bit.
    """

    @staticmethod
    def forward(ctx, da, db, inv_temp: float, block: int):
        row_parts, col_parts, nn_ab = [], [], []
        best_v = torch.full((db.shape[0],), -float("inf"), device=db.device, dtype=da.dtype)
        nn_ba = torch.zeros(db.shape[0], dtype=torch.long, device=db.device)
        nb = db.shape[0]
        for i in range(0, da.shape[0], block):
            n = min(block, da.shape[0] - i)
            s = torch.mm(da[i : i + n], db.t(), out=_scratch("s", n, nb, da)).mul_(inv_temp)
            # column maxima (B's best A within the block) as row maxima of S^T: the same
            # values and first-index ties as s.max(dim=0), several times faster on the CPU
            st = _scratch("t", nb, n, da)
            st.copy_(s.t())
            vmax, imax = st.max(dim=1)
            rmax, ramax = s.max(dim=1)  # row maxima: A's best B
            nn_ab.append(ramax)
            e = _scratch("e", n, nb, da)
            torch.sub(s, rmax[:, None], out=e)
            row_parts.append(rmax + e.exp_().sum(1).log())
            torch.sub(s, vmax[None, :], out=e)
            col_parts.append(vmax + e.exp_().sum(0).log())
            better = vmax > best_v
            best_v = torch.where(better, vmax, best_v)
            nn_ba = torch.where(better, imax + i, nn_ba)
        row_lse = torch.cat(row_parts)
        col_lse = torch.logsumexp(torch.stack(col_parts), dim=0)
        nn_ab = torch.cat(nn_ab)
        ctx.save_for_backward(da, db, row_lse, col_lse)
        ctx.inv_temp, ctx.block = inv_temp, block
        ctx.mark_non_differentiable(nn_ab, nn_ba)
        return row_lse, col_lse, nn_ab, nn_ba

    @staticmethod
    def backward(ctx, g_row, g_col, _g1, _g2):
        da, db, row_lse, col_lse = ctx.saved_tensors
        t, block = ctx.inv_temp, ctx.block
        if g_row is None:
            g_row = torch.zeros_like(row_lse)
        if g_col is None:
            g_col = torch.zeros_like(col_lse)
        grad_a = torch.empty_like(da)
        grad_b = torch.zeros_like(db)
        nb = db.shape[0]
        for i in range(0, da.shape[0], block):
            n = min(block, da.shape[0] - i)
            a = da[i : i + n]
            s = torch.mm(a, db.t(), out=_scratch("s", n, nb, da)).mul_(t)
            gs = _scratch("e", n, nb, da)
            torch.sub(s, row_lse[i : i + n, None], out=gs)
            gs.exp_().mul_(g_row[i : i + n, None])
            gs.add_(s.sub_(col_lse[None, :]).exp_().mul_(g_col[None, :]))
            grad_a[i : i + n] = (gs @ db) * t
            grad_b.addmm_(gs.t(), a, alpha=t)
        return grad_a, grad_b, None, None


def dual_softmax_stats(
    da: torch.Tensor,
    db: torch.Tensor,
    inv_temp: float = 20.0,
    block: int = 2048,
    method: str = "fused",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Row and column log-sum-exp of S = da db^T * inv_temp, and mutual nearest neighbours.

    ``da`` [N_A, D], ``db`` [N_B, D] (normalised). Returns (row_lse [N_A], col_lse [N_B],
    nn_ab [N_A] best B for each A, nn_ba [N_B] best A for each B); only the LSEs carry
    gradients. Row blocks of ``block`` rows bound the memory to O(block * N_B): with
    ``method="checkpoint"`` each block goes through ``torch.utils.checkpoint`` (recomputed
    in backward); ``"fused"`` (default, about a third fewer passes over S on CPU) does
    the same recomputation in a hand-written backward; ``"dense"`` keeps S whole.
    """
    if method == "fused":
        return _FusedDualSoftmaxLSE.apply(da, db, inv_temp, block)
    row_parts, col_parts, nn_ab = [], [], []
    best_v = torch.full((db.shape[0],), -float("inf"), device=db.device)
    nn_ba = torch.zeros(db.shape[0], dtype=torch.long, device=db.device)
    grad = torch.is_grad_enabled() and (da.requires_grad or db.requires_grad)
    if method == "dense":
        block = da.shape[0]
    elif method != "checkpoint":
        raise ValueError(f"method must be fused, checkpoint or dense, not {method!r}")
    for i in range(0, da.shape[0], block):
        blk = da[i : i + block]
        if method == "checkpoint" and grad:
            r, c, am, vmax, imax = checkpoint(_block_stats, blk, db, inv_temp, use_reentrant=False)
        else:
            r, c, am, vmax, imax = _block_stats(blk, db, inv_temp)
        row_parts.append(r)
        col_parts.append(c)
        nn_ab.append(am)
        better = vmax > best_v
        best_v = torch.where(better, vmax, best_v)
        nn_ba = torch.where(better, imax + i, nn_ba)
    row_lse = torch.cat(row_parts)
    col_lse = torch.logsumexp(torch.stack(col_parts), dim=0)
    return row_lse, col_lse, torch.cat(nn_ab), nn_ba


def description_loss(
    da: torch.Tensor,
    db: torch.Tensor,
    ia: torch.Tensor,
    ib: torch.Tensor,
    inv_temp: float = 20.0,
    block: int = 2048,
    method: str = "fused",
    per_pair: bool = False,
):
    """NLL of the dual-softmax at the correspondences; also returns (nn_ab, nn_ba), and
    with ``per_pair`` the [M] NLL of each correspondence last.

    -log P(i, j) = row_lse(i) + col_lse(j) - 2 S(i, j).
    """
    row_lse, col_lse, nn_ab, nn_ba = dual_softmax_stats(da, db, inv_temp, block, method)
    s_pos = (da[ia] * db[ib]).sum(1) * inv_temp
    nll = row_lse[ia] + col_lse[ib] - 2 * s_pos
    mean = nll.mean() if ia.numel() else da.sum() * 0.0
    return (mean, nn_ab, nn_ba, nll) if per_pair else (mean, nn_ab, nn_ba)


def cycle_labels(
    ia: torch.Tensor, ib: torch.Tensor, nn_ab: torch.Tensor, nn_ba: torch.Tensor
) -> torch.Tensor:
    """[M] float: 1 where MNN(i_A) = i_B and MNN(i_B) = i_A (the round trip is right)."""
    return ((nn_ab[ia] == ib) & (nn_ba[ib] == ia)).float()


KEYPOINT_TARGETS = ("cycle", "confidence", "blend", "peaks", "maxima")
PEAK_RADIUS = 2  # the tracker's NMS radius (network-input px)


def local_peaks(
    values: torch.Tensor, idx: torch.Tensor, shape: tuple[int, int], radius: int = PEAK_RADIUS
) -> torch.Tensor:
    """[M] bool: ``values`` (placed at flat pixels ``idx`` of an ``shape`` = (H, W) map; the
    other pixels count as -1) is positive and the largest within ``radius`` (a square
    window, as max-pool NMS)."""
    H, W = shape
    grid = values.new_full((H * W,), -1.0)
    grid[idx] = values
    pooled = F.max_pool2d(grid.view(1, 1, H, W), 2 * radius + 1, stride=1, padding=radius)
    return (values > 0) & (values >= pooled.flatten()[idx])


def keypoint_labels(
    cycle: torch.Tensor,
    nll: torch.Tensor,
    target: str = "cycle",
    ia: torch.Tensor | None = None,
    shape: tuple[int, int] | None = None,
) -> torch.Tensor:
    """[M] labels of the correspondences: ``cycle`` (0/1 round trips, SiLK),
    ``confidence`` (the round trip times ``P = exp(-nll)``, the dual-softmax probability of
    the ground-truth pair, in [0, 1], no gradient), ``blend`` (their mean: a correct
    round trip is labelled (1 + P) / 2, so it stays above every failed one), ``peaks``
    (the confidence label where it is a local maximum on A's map, see :func:`local_peaks`;
    needs A's pixel indices ``ia`` and the map ``shape``) or ``maxima`` (1 at those same
    local maxima, 0 elsewhere; the same inputs)."""
    if target == "cycle":
        return cycle
    p = torch.exp(-nll.detach().float()).clamp(0.0, 1.0)
    conf = cycle * p
    if target == "confidence":
        return conf
    if target == "blend":
        return cycle * (1.0 + p) / 2.0
    if target in ("peaks", "maxima"):
        if ia is None or shape is None:
            raise ValueError(
                f"keypoint target {target!r} needs the pixel indices and the map shape"
            )
        peaks = local_peaks(conf, ia, shape).float()
        return conf * peaks if target == "peaks" else cycle * peaks
    raise ValueError(f"keypoint target {target!r} is not one of {KEYPOINT_TARGETS}")


def keypoint_loss(
    logit_a: torch.Tensor,
    logit_b: torch.Tensor,
    ia: torch.Tensor,
    ib: torch.Tensor,
    labels: torch.Tensor,
) -> torch.Tensor:
    """BCE over pixels with a correspondence, A's term + B's term. ``logit_*`` [N]."""
    if ia.numel() == 0:
        return logit_a.sum() * 0.0
    la = F.binary_cross_entropy_with_logits(logit_a[ia].float(), labels)
    lb = F.binary_cross_entropy_with_logits(logit_b[ib].float(), labels)
    return la + lb


def pair_losses(
    logits_a: torch.Tensor,
    logits_b: torch.Tensor,
    raw_a: torch.Tensor,
    raw_b: torch.Tensor,
    ia: torch.Tensor,
    ib: torch.Tensor,
    rot: torch.Tensor,
    inv_temp: float = 20.0,
    block: int = 2048,
    rot_frac: torch.Tensor | None = None,
    orientation_target: str = "discrete",
    keypoint_target: str = "cycle",
    map_shape: tuple[int, int] | None = None,
    train_alignment: str = "argmax",
) -> dict[str, torch.Tensor]:
    """All three losses for one pair.

    ``logits_*`` [N] keypoint logits, ``raw_*`` [C_D, G, N] unaligned descriptor fields.
    Descriptor alignment: A by its own estimated orientation (argmax of V_A, as at
    inference); B at each correspondence by A's orientation there plus the ground-truth
    shift, elsewhere by its own estimate. For G = 1 (SiLK) nothing is rolled and L_O = 0.
    ``orientation_target``: "discrete" (the paper) or "continuous" (needs ``rot_frac``).
    ``keypoint_target``: "cycle" (the paper), "confidence", "blend", "peaks" or "maxima"
    (see ``keypoint_labels``; "peaks" and "maxima" need ``map_shape``, A's map (H, W)).
    ``train_alignment``: "argmax" (the paper: whole rolls, B at the correspondences by A's
    argmax plus the rounded ``rot``) or "peak" (fractional shifts by ``peak_orientation``,
    B at the correspondences by A's peak orientation plus the exact ``rot_frac``, as
    inference with ``alignment="peak"`` aligns them). Returns {"orientation",
    "description", "keypoint", "positives" (fraction of correct round trips, whichever
    target)}.
    """
    G = raw_a.shape[1]
    if train_alignment not in TRAIN_ALIGNMENTS:
        raise ValueError(f"train alignment {train_alignment!r} is not one of {TRAIN_ALIGNMENTS}")
    with torch.no_grad():
        if train_alignment == "peak" and G > 1:
            if rot_frac is None:
                raise ValueError("train alignment 'peak' needs rot_frac")
            oa = peak_orientation(raw_a[0])
            ob = peak_orientation(raw_b[0])
            ob[ib] = torch.remainder(oa[ia] + rot_frac.to(oa.dtype), G)
        else:
            oa = raw_a[0].argmax(0)
            ob = raw_b[0].argmax(0).clone()
            ob[ib] = (oa[ia] + rot) % G
    da = aligned_descriptors(raw_a, oa)
    db = aligned_descriptors(raw_b, ob)
    l_d, nn_ab, nn_ba, nll = description_loss(da, db, ia, ib, inv_temp, block, per_pair=True)
    cycle = cycle_labels(ia, ib, nn_ab, nn_ba)
    labels = keypoint_labels(cycle, nll, keypoint_target, ia, map_shape)
    l_k = keypoint_loss(logits_a, logits_b, ia, ib, labels)
    if G > 1:
        l_o = orientation_loss(raw_a[0], raw_b[0], ia, ib, rot, rot_frac, orientation_target)
    else:
        l_o = logits_a.sum() * 0.0
    return {
        "orientation": l_o,
        "description": l_d,
        "keypoint": l_k,
        "positives": cycle.mean() if cycle.numel() else cycle.sum(),
    }


def distill_losses(
    logits: torch.Tensor, raw: torch.Tensor, t_logits: torch.Tensor, t_raw: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Knowledge distillation from a teacher network's outputs on the same images:
    ``distill_score``, the squared error of the score logits [B,1,H,W] relative to the
    teacher's mean square (1 is as far as predicting zeros); ``distill_desc``, the mean
    cosine distance (1 - cos, in [0, 2]) between the two networks' unaligned descriptor
    fields [B,C,G,H,W] at every pixel, taken as one C*G vector (field 0, the orientation
    histogram, included; a cyclic shift of the group axis, i.e. the alignment, keeps the
    cosine, and the descriptors are compared after L2 normalisation). Both networks must
    have the same border (equal map sizes) and descriptor layout."""
    if logits.shape != t_logits.shape or raw.shape != t_raw.shape:
        raise ValueError(
            f"teacher outputs {tuple(t_logits.shape)}, {tuple(t_raw.shape)} do not match the "
            f"network's {tuple(logits.shape)}, {tuple(raw.shape)}"
        )
    eps = 1e-8
    score = (logits - t_logits).pow(2).mean() / (t_logits.pow(2).mean() + eps)
    desc = 1.0 - F.cosine_similarity(raw.flatten(1, 2), t_raw.flatten(1, 2), dim=1, eps=eps)
    desc = desc.mean()
    return {"distill_score": score, "distill_desc": desc}
