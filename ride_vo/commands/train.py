"""``ride-vo train``: self-supervised training of RIDE on your own images and videos."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

HELP = "self-supervised training of RIDE (or the SiLK baseline) on images and videos"

log = logging.getLogger(__name__)


def _crop_box(text: str):
    if text in ("auto", "none"):
        return text
    try:
        x0, y0, x1, y1 = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("--crop takes auto, none or X0,Y0,X1,Y1") from None
    if x1 <= x0 or y1 <= y0:
        raise argparse.ArgumentTypeError(f"--crop {text}: empty box")
    return (x0, y0, x1, y1)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="ride-t", help="network configuration (default ride-t)")
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="PATH[:FIRST-LAST]",
        help="image folders (recursive), images or videos; each is one dataset sampled with "
        "equal probability; optional inclusive 1-based frame range, e.g. frames:1-100",
    )
    p.add_argument("--iterations", type=int, default=100_000, help="total iterations")
    p.add_argument(
        "--out",
        default=None,
        help="run folder: last.pt (the whole resumable state), best.pt, logs "
        "(default model/training/CONFIG, the state the repository commits)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--init-from",
        metavar="CKPT",
        default=None,
        help="start a new run from a shipped checkpoint (e.g. model/ride-t.pt): its weights "
        "and iteration count; Adam's state starts fresh",
    )
    p.add_argument(
        "--teacher",
        metavar="CKPT",
        default=None,
        help="knowledge distillation: a trained checkpoint (e.g. model/ride-t.pt) whose score "
        "logits and descriptor fields on the same crops the network also learns; with "
        "--init-from a larger checkpoint of the same family the network starts from its "
        "pruned fields (ride_vo.ride.prune)",
    )
    p.add_argument(
        "--distill-weight",
        type=float,
        default=10.0,
        help="weight of the distillation terms with --teacher (default 10)",
    )
    p.add_argument("--crop-size", type=int, default=182, help="training crop px (paper 182)")
    p.add_argument("--batch", type=int, default=2, help="pairs per iteration (paper 2)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (the peak)")
    p.add_argument(
        "--lr-schedule",
        choices=["constant", "cosine", "linear"],
        default="constant",
        help="constant (the paper), or warm-up then cosine / linear decay to --lr-min",
    )
    p.add_argument("--warmup", type=int, default=0, help="warm-up iterations of the schedule")
    p.add_argument(
        "--schedule-start",
        type=int,
        default=None,
        help="iteration the schedule starts at (default: where this run starts or resumed "
        "from when it was first set)",
    )
    p.add_argument(
        "--schedule-end",
        type=int,
        default=0,
        help="iteration the decay reaches --lr-min (default: --iterations)",
    )
    p.add_argument("--lr-min", type=float, default=0.0, help="learning rate at --schedule-end")
    p.add_argument(
        "--schedule-cycle",
        type=int,
        default=0,
        help="warm restarts: repeat the warm-up and decay every N iterations from "
        "--schedule-start (0: one decay to --schedule-end)",
    )
    p.add_argument("--lambda-o", type=float, default=10.0, help="orientation loss weight")
    p.add_argument(
        "--rotation", type=float, default=22.5, help="max in-plane rotation, deg (0-180)"
    )
    p.add_argument(
        "--orientation-target",
        choices=["discrete", "continuous"],
        default="discrete",
        help="L_O's target: B's histogram shifted back by the nearest group element "
        "(discrete, the paper) or by the exact local rotation (continuous)",
    )
    p.add_argument(
        "--train-alignment",
        choices=["argmax", "peak"],
        default="argmax",
        help="descriptor alignment in L_D: whole rolls by the histogram's argmax (argmax, the "
        "paper) or fractional shifts by its parabola-refined peak, B's by A's plus the exact "
        "local rotation (peak, as inference with alignment 'peak')",
    )
    p.add_argument("--block", type=int, default=2048, help="score-matrix rows per block")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--keypoint-target",
        choices=["cycle", "confidence", "blend", "peaks", "maxima"],
        default="cycle",
        help="L_K's labels: 1 where the descriptor's round trip is right (cycle, the paper "
        "and SiLK), that round trip's dual-softmax probability P (confidence), (1 + P) / 2 "
        "(blend), P only where it is the largest within the NMS window (peaks), or 1 at "
        "those same maxima (maxima)",
    )
    p.add_argument(
        "--crop",
        type=_crop_box,
        default="auto",
        help="border mask: auto (detect black/circular border), none, or X0,Y0,X1,Y1 px",
    )
    p.add_argument("--max-side", type=int, default=480, help="resize longest side (paper 480)")
    p.add_argument("--video-step", type=int, default=1, help="use every n-th video frame")
    p.add_argument(
        "--holdout-every", type=int, default=10, help="hold out every n-th frame for validation"
    )
    p.add_argument("--val-every", type=int, default=500, help="validate every n iterations")
    p.add_argument("--val-pairs", type=int, default=8, help="validation pairs of each kind")
    p.add_argument(
        "--best-by",
        choices=["loss", "mma"],
        default="loss",
        help="best.pt criterion: validation loss (default) or rotated-pair MMA@3",
    )
    p.add_argument("--checkpoint-every", type=int, default=500, help="save every n iterations")
    p.add_argument("--checkpoint-minutes", type=float, default=5.0, help="and every n minutes")
    p.add_argument("--log-every", type=int, default=10, help="CSV row every n iterations")
    p.add_argument(
        "--snapshot-every",
        type=int,
        default=0,
        help="also keep the weights every n iterations as OUT/snapshots/it_N.pt (0: never)",
    )
    p.add_argument(
        "--time-limit",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="stop cleanly after this much wall time, saving last.pt (0: no limit)",
    )
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16", "fp16"],
        default="auto",
        help="network arithmetic: auto (default: bf16 autocast on a CPU with AMX or "
        "AVX-512 BF16, fp16 autocast on CUDA, else fp32), fp32, bf16, or fp16 (CUDA); "
        "weights, Adam and the losses stay fp32",
    )
    p.add_argument("--no-amp", action="store_true", help="same as --precision fp32 with auto")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


MAX_ROTATION_DEG = 180.0  # +-180 degrees already covers every in-plane rotation
MAX_BATCH = 1024  # pairs per iteration (the paper: 2; a large GPU batch: tens)


def check_arguments(args: argparse.Namespace) -> None:
    """Every number of ``args`` in range, and the --data frame ranges 1-based: an
    InputError naming the option, before anything is read or written."""
    import math
    import os

    from ride_vo.errors import InputError
    from ride_vo.tracking.config import MAX_THREADS_PER_CORE

    for flag, value in (
        ("--lr", args.lr),
        ("--lr-min", args.lr_min),
        ("--lambda-o", args.lambda_o),
        ("--rotation", args.rotation),
        ("--distill-weight", args.distill_weight),
        ("--checkpoint-minutes", args.checkpoint_minutes),
        ("--time-limit", args.time_limit),
    ):
        if not math.isfinite(value):
            raise InputError(f"train: {flag} {value}: must be a finite number")
    for flag, value, low in (
        ("--batch", args.batch, 1),
        ("--val-every", args.val_every, 0),  # 0: no validation
        ("--checkpoint-every", args.checkpoint_every, 1),
        ("--val-pairs", args.val_pairs, 0),
        ("--iterations", args.iterations, 0),
        ("--threads", args.threads, 0),
        ("--seed", args.seed, 0),
        ("--block", args.block, 1),
        ("--log-every", args.log_every, 1),
        ("--warmup", args.warmup, 0),
        ("--schedule-start", args.schedule_start if args.schedule_start is not None else 0, 0),
        ("--schedule-end", args.schedule_end, 0),  # 0: --iterations
        ("--schedule-cycle", args.schedule_cycle, 0),  # 0: no warm restarts
        ("--snapshot-every", args.snapshot_every, 0),  # 0: never
        ("--max-side", args.max_side, 0),  # 0: no resize
        ("--video-step", args.video_step, 1),
    ):
        if value < low:
            raise InputError(f"train: {flag} {value}: must be at least {low}")
    threads_max = MAX_THREADS_PER_CORE * (os.cpu_count() or 1)
    for flag, value, high, why in (
        ("--batch", args.batch, MAX_BATCH, "pairs per iteration"),
        ("--threads", args.threads, threads_max, f"{MAX_THREADS_PER_CORE} per core"),
    ):
        if value > high:  # a typo's 10**6 pairs or threads would exhaust memory first
            raise InputError(f"train: {flag} {value}: at most {high} ({why})")
    for flag, value in (
        ("--lambda-o", args.lambda_o),
        ("--checkpoint-minutes", args.checkpoint_minutes),
        ("--time-limit", args.time_limit),  # 0: no limit
        ("--lr-min", args.lr_min),
    ):
        if value < 0:
            raise InputError(f"train: {flag} {value:g}: must be 0 or more")
    if args.lr <= 0:
        raise InputError(f"train: --lr {args.lr:g}: must be positive")
    if args.lr_min > args.lr:
        raise InputError(
            f"train: --lr-min {args.lr_min:g} is above --lr {args.lr:g} (the schedule's peak)"
        )
    if not 0 <= args.rotation <= MAX_ROTATION_DEG:
        raise InputError(
            f"train: --rotation {args.rotation:g}: must be between 0 and "
            f"{MAX_ROTATION_DEG:g} degrees (the pairs rotate by up to +-ROTATION)"
        )
    if args.schedule_end and args.schedule_start is not None:
        if args.schedule_end <= args.schedule_start:
            raise InputError(
                f"train: --schedule-end {args.schedule_end} is not after --schedule-start "
                f"{args.schedule_start}"
            )
    from ride_vo.ride.train.data import parse_source

    for spec in args.data:
        src = parse_source(spec)
        if 0 in (src.first, src.last):
            raise InputError(
                f"train: --data {spec}: frame ranges are 1-based (FIRST-LAST from 1; "
                "PATH:-LAST from the first frame)"
            )


def check_device(text: str | None) -> None:
    """``--device``: a torch device this torch can use (InputError; NotAvailableError,
    exit 3, for CUDA where this torch or machine has none)."""
    import torch

    from ride_vo.errors import InputError, NotAvailableError

    if text is None:
        return
    try:
        dev = torch.device(text)
    except (RuntimeError, TypeError, ValueError):
        raise InputError(
            f"train: --device {text!r}: not a device; use cpu, cuda or cuda:N"
        ) from None
    if dev.type == "cpu":
        return
    if dev.type != "cuda":
        raise InputError(f"train: --device {text}: use cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        why = "this torch is built without CUDA" if torch.version.cuda is None else "no CUDA GPU"
        raise NotAvailableError(
            f"train: --device {text}: CUDA is not available ({why}); use --device cpu"
        )
    n = torch.cuda.device_count()
    if dev.index is not None and dev.index >= n:
        raise InputError(f"train: --device {text}: this machine has CUDA devices 0-{n - 1} only")


def distill_mismatch(teacher, student) -> str | None:
    """Why a teacher network (its ``NetworkConfig``) cannot teach ``student``, or None:
    distillation compares their score maps and descriptor fields pixel by pixel, so the
    border (map size) and the descriptor layout (fields x group order) must agree."""
    t = (teacher.border, teacher.desc_fields, teacher.group_order, teacher.equivariant)
    s = (student.border, student.desc_fields, student.group_order, student.equivariant)
    if t == s:
        return None
    return (
        f"{teacher.name} cannot teach {student.name}: border / descriptor fields / group "
        f"order / equivariant {t} against {s} (distillation compares their maps pixel by pixel)"
    )


def read_state(path: Path, flag: str) -> dict:
    """The checkpoint at ``path`` (for option ``flag``), its network configuration
    checked: InputError naming both when the file is not a ride-vo checkpoint."""
    from ride_vo.errors import InputError
    from ride_vo.ride.export import read_checkpoint
    from ride_vo.ride.network import get_config

    try:
        ck = read_checkpoint(path)
    except InputError as exc:
        raise InputError(f"train: {flag}: {exc}") from None
    try:
        get_config(ck["config"])
    except ValueError as exc:
        raise InputError(
            f"train: {flag}: checkpoint {path}: bad network configuration ({exc})"
        ) from None
    return ck


def main(args: argparse.Namespace) -> int:
    from ride_vo.errors import InputError

    check_arguments(args)
    try:
        import torch

        from ride_vo.ride.network import get_config
    except ImportError as exc:
        from ride_vo.errors import NotAvailableError

        raise NotAvailableError(f"train: needs torch and e2cnn ({exc})") from None
    try:
        cfg = get_config(args.config)
    except ValueError as exc:
        raise InputError(f"train: --config: {exc}") from None
    check_device(args.device)
    if args.crop_size <= 2 * cfg.border + 2:
        raise InputError(f"train: --crop-size {args.crop_size} is not above 2 x {cfg.border} px")
    out = Path(args.out if args.out else f"model/training/{cfg.name}")
    if args.resume and args.init_from:
        raise InputError("train: --resume and --init-from exclude each other")
    if args.init_from and not Path(args.init_from).is_file():
        raise InputError(f"train: --init-from: {args.init_from} does not exist")
    if args.teacher and not Path(args.teacher).is_file():
        raise InputError(f"train: --teacher: {args.teacher} does not exist")
    if args.teacher and args.distill_weight <= 0:
        raise InputError("train: --distill-weight must be positive with --teacher")
    if args.resume and not (out / "last.pt").exists():
        raise InputError(f"train: --resume: {out / 'last.pt'} does not exist")
    if not args.resume and (out / "last.pt").exists():
        raise InputError(f"train: {out / 'last.pt'} exists; pass --resume or another --out")

    if args.init_from:
        read_state(Path(args.init_from), "--init-from")
    if args.resume:  # the checkpoint's own layout wins over the (possibly changed) name
        ck_cfg = get_config(read_state(out / "last.pt", "--resume")["config"])
        if ck_cfg.name != cfg.name:
            raise InputError(
                f"train: {out / 'last.pt'} holds {ck_cfg.name}, not --config {cfg.name}"
            )
        cfg = ck_cfg
    if args.teacher:  # checked here, not at the first step after the data has loaded
        teacher_problem = distill_mismatch(
            get_config(read_state(Path(args.teacher), "--teacher")["config"]), cfg
        )
        if teacher_problem:
            raise InputError(f"train: --teacher {args.teacher}: {teacher_problem}")

    from ride_vo.ride.train.data import Preprocess, load_source, parse_source, split_holdout
    from ride_vo.ride.train.trainer import TrainConfig, Trainer

    pre = Preprocess(crop=args.crop, max_side=args.max_side)
    train_src, val_src, described = [], [], []
    for spec in args.data:
        src = load_source(parse_source(spec), pre, video_step=args.video_step)
        tr, va = split_holdout(src, args.holdout_every)
        train_src.append(tr)
        val_src.append(va)
        described.append(f"{spec}: {len(tr)} train + {len(va)} validation frames, box {src.box}")
        log.info("data %s", described[-1])
    largest = max((max(f.shape[:2]) for src in train_src for f in src.frames), default=0)
    if largest and args.crop_size > largest:  # the views would be mostly padding
        raise InputError(
            f"train: --crop-size {args.crop_size} is larger than every training image (the "
            f"largest side is {largest} px after --max-side)"
        )
    tc = TrainConfig(
        model=cfg.name if get_config(cfg.name) == cfg else cfg.to_dict(),
        iterations=args.iterations,
        crop=args.crop_size,
        batch=args.batch,
        lr=args.lr,
        lr_schedule=args.lr_schedule,
        warmup=args.warmup,
        schedule_start=args.schedule_start or 0,
        schedule_end=args.schedule_end,
        lr_min=args.lr_min,
        schedule_cycle=args.schedule_cycle,
        lambda_o=args.lambda_o,
        block=args.block,
        seed=args.seed,
        rotation_deg=args.rotation,
        orientation_target=args.orientation_target,
        keypoint_target=args.keypoint_target,
        train_alignment=args.train_alignment,
        val_every=args.val_every,
        val_pairs=args.val_pairs,
        best_by=args.best_by,
        checkpoint_every=args.checkpoint_every,
        checkpoint_minutes=args.checkpoint_minutes,
        log_every=args.log_every,
        snapshot_every=args.snapshot_every,
        time_limit_s=args.time_limit,
        amp=not args.no_amp,
        precision=args.precision,
        threads=args.threads,
        progress=not args.no_progress,
        teacher=args.teacher or "",
        distill_weight=args.distill_weight if args.teacher else 0.0,
    )
    try:
        trainer = Trainer(
            tc, train_src, val_src, out, device=args.device, data_description=described
        )
    except ValueError as exc:  # e.g. --precision fp16 without CUDA
        raise InputError(f"train: {exc}") from None
    if trainer.rank == 0:
        print(f"precision {trainer.precision} on {trainer.device.type} "
              f"({torch.get_num_threads()} threads)", flush=True)  # fmt: skip
    if args.resume:
        try:
            trainer.load(out / "last.pt")
        except (ValueError, KeyError, RuntimeError) as exc:
            raise InputError(f"train: cannot resume from {out / 'last.pt'}: {exc}") from None
        print(
            f"resumed {cfg.name} from {out / 'last.pt'}: iteration {trainer.iteration}, "
            f"{trainer.elapsed / 3600:.2f} h of trainer time, optimiser state restored",
            flush=True,
        )
    elif args.init_from:
        try:
            trainer.init_from(args.init_from)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise InputError(f"train: cannot start from {args.init_from}: {exc}") from None
        print(
            f"started {cfg.name} from {args.init_from}: iteration {trainer.iteration}, "
            f"{trainer.elapsed / 3600:.2f} h of trainer time; Adam's state starts fresh",
            flush=True,
        )
    if args.schedule_start is None and tc.lr_schedule != "constant":
        # a resumed scheduled run keeps its start; otherwise the schedule starts here
        prev = getattr(trainer, "loaded_train_config", {}) or {}
        same = prev.get("lr_schedule") == tc.lr_schedule
        trainer.tc.schedule_start = int(prev["schedule_start"]) if same else trainer.iteration
    if tc.lr_schedule != "constant":
        print(
            f"lr schedule {tc.lr_schedule}: peak {tc.lr:g} after {tc.warmup} warm-up "
            f"iterations from {trainer.tc.schedule_start}, {tc.lr_min:g} at "
            + (
                f"the end of every {tc.schedule_cycle}-iteration cycle (warm restarts)"
                if tc.schedule_cycle > 0
                else f"{tc.schedule_end or tc.iterations}"
            ),
            flush=True,
        )
    import signal

    def _term(signum, frame):  # `kill PID`: stop like Ctrl-C, saving last.pt first
        # a second signal must not cut that save short (a handler that does nothing, not
        # SIG_IGN, which prints a traceback for a signal already pending)
        signal.signal(signal.SIGTERM, _ignore)
        signal.signal(signal.SIGINT, _ignore)
        raise KeyboardInterrupt

    def _ignore(signum, frame):
        pass

    previous = signal.signal(signal.SIGTERM, _term)
    try:
        trainer.fit()
    finally:
        signal.signal(signal.SIGTERM, previous)
    if trainer.rank == 0:
        path = trainer.save("last.pt")
        print(f"done: {trainer.iteration} iterations, {trainer.elapsed / 3600:.2f} h; {path}")
    return 0
