"""The training loop: sampling, losses, Adam, checkpoints, validation, logs, DDP.

Determinism and exact resume: the pairs of iteration ``i`` on rank ``r`` come from
``numpy.random.default_rng([seed, r, i])``, so resuming at iteration ``i`` draws exactly
the pairs an uninterrupted run would; the checkpoint holds the model (saved in eval mode,
as e2cnn needs), Adam's state, the AMP scaler, torch's RNG state, the iteration, the best
validation score and the elapsed wall time.

Precision (``TrainConfig.precision``, see ``resolve_precision``): ``auto`` runs the network
under bf16 autocast on a CPU with native bf16 arithmetic (AMX or AVX-512 BF16), fp16
autocast with a gradient scaler on CUDA, and float32 elsewhere. The weights, Adam's
state, e2cnn's filter expansion and the losses (with their softmax statistics) stay in
float32 in every mode: autocast changes only the network's convolutions.

Files in ``out``: ``last.pt`` (every ``checkpoint_every`` iterations or
``checkpoint_minutes`` minutes, written atomically), ``best.pt`` (lowest validation
loss ``lambda_O L_O + L_D + L_K`` on held-out pairs, or with ``best_by="mma"`` the highest
rotation-MMA@3), ``train.csv`` (mean loss terms
per ``log_every`` iterations), ``val.csv`` and ``config.json``.

DDP: under ``torchrun`` (``WORLD_SIZE`` > 1) every rank draws its own pairs and gradients
are averaged (NCCL on CUDA, gloo on CPU); rank 0 validates, logs and saves.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ride_vo.ride.network import build_model, get_config, is_rebuildable, strip_rebuildable
from ride_vo.ride.train import losses
from ride_vo.ride.train.data import ImageSource
from ride_vo.ride.train.pairs import (
    HomographyParams,
    Pair,
    PhotometricParams,
    make_pair,
    view_matrix,
)

log = logging.getLogger(__name__)

TRAIN_FIELDS = [
    "iteration", "elapsed_s", "s_per_it", "loss", "orientation", "description", "keypoint",
    "positives", "correspondences", "lr",
]  # fmt: skip
VAL_FIELDS = [
    "iteration", "elapsed_s", "loss", "orientation", "description", "keypoint", "positives",
    "mma3_rot", "mma5_rot", "matches_rot", "best",
]  # fmt: skip
DISTILL_FIELDS = ["distill_score", "distill_desc"]  # logged when there is a teacher


@dataclass
class TrainConfig:
    model: str | dict = "ride-t"  # a configuration name or RideConfig.to_dict()
    iterations: int = 100_000
    crop: int = 182
    batch: int = 2
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    lambda_o: float = 10.0
    inv_temp: float = 20.0
    block: int = 2048
    seed: int = 0
    rotation_deg: float = 22.5
    orientation_target: str = "discrete"  # "discrete" (the paper) or "continuous"
    # "cycle" (the paper, SiLK), "confidence", "blend", "peaks", "maxima"
    keypoint_target: str = "cycle"
    train_alignment: str = "argmax"  # "argmax" (the paper) or "peak" (losses.pair_losses)
    val_every: int = 500
    val_pairs: int = 8
    val_topk: int = 500
    best_by: str = "loss"  # "loss": lowest validation loss; "mma": highest rotated MMA@3
    checkpoint_every: int = 500
    checkpoint_minutes: float = 5.0
    log_every: int = 10
    snapshot_every: int = 0  # keep the weights as snapshots/it_N.pt every n iterations
    time_limit_s: float = 0.0  # stop (saving last.pt) after this much wall time; 0: none
    # learning-rate schedule (see learning_rate): "constant" (the paper: lr throughout),
    # "cosine" or "linear": warm-up from 0 to lr over warmup iterations from
    # schedule_start, then decay to lr_min at schedule_end (the run's planned end)
    lr_schedule: str = "constant"
    warmup: int = 0
    schedule_start: int = 0
    schedule_end: int = 0  # 0: the run's iterations
    lr_min: float = 0.0
    # > 0: warm restarts, the warm-up and decay repeat every schedule_cycle iterations from
    # schedule_start (schedule_end is then unused)
    schedule_cycle: int = 0
    amp: bool = True  # False: precision "auto" means fp32 on every device
    precision: str = "auto"  # auto, fp32, bf16 or fp16 (CUDA); see resolve_precision
    threads: int = 0  # torch threads on CPU (0: leave torch's default)
    progress: bool = True
    # knowledge distillation (losses.distill_losses): a trained ride-vo checkpoint whose
    # outputs on the same crops the network also learns, with this weight; "" / 0: off
    teacher: str = ""
    distill_weight: float = 0.0


LR_SCHEDULES = ("constant", "cosine", "linear")


def learning_rate(tc: TrainConfig, iteration: int) -> float:
    """The learning rate of the step taken at ``iteration``: a pure function of it, so a
    resumed run continues the schedule exactly."""
    if tc.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr schedule {tc.lr_schedule!r} is not one of {LR_SCHEDULES}")
    if tc.lr_schedule == "constant":
        return tc.lr
    start = tc.schedule_start
    i = iteration - start
    if i < 0:
        return tc.lr
    if tc.schedule_cycle > 0:  # warm restarts: every cycle is the same warm-up and decay
        i %= tc.schedule_cycle
        length = tc.schedule_cycle
    else:
        length = (tc.schedule_end or tc.iterations) - start
    if tc.warmup > 0 and i < tc.warmup:
        return tc.lr * (i + 1) / tc.warmup
    span = max(length - tc.warmup, 1)
    t = min(max((i - tc.warmup) / span, 0.0), 1.0)
    if tc.lr_schedule == "cosine":
        return tc.lr_min + 0.5 * (tc.lr - tc.lr_min) * (1 + math.cos(math.pi * t))
    return tc.lr + (tc.lr_min - tc.lr) * t


@dataclass
class Batch:
    images: torch.Tensor  # [2B, 1, S, S]: the A views then the B views
    ia: list[torch.Tensor] = field(default_factory=list)
    ib: list[torch.Tensor] = field(default_factory=list)
    rot: list[torch.Tensor] = field(default_factory=list)
    rot_frac: list[torch.Tensor | None] = field(default_factory=list)
    h_ab: list[np.ndarray] = field(default_factory=list)


def collate(pairs: list[Pair], device: torch.device | str = "cpu") -> Batch:
    imgs = [p.img_a for p in pairs] + [p.img_b for p in pairs]
    x = torch.from_numpy(np.stack(imgs)[:, None]).to(device)
    b = Batch(x)
    for p in pairs:
        b.ia.append(torch.from_numpy(p.ia).to(device))
        b.ib.append(torch.from_numpy(p.ib).to(device))
        b.rot.append(torch.from_numpy(p.rot).to(device))
        b.rot_frac.append(None if p.rot_frac is None else torch.from_numpy(p.rot_frac).to(device))
        b.h_ab.append(p.h_ab)
    return b


class PairSampler:
    """Pairs for iteration ``i``: pick a source uniformly, then a frame uniformly."""

    def __init__(
        self,
        sources: list[ImageSource],
        crop: int,
        border: int,
        group_order: int,
        seed: int = 0,
        rank: int = 0,
        hparams: HomographyParams | None = None,
        pparams: PhotometricParams | None = PhotometricParams(),  # noqa: B008 (frozen)
    ) -> None:
        self.sources = [s for s in sources if len(s)]
        if not self.sources:
            raise ValueError("no training frames")
        self.crop, self.border, self.group_order = crop, border, group_order
        self.seed, self.rank = seed, rank
        self.hparams, self.pparams = hparams or HomographyParams(), pparams

    def pairs(self, iteration: int, batch: int) -> list[Pair]:
        rng = np.random.default_rng([self.seed, self.rank, iteration])
        out = []
        for _ in range(batch):
            src = self.sources[int(rng.integers(len(self.sources)))]
            img = src.frames[int(rng.integers(len(src)))]
            out.append(
                make_pair(
                    img, rng, self.crop, self.border, self.group_order, self.hparams, self.pparams
                )
            )
        return out


def rotated_pairs(
    sources: list[ImageSource], n: int, crop: int, border: int, group_order: int, seed: int
) -> list[Pair]:
    """Validation pairs rotated by U(0, 360) degrees about the crop centre (scale 1)."""
    rng = np.random.default_rng([seed, 7919])
    sources = [s for s in sources if len(s)]
    out = []
    for _ in range(n):
        src = sources[int(rng.integers(len(sources)))]
        img = src.frames[int(rng.integers(len(src)))]
        h, w = img.shape
        r = crop / math.sqrt(2) + 1
        cx = rng.uniform(r, w - 1 - r) if w - 1 > 2 * r else (w - 1) / 2
        cy = rng.uniform(r, h - 1 - r) if h - 1 > 2 * r else (h - 1) / 2
        theta = rng.uniform(0, 2 * math.pi)
        views = (view_matrix(crop, (cx, cy)), view_matrix(crop, (cx, cy), rotation=theta))
        out.append(
            make_pair(img, rng, crop, border, group_order, pparams=PhotometricParams(), views=views)
        )
    return out


def validation_pairs(
    sources: list[ImageSource], n: int, crop: int, border: int, group_order: int, seed: int
) -> list[Pair]:
    sampler = PairSampler(sources, crop, border, group_order, seed=seed + 1_000_003, rank=0)
    return [sampler.pairs(i, 1)[0] for i in range(n)]


# ---- precision -------------------------------------------------------------------------

PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX tiles or AVX-512 BF16), which
    oneDNN's bf16 convolutions need to be faster than float32 (elsewhere they are
    emulated). Asks torch, else reads the flags amx_bf16 / avx512_bf16 of /proc/cpuinfo."""
    if not torch.backends.mkldnn.is_available():
        return False
    probes = [getattr(torch.cpu, n, None) for n in ("_is_amx_tile_supported",
                                                      "_is_avx512_bf16_supported")]  # fmt: skip
    probes = [f for f in probes if f is not None]
    if probes:
        try:
            return any(bool(f()) for f in probes)
        except RuntimeError:
            pass
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return False
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def resolve_precision(requested: str, device_type: str, amp: bool = True) -> str:
    """The arithmetic a run uses: ``fp32``, ``bf16`` (autocast) or ``fp16`` (autocast with
    a gradient scaler, CUDA only). ``auto``: fp16 on CUDA, bf16 on a CPU with native bf16
    (``cpu_has_native_bf16``), fp32 on other CPUs or with ``amp`` off."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, not {requested!r}")
    if requested == "auto":
        if not amp:
            return "fp32"
        if device_type == "cuda":
            return "fp16"
        if device_type == "cpu" and cpu_has_native_bf16():
            return "bf16"
        return "fp32"
    if requested == "fp16" and device_type != "cuda":
        raise ValueError(f"precision fp16 needs CUDA (device {device_type}); use bf16 or fp32")
    if requested == "bf16" and device_type == "cpu" and not cpu_has_native_bf16():
        log.warning("precision bf16 on a CPU without AMX or AVX-512 BF16: emulated, slower")
    return requested


def _expand_in_fp32(model: torch.nn.Module) -> None:
    """Make e2cnn's filter expansion (an einsum, which autocast would run in bf16/fp16)
    run in float32 under autocast: the convolution itself then rounds the filter once."""
    try:
        from e2cnn.nn import R2Conv
    except ImportError:
        return
    for m in model.modules():
        if isinstance(m, R2Conv) and not getattr(m, "_fp32_expansion", False):
            expand = m.expand_parameters

            def expand_fp32(expand=expand, device_type=m.weights.device.type):
                with torch.autocast(device_type=device_type, enabled=False):
                    return expand()

            m.expand_parameters = expand_fp32
            m._fp32_expansion = True


# ---- model helpers --------------------------------------------------------------------


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def eval_state_dict(model: torch.nn.Module) -> dict:
    """The parameters and BatchNorm statistics, without what the network rebuilds (e2cnn's
    bases and expanded filters, see ``network.strip_rebuildable``): ride-t's is 0.15 MB."""
    m = _unwrap(model)
    was = m.training
    m.eval()
    sd = {k: v.detach().cpu().clone() for k, v in strip_rebuildable(m.state_dict()).items()}
    m.train(was)
    return sd


def load_eval_state_dict(model: torch.nn.Module, sd: dict) -> None:
    """Load a stripped (or full, older) state dict; the filters are rebuilt from it."""
    m = _unwrap(model)
    was = m.training
    m.train()  # no expanded filters in train mode: nothing stale survives the load
    res = m.load_state_dict(sd, strict=False)
    bad = [k for k in list(res.missing_keys) + list(res.unexpected_keys) if not is_rebuildable(k)]
    if bad:
        raise ValueError(f"weights do not match the network: {sorted(bad)[:3]}")
    m.eval()  # expands the filters from the loaded parameters
    m.train(was)


def split_outputs(logits: torch.Tensor, raw: torch.Tensor, batch: int):
    """[2B,1,H,W], [2B,C,G,H,W] -> per pair ((logit_a [N], raw_a [C,G,N]), (.. b ..))."""
    out = []
    for i in range(batch):
        la, lb = logits[i, 0].flatten(), logits[batch + i, 0].flatten()
        ra, rb = raw[i].flatten(2), raw[batch + i].flatten(2)
        out.append((la, ra, lb, rb))
    return out


def batch_losses(
    model, batch: Batch, tc: TrainConfig, autocast, teacher=None
) -> dict[str, torch.Tensor]:
    """Mean over the batch's pairs of each loss term, and the weighted total; with a
    ``teacher`` network also the distillation terms (``tc.distill_weight``)."""
    with autocast():
        logits, raw = model(batch.images)
    nb = len(batch.ia)
    terms: dict[str, list[torch.Tensor]] = {}
    with torch.autocast(device_type=batch.images.device.type, enabled=False):
        fracs = batch.rot_frac or [None] * nb
        for (la, ra, lb, rb), ia, ib, rot, frac in zip(
            split_outputs(logits.float(), raw.float(), nb), batch.ia, batch.ib, batch.rot, fracs
        ):
            t = losses.pair_losses(
                la, lb, ra, rb, ia, ib, rot, tc.inv_temp, tc.block, frac,
                tc.orientation_target, tc.keypoint_target, tuple(logits.shape[-2:]),
                tc.train_alignment,
            )  # fmt: skip
            for k, v in t.items():
                terms.setdefault(k, []).append(v)
    out = {k: torch.stack(v).mean() for k, v in terms.items()}
    out["loss"] = tc.lambda_o * out["orientation"] + out["description"] + out["keypoint"]
    if teacher is not None:
        with torch.no_grad(), torch.autocast(device_type=batch.images.device.type, enabled=False):
            t_logits, t_raw = teacher(batch.images)
        d = losses.distill_losses(logits.float(), raw.float(), t_logits, t_raw)
        out.update(d)
        out["loss"] = out["loss"] + tc.distill_weight * (d["distill_score"] + d["distill_desc"])
    out["correspondences"] = torch.tensor(float(sum(len(i) for i in batch.ia)) / nb)
    return out


@torch.no_grad()
def rotation_mma(model, pairs: list[Pair], border: int, topk: int, device) -> dict[str, float]:
    """MMA at 3 and 5 px of top-k keypoints matched by MNN (cosine) on rotated pairs.

    A match (a, b) is correct when the true homography maps a within eps px of b; a pair
    with no match scores 0; the mean over pairs is returned with the mean match count.
    """
    from ride_vo.ride.network import dense_outputs

    m3, m5, nm = [], [], []
    for p in pairs:
        x = torch.from_numpy(np.stack([p.img_a, p.img_b])[:, None]).to(device)
        score, _, desc = dense_outputs(model, x)
        n = score.shape[-1]
        kps, ds = [], []
        for j in range(2):
            s = score[j, 0].flatten()
            k = min(topk, s.numel())
            idx = torch.topk(s, k).indices
            kps.append(torch.stack([idx % n, idx // n], 1).cpu().numpy().astype(float) + border)
            ds.append(desc[j].flatten(1)[:, idx].t())
        sim = ds[0] @ ds[1].t()
        ab = sim.argmax(1)
        ba = sim.argmax(0)
        mutual = ba[ab] == torch.arange(len(ab), device=sim.device)
        ia = torch.nonzero(mutual).flatten().cpu().numpy()
        ib = ab[mutual].cpu().numpy()
        if len(ia) == 0:
            m3.append(0.0)
            m5.append(0.0)
            nm.append(0)
            continue
        pa = np.c_[kps[0][ia], np.ones(len(ia))] @ p.h_ab.T
        err = np.linalg.norm(pa[:, :2] / pa[:, 2:3] - kps[1][ib], axis=1)
        m3.append(float((err <= 3).mean()))
        m5.append(float((err <= 5).mean()))
        nm.append(len(ia))
    return {
        "mma3_rot": float(np.mean(m3)),
        "mma5_rot": float(np.mean(m5)),
        "matches_rot": float(np.mean(nm)),
    }


# ---- CSV ---------------------------------------------------------------------------------


def _csv_truncate(path: Path, after_iteration: int) -> None:
    """Drop rows logged after the checkpoint being resumed (they will be redone)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = list(csv.DictReader(f))
        fields = rows and list(rows[0].keys())
    if not rows:
        return
    keep = [r for r in rows if int(float(r["iteration"])) <= after_iteration]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(keep)


def _csv_append(path: Path, fields: list[str], row: dict) -> None:
    new = not path.exists()
    if not new:
        with path.open() as f:
            header = next(csv.reader(f), [])
        if header and header != fields:  # a log from an older trainer: widen it once
            with path.open() as f:
                rows = list(csv.DictReader(f))
            fields = list(fields) + [k for k in header if k not in fields]
            with path.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields)
                w.writeheader()
                w.writerows({k: r.get(k, "") for k in fields} for r in rows)
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in fields})


# ---- the trainer -----------------------------------------------------------------------


class Trainer:
    def __init__(
        self,
        tc: TrainConfig,
        train_sources: list[ImageSource],
        val_sources: list[ImageSource],
        out: str | Path,
        device: str | None = None,
        data_description: list[str] | None = None,
    ) -> None:
        self.tc = tc
        self.out = Path(out)
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device is None:
            device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        if self.device.type == "cpu" and tc.threads > 0:
            torch.set_num_threads(tc.threads)
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            torch.distributed.init_process_group(backend)
        self.cfg = get_config(tc.model)
        torch.manual_seed(tc.seed)
        self.model = build_model(self.cfg).to(self.device).train()
        self.net = self.model
        if self.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        self.opt = torch.optim.Adam(self.model.parameters(), lr=tc.lr, betas=tuple(tc.betas))
        self.precision = resolve_precision(tc.precision, self.device.type, tc.amp)
        self.tc = tc = replace(tc, precision=self.precision)  # logs record what ran
        if self.precision != "fp32":
            _expand_in_fp32(self.model)
        self.use_amp = self.precision == "fp16"  # the gradient scaler
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        G = self.cfg.group_order if self.cfg.equivariant else 1
        self.border = self.cfg.border
        hp = HomographyParams(rotation=math.radians(tc.rotation_deg))
        self.sampler = PairSampler(
            train_sources, tc.crop, self.border, G, tc.seed, self.rank, hparams=hp
        )
        self.val_h: list[Pair] = []
        self.val_r: list[Pair] = []
        vs = [s for s in val_sources if len(s)]
        if vs and tc.val_pairs > 0 and self.rank == 0:
            self.val_h = validation_pairs(vs, tc.val_pairs, tc.crop, self.border, G, tc.seed)
            self.val_r = rotated_pairs(vs, tc.val_pairs, tc.crop, self.border, G, tc.seed)
        self.teacher = None
        if tc.teacher and tc.distill_weight > 0:
            from ride_vo.ride.export import load_checkpoint

            try:
                self.teacher = load_checkpoint(tc.teacher).to(self.device).eval()
            except (OSError, KeyError, RuntimeError, ValueError) as exc:
                raise ValueError(
                    f"teacher {tc.teacher}: not a ride-vo checkpoint ({exc})"
                ) from None
            for p in self.teacher.parameters():
                p.requires_grad_(False)
            if self.teacher.config.border != self.cfg.border:
                raise ValueError(
                    f"teacher {tc.teacher}: border {self.teacher.config.border} px != "
                    f"{self.cfg.name}'s {self.cfg.border} px (their maps must align)"
                )
        self.iteration = 0
        self.best: tuple[float, float] | None = None  # larger is better (see _score)
        self.elapsed = 0.0
        self.data_description = data_description or []
        self.data_history: list[dict] = []  # earlier data of a resumed run, oldest first

    # -- autocast
    def _autocast(self):
        if self.precision == "fp32":
            return torch.autocast(device_type=self.device.type, enabled=False)
        return torch.autocast(device_type=self.device.type, dtype=_DTYPES[self.precision])

    # -- checkpoints
    def state(self) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "model": eval_state_dict(self.model),
            "optimizer": self.opt.state_dict(),
            "scaler": self.scaler.state_dict(),
            "iteration": self.iteration,
            "best": self.best,
            "best_by": self.tc.best_by,
            "elapsed_s": self.elapsed,
            "torch_rng": torch.get_rng_state(),
            "train_config": asdict(self.tc),
            "data": self.data_description,
            "data_history": self.data_history,
            "init_source": getattr(self, "init_source", None),
        }

    def save(self, name: str = "last.pt") -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / name
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)
        return path

    def save_snapshot(self) -> Path:
        """The weights alone (a ride-vo checkpoint ``ride-vo export`` and ``eval`` read) at
        this iteration, for learning curves and A/B comparisons at equal iterations."""
        from ride_vo.ride.export import CHECKPOINT_FORMAT

        path = self.out / "snapshots" / f"it_{self.iteration}.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        info = {"iteration": self.iteration, "elapsed_s": self.elapsed,
                "train_config": asdict(self.tc), "data": self.data_description,
                "data_history": self.data_history}  # fmt: skip
        ck = {"format": CHECKPOINT_FORMAT, "config": self.cfg.to_dict(),
              "model": eval_state_dict(self.model), "info": info}  # fmt: skip
        tmp = path.with_suffix(".tmp")
        torch.save(ck, tmp)
        os.replace(tmp, path)
        return path

    def load(self, path: str | Path) -> None:
        ck = torch.load(path, map_location=self.device, weights_only=False)
        if get_config(ck["config"]) != self.cfg:
            raise ValueError(
                f"checkpoint {path}: configuration {ck['config']['name']} != {self.cfg.name}"
            )
        load_eval_state_dict(self.model, ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        if ck.get("scaler"):
            self.scaler.load_state_dict(ck["scaler"])
        self.iteration = int(ck["iteration"])
        self.best = tuple(ck["best"]) if ck.get("best") is not None else None
        if ck.get("best_by", "mma") != self.tc.best_by:
            self.best = None  # another criterion: the next validation writes best.pt
        old_data = list(ck.get("data") or [])
        if old_data and self.data_description and old_data != list(self.data_description):
            # new training data (e.g. renders added mid-run): other validation pairs, so the
            # old best is not comparable; keep the history, restart the best from here
            self.best = None
            self.data_history = list(ck.get("data_history") or []) + [
                {"until_iteration": int(ck["iteration"]), "data": old_data}
            ]
            log.info("resume with other data: best checkpoint restarts at iteration %d",
                     int(ck["iteration"]))  # fmt: skip
        else:
            self.data_history = list(ck.get("data_history") or [])
        self.elapsed = float(ck.get("elapsed_s", 0.0))
        self.init_source = ck.get("init_source")
        self.loaded_train_config = dict(ck.get("train_config") or {})
        if ck.get("torch_rng") is not None:
            torch.set_rng_state(ck["torch_rng"].cpu())
        if self.rank == 0:
            _csv_truncate(self.out / "train.csv", self.iteration)
            _csv_truncate(self.out / "val.csv", self.iteration)

    def init_from(self, path: str | Path) -> None:
        """Start this run from a shipped ride-vo checkpoint (``model/<config>.pt``): its
        weights, iteration count, trainer time and data history. Adam's moments are not in
        a shipped checkpoint, so they start from zero; the pairs continue where the
        shipped run's iteration count left off."""
        ck = torch.load(path, map_location=self.device, weights_only=False)
        pruned = None
        if get_config(ck["config"]) != self.cfg:
            from ride_vo.ride.prune import check_prunable

            try:
                check_prunable(get_config(ck["config"]), self.cfg)
            except ValueError as exc:
                raise ValueError(
                    f"checkpoint {path}: configuration {ck['config']['name']} != "
                    f"{self.cfg.name}, and not one to prune from: {exc}"
                ) from None
            pruned = self._init_pruned(ck)
        else:
            load_eval_state_dict(self.model, ck["model"])
        info = dict(ck.get("info") or {})
        self.iteration = int(info.get("iteration", 0))
        self.elapsed = float(info.get("elapsed_s", 0.0))
        self.best = None
        history = list(info.get("data_history") or [])
        if info.get("data"):
            history.append({"until_iteration": self.iteration, "data": list(info["data"])})
        self.data_history = history
        self.init_source = {"checkpoint": str(path), "iteration": self.iteration}
        if pruned is not None:
            self.init_source["pruned_from"] = ck["config"]["name"]
            self.init_source["kept_fields"] = pruned

    def _init_pruned(self, ck: dict) -> dict[str, list[int]]:
        """Initialise this (smaller) network by field pruning from checkpoint ``ck``'s,
        keeping each layer's most important fields on validation-free training crops
        (``ride_vo.ride.prune``). Returns the kept fields per group."""
        from ride_vo.ride.export import model_from_checkpoint_dict
        from ride_vo.ride.prune import prune_into

        big = model_from_checkpoint_dict(ck).to(self.device).eval()
        pairs = self.sampler.pairs(0, 4)  # fixed crops (iteration 0): a deterministic choice
        keep = prune_into(self.model, big, collate(pairs, self.device).images)
        return {g: [int(i) for i in v] for g, v in keep.items()}

    # -- one step
    def step(self) -> dict[str, float]:
        """One optimisation step on iteration ``self.iteration``'s pairs."""
        pairs = self.sampler.pairs(self.iteration, self.tc.batch)
        batch = collate(pairs, self.device)
        terms = batch_losses(self.net, batch, self.tc, self._autocast, self.teacher)
        lr = learning_rate(self.tc, self.iteration)
        for group in self.opt.param_groups:
            group["lr"] = lr
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(terms["loss"]).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        self.iteration += 1
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["lr"] = lr
        return out

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        m = self.model
        m.eval()
        res: dict[str, float] = {}
        try:
            if self.val_h:
                acc: dict[str, list[float]] = {}
                for p in self.val_h:
                    t = batch_losses(
                        m, collate([p], self.device), self.tc, self._autocast, self.teacher
                    )
                    for k, v in t.items():
                        acc.setdefault(k, []).append(float(v))
                res = {k: float(np.mean(v)) for k, v in acc.items()}
            if self.val_r:
                res.update(rotation_mma(m, self.val_r, self.border, self.tc.val_topk, self.device))
        finally:
            m.train()
        return res

    def _fields(self, fields: list[str]) -> list[str]:
        return fields + DISTILL_FIELDS if self.teacher is not None else fields

    def _score(self, v: dict[str, float]) -> tuple[float, float]:
        mma, loss = v.get("mma3_rot", 0.0), -v.get("loss", 0.0)
        return (loss, mma) if self.tc.best_by == "loss" else (mma, loss)

    # -- the loop
    def fit(self, iterations: int | None = None) -> None:
        tc = self.tc
        total = iterations if iterations is not None else tc.iterations
        main = self.rank == 0
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(
                json.dumps(
                    {
                        "train": asdict(tc),
                        "network": self.cfg.to_dict(),
                        "data": self.data_description,
                        "data_history": self.data_history,
                    },
                    indent=2,
                )  # fmt: skip
            )
        bar = None
        if main and tc.progress:
            from tqdm import tqdm

            tty = sys.stderr.isatty()
            bar = tqdm(
                total=total, initial=self.iteration, dynamic_ncols=tty,
                mininterval=1.0 if tty else 60.0, desc=f"train {self.cfg.name}",
            )  # fmt: skip
        try:
            self._loop(total, bar)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM (ride-vo train): keep what was done
            if main:
                self.save("last.pt")
                log.warning("interrupted: saved %s at iteration %d (resume with --resume)",
                            self.out / "last.pt", self.iteration)  # fmt: skip
            raise
        finally:
            if bar is not None:
                bar.close()

    def _loop(self, total: int, bar) -> None:
        tc = self.tc
        main = self.rank == 0
        acc: dict[str, list[float]] = {}
        last_ck = time.monotonic()
        t_log = time.monotonic()
        n_log = 0
        t_start = time.monotonic()
        while self.iteration < total:
            if tc.time_limit_s and time.monotonic() - t_start > tc.time_limit_s:
                if main:
                    self.save("last.pt")
                    log.warning("time limit of %.0f s reached at iteration %d: saved %s",
                                tc.time_limit_s, self.iteration, self.out / "last.pt")  # fmt: skip
                self.stopped_by_time = True
                return
            t0 = time.monotonic()
            terms = self.step()
            self.elapsed += time.monotonic() - t0
            for k, v in terms.items():
                acc.setdefault(k, []).append(v)
            n_log += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    L=f"{terms['loss']:.3f}", O=f"{terms['orientation']:.3f}",
                    D=f"{terms['description']:.3f}", K=f"{terms['keypoint']:.3f}",
                    refresh=False,
                )  # fmt: skip
            if not main:
                continue
            it = self.iteration
            if it % tc.log_every == 0 or it == total:
                now = time.monotonic()
                row = {
                    k: f"{np.mean(v):.6g}" if k == "lr" else f"{np.mean(v):.5f}"
                    for k, v in acc.items()
                }
                row.update(iteration=it, elapsed_s=f"{self.elapsed:.1f}",
                           s_per_it=f"{(now - t_log) / max(n_log, 1):.3f}")  # fmt: skip
                _csv_append(self.out / "train.csv", self._fields(TRAIN_FIELDS), row)
                acc, t_log, n_log = {}, now, 0
            if tc.snapshot_every and it % tc.snapshot_every == 0:
                self.save_snapshot()
            if tc.val_every and (it % tc.val_every == 0 or it == total):
                t0 = time.monotonic()
                v = self.validate()
                score = self._score(v)
                is_best = self.best is None or score > tuple(self.best)
                if is_best:
                    self.best = score
                self.elapsed += time.monotonic() - t0
                row = {k: f"{x:.5f}" for k, x in v.items()}
                row.update(iteration=it, elapsed_s=f"{self.elapsed:.1f}", best=int(is_best))
                _csv_append(self.out / "val.csv", self._fields(VAL_FIELDS), row)
                if v:
                    msg = " ".join(f"{k}={x:.4f}" for k, x in v.items())
                    msg += " (best)" if is_best else ""
                else:  # nothing held out (--holdout-every, too few frames) or --val-pairs 0
                    msg = "no validation pairs (no held-out frames, or --val-pairs 0)"
                (bar.write if bar else print)(f"val @{it}: {msg}")
                if is_best:
                    self.save("best.pt")
                self.save("last.pt")
                last_ck = time.monotonic()
                try:
                    from ride_vo.ride.train.plots import plot_curves

                    plot_curves(self.out)
                except Exception as exc:  # plotting must never stop training
                    log.warning("plot failed: %s", exc)
            elif (
                it % tc.checkpoint_every == 0
                or it == total
                or (time.monotonic() - last_ck > 60 * tc.checkpoint_minutes)
            ):
                self.save("last.pt")
                last_ck = time.monotonic()


def fixed_batch_losses(model, batch: Batch, tc: TrainConfig) -> dict[str, float]:
    """Loss terms of ``model`` on ``batch`` (train mode, no update); used by the tests."""
    with torch.no_grad():
        t = batch_losses(model, batch, tc, lambda: torch.autocast("cpu", enabled=False))
    return {k: float(v) for k, v in t.items()}
