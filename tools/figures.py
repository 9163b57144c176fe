#!/usr/bin/env python
"""Figures of the documentation, one subcommand each.

    python tools/figures.py rotation RESULTS.json... -o PNG [--eps 3]
        one per-angle MMA curve for the methods of several `ride-vo eval rotation` runs
        (docs/RESULTS.md 1a: the learned rows run separately from the classical ones). A
        method found in more than one file (SIFT re-run beside each model) is taken from
        the first, and the script says whether its other runs agree.
    python tools/figures.py rrd RUN.rrd [-o PNG] [--frame N]
        a `ride-vo run` recording drawn to a PNG without the Rerun viewer: the left image
        with keypoints and matches to the keyframe (inliers green, outliers red), the 3D
        view (estimated and ground-truth trajectories, keyframes, map points) and the
        inlier / per-stage time plots (docs/images/tracker_run_sample.png).
    python tools/figures.py synthetic-vs-real [--real DIR] [-o PNG]
        generated frames (bottom row) beside real SCARED frames (top row), so anyone can
        judge the renderer's realism at a glance (docs/synthetic_vs_real.png). Real frames
        are read from the (not redistributable) shared data folder and appear only
        downscaled; synthetic frames are rendered at 640x512 with ride_vo.synth.
    python tools/figures.py runs LABEL=DIR[+DIR...]... -o PNG [--from N] [--mark N]
        several training runs' curves overlaid (validation loss, L_O, L_D, rotated-pair
        MMA@3, and the training loss averaged over 100 iterations) from each run folder's
        train.csv / val.csv; DIR+DIR joins the folders of one run in iteration order (the
        shipped logs and the run that continued them). model/MODEL_CARD.md's curves.

`python tools/figures.py SUBCOMMAND --help` for each one's options.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# ---- rotation: merge `eval rotation` runs into one per-angle plot ----------------------


def load_rotation_results(path: Path) -> dict:
    """results.json of `eval rotation` -> {method: {"per_angle": {angle: {eps: mma}}, "mma": ...}}."""
    from ride_vo.errors import InputError

    try:
        d = json.loads(Path(path).read_text())
        res = d["results"]
        if d.get("experiment") != "rotation":
            raise KeyError("experiment")
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"{path}: not a results.json of `ride-vo eval rotation` ({e})") from None

    def floats(m: dict) -> dict:
        return {float(k): v for k, v in m.items()}

    return {
        name: {
            "per_angle": {float(a): floats(v) for a, v in r["per_angle"].items()},
            "mma": floats(r["mma"]),
        }
        for name, r in res.items()
    }


def merge(runs: list[tuple[Path, dict]]) -> tuple[dict, list[str]]:
    """First run of each method wins; notes say whether repeats agree with it."""
    merged: dict = {}
    notes = []
    for path, res in runs:
        for name, r in res.items():
            if name not in merged:
                merged[name] = r
                continue
            first, again = merged[name]["per_angle"], r["per_angle"]
            same = first.keys() == again.keys() and all(
                first[a].keys() == again[a].keys()
                and np.allclose([first[a][e] for e in first[a]], [again[a][e] for e in first[a]])
                for a in first
            )
            notes.append(f"{name} in {path}: {'same as' if same else 'DIFFERS from'} its first run")
    return merged, notes


def rotation(args: argparse.Namespace) -> int:
    from ride_vo.eval.report import plot_rotation_curve

    merged, notes = merge([(f, load_rotation_results(f)) for f in args.results])
    for n in notes:
        print(n, file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_rotation_curve(merged, args.out, eps=args.eps)
    for name, r in merged.items():
        print(f"{name}: MMA@{args.eps:g} {r['mma'].get(args.eps, float('nan')):.3f}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


# ---- rrd: draw a run.rrd without the viewer ---------------------------------------------


def load(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """entity path -> [(frame or -1 when static, {column: value})] in file order."""
    import rerun.chunk as rc

    from ride_vo.errors import InputError

    rows: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    try:
        chunks = rc.RrdReader(str(path)).stream().to_chunks()
    except (RuntimeError, ValueError) as e:  # not an .rrd, truncated, empty
        raise InputError(f"{path}: not a Rerun recording ({' '.join(str(e).split())})") from None
    for chunk in chunks:
        rb = chunk.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if ":" in n}
        frames = (
            rb.column("frame").to_pylist() if "frame" in rb.schema.names else [-1] * rb.num_rows
        )
        for r in range(rb.num_rows):
            rows[str(chunk.entity_path)].append(
                (frames[r] if frames[r] is not None else -1, {k: v[r] for k, v in cols.items()})
            )
    for v in rows.values():
        v.sort(key=lambda t: t[0])
    return rows


def _at(rows: list[tuple[int, dict]], frame: int, col: str):
    """Latest value of ``col`` at or before ``frame``."""
    best = None
    for f, d in rows:
        if f <= frame and d.get(col) is not None:
            best = d[col]
    return best


def _rgba(c: int) -> tuple[float, float, float]:
    return ((c >> 24) & 255) / 255, ((c >> 16) & 255) / 255, ((c >> 8) & 255) / 255


def render(path: Path, out: Path, frame: int | None = None) -> Path:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = load(path)
    m_rows = rows.get("/world/camera/image/matches", [])
    if frame is None:
        with_m = [f for f, d in m_rows if d.get("LineStrips2D:strips")]
        frame = (
            with_m[len(with_m) * 2 // 3]
            if with_m
            else max((f for f, _ in rows.get("/world/camera/image", [])), default=0)
        )
    fig = plt.figure(figsize=(15, 8.5), dpi=110)
    gs = fig.add_gridspec(3, 2, width_ratios=[1, 1.1], height_ratios=[3, 1, 1])
    # 3D view
    ax3 = fig.add_subplot(gs[:, 0], projection="3d")
    # the estimated path: one entity per block of positions (an older recording: one entity)
    positions = []
    for p in sorted(p for p in rows if p.startswith("/world/trajectory/estimated")):
        strips = _at(rows[p], frame, "LineStrips3D:strips")
        positions += list(strips[0]) if strips else []
    if positions:
        P = np.array(positions)
        ax3.plot(P[:, 0], P[:, 1], P[:, 2], color=(0, 0.63, 1), lw=2, label="estimated")
    gt = _at(rows.get("/world/trajectory/ground_truth", []), 10**12, "LineStrips3D:strips")
    if gt:
        G = np.array(gt[0])
        ax3.plot(G[:, 0], G[:, 1], G[:, 2], color=(1, 0.47, 0), lw=1.5, label="ground truth")
    kfs = []  # one entity per block of keyframes (an older recording: one entity)
    for p in sorted(p for p in rows if p.startswith("/world/keyframes")):
        kfs += _at(rows[p], frame, "Points3D:positions") or []
    if kfs:
        K = np.array(kfs)
        ax3.scatter(K[:, 0], K[:, 1], K[:, 2], color=(0, 0.4, 0.8), s=12, label="keyframes")
    # the map: one entity per block of landmarks (an older recording: one entity)
    mp, mc = [], []
    for p in sorted(p for p in rows if p.startswith("/world/map_points")):
        mp += _at(rows[p], frame, "Points3D:positions") or []
        mc += _at(rows[p], frame, "Points3D:colors") or []
    if mp:
        M = np.array(mp)
        sel = np.random.default_rng(0).permutation(len(M))[:4000]
        cols = [_rgba(c) for c in np.array(mc)[sel]] if mc and len(mc) == len(M) else "gray"
        ax3.scatter(M[sel, 0], M[sel, 1], M[sel, 2], c=cols, s=1, alpha=0.6)
    ax3.set_xlabel("x mm")
    ax3.set_ylabel("y mm")
    ax3.set_zlabel("z mm")
    ax3.view_init(elev=-60, azim=-90)  # look along +z with y down, like the camera
    ax3.legend(loc="upper left")
    ax3.set_title("trajectory and map (world = first keyframe)")
    # image with matches
    axi = fig.add_subplot(gs[0, 1])
    blob = _at(rows.get("/world/camera/image", []), frame, "EncodedImage:blob")
    if blob is not None:
        img = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_COLOR)
        axi.imshow(img[:, :, ::-1])
    kp = _at(rows.get("/world/camera/image/keypoints", []), frame, "Points2D:positions")
    if kp:
        k = np.array(kp)
        axi.scatter(k[:, 0], k[:, 1], s=2, color=(1, 0.78, 0))
    ms = [d for f, d in m_rows if f == frame]
    n_in = n_out = 0
    if ms and ms[-1].get("LineStrips2D:strips"):
        cs = ms[-1].get("LineStrips2D:colors") or []
        for s, c in zip(ms[-1]["LineStrips2D:strips"], cs):
            s = np.array(s)
            rgb = _rgba(c)
            inl = rgb[1] > rgb[0]
            n_in += inl
            n_out += not inl
            axi.plot(s[:, 0], s[:, 1], color=rgb, lw=0.8)
    axi.set_axis_off()
    axi.set_title(
        f"frame {frame}: left image, matches to keyframe ({n_in} inliers green, {n_out} outliers red, drawn)"
    )
    # plots
    axp = fig.add_subplot(gs[1, 1])
    for name, color in (("inliers", "green"), ("matches", "gray")):
        r = rows.get(f"/plots/inliers_and_matches/{name}", [])
        if r:
            axp.plot(
                [f for f, _ in r], [d["Scalars:scalars"][0] for _, d in r], color=color, label=name
            )
    axp.axvline(frame, color="k", lw=0.5)
    axp.legend(loc="upper right", fontsize=8)
    axp.set_ylabel("count")
    axt = fig.add_subplot(gs[2, 1])
    for ent, r in sorted(rows.items()):
        # "overlap" is not a stage: minus the intake time hidden behind tracking (prefetch)
        if ent.startswith("/plots/time_ms/") and not ent.endswith("/overlap"):
            axt.plot(
                [f for f, _ in r],
                [d["Scalars:scalars"][0] for _, d in r],
                lw=1,
                label=ent.rsplit("/", 1)[-1],
            )
    axt.set_ylabel("ms per stage")
    axt.set_xlabel("frame")
    axt.legend(loc="upper right", fontsize=7, ncol=4)
    fig.suptitle(f"{path} (rendered from the .rrd with matplotlib)", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def rrd(args: argparse.Namespace) -> int:
    if not args.rrd.is_file():
        print(f"figures rrd: {args.rrd}: no such file", file=sys.stderr)
        return 2
    out = render(args.rrd, args.out or args.rrd.with_suffix(".png"), args.frame)
    print(out)
    return 0


# ---- synthetic-vs-real: generated frames beside real SCARED frames ----------------------

# (seed, motion, deform, frame): the three synthetic panels
SYNTH = [(0, "gentle", "none", 0), (1, "roll", "none", 60), (2, "gentle", "breathing", 30)]
REAL = [20, 95, 160]  # frame numbers in scared_d9_640/left/frame_%05d.jpg
TILE = (320, 256)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def synthetic_vs_real(args: argparse.Namespace) -> int:
    import cv2

    from ride_vo.synth import Scene, SynthConfig

    real_dir = Path(args.real)
    top = []
    for k in REAL:
        p = real_dir / f"frame_{k:05d}.jpg"
        img = cv2.imread(str(p))
        if img is None:
            print(f"{p}: cannot read a real frame", file=sys.stderr)
            return 2
        top.append(
            _label(cv2.resize(img, TILE, interpolation=cv2.INTER_AREA), f"real: SCARED d9 {p.name}")
        )
    bottom = []
    for seed, motion, deform, frame in SYNTH:
        cfg = SynthConfig(frames=frame + 1, seed=seed, motion=motion, deform=deform)
        f = Scene(cfg).render(frame)
        img = cv2.resize(f.left, TILE, interpolation=cv2.INTER_AREA)
        bottom.append(_label(img, f"synthetic: seed {seed}, {motion}, {deform}, frame {frame}"))
    fig = np.vstack([np.hstack(top), np.hstack(bottom)])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), fig, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({fig.shape[1]}x{fig.shape[0]})")
    return 0


def _run_logs(spec: str) -> tuple[str, dict[str, list[float]], dict[str, list[float]]]:
    """'LABEL=DIR+DIR' -> (label, train rows, val rows), the folders joined by iteration."""
    from ride_vo.errors import InputError
    from ride_vo.ride.train.plots import _read

    label, _, dirs = spec.rpartition("=")
    tr: dict[str, list[float]] = defaultdict(list)
    va: dict[str, list[float]] = defaultdict(list)
    last_tr = last_va = -1.0
    for d in dirs.split("+"):
        if not (Path(d) / "train.csv").exists():
            raise InputError(f"{d}/train.csv does not exist")
        for rows, acc, key in (
            (_read(Path(d) / "train.csv"), tr, "t"),
            (_read(Path(d) / "val.csv"), va, "v"),
        ):
            start = last_tr if key == "t" else last_va
            keep = [i for i, it in enumerate(rows.get("iteration", [])) if it > start]
            for k, v in rows.items():
                acc[k].extend(v[i] for i in keep)
            if acc.get("iteration"):
                if key == "t":
                    last_tr = acc["iteration"][-1]
                else:
                    last_va = acc["iteration"][-1]
    return label or dirs, dict(tr), dict(va)


def runs(args: argparse.Namespace) -> int:
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 5, figsize=(20, 3.6))
    panels = [
        ("loss", "validation loss", "v"),
        ("orientation", "L_O (validation)", "v"),
        ("description", "L_D (validation)", "v"),
        ("mma3_rot", "rotated-pair MMA@3 (validation)", "v"),
        ("loss", "training loss, mean of 100 iterations", "t"),
    ]
    for spec in args.runs:
        label, tr, va = _run_logs(spec)
        for ax, (key, title, kind) in zip(axes, panels):
            rows = va if kind == "v" else tr
            if not rows.get(key):
                continue
            it, y = np.asarray(rows.get("iteration", [])), np.asarray(rows.get(key, []), float)
            sel = it >= args.start
            it, y = it[sel], y[sel]
            if kind == "t" and len(y):
                b = (it // 100).astype(int)
                ub = np.unique(b)
                it = np.array([it[b == u].mean() for u in ub])
                y = np.array([np.nanmean(y[b == u]) for u in ub])
            if len(y):
                ax.plot(it, y, "o-" if kind == "v" else "-", ms=2.5, lw=1, label=label)
            ax.set_title(title, fontsize=9)
    axes[1].axhline(math.log(8) / 8, ls="--", lw=0.8, color="gray", label="flat histogram")
    for ax in axes:
        if args.mark is not None:
            ax.axvline(args.mark, ls=":", lw=0.8, color="k")
        ax.set_xlabel("iteration")
        ax.legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="figure", required=True, metavar="SUBCOMMAND")
    r = sub.add_parser("rotation", help="per-angle MMA curve of several eval rotation runs")
    r.add_argument("results", nargs="+", type=Path, help="results.json files of eval rotation")
    r.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    r.add_argument("--eps", type=float, default=3.0, help="MMA threshold in px (default 3)")
    r.set_defaults(func=rotation)
    d = sub.add_parser("rrd", help="draw a ride-vo run recording (run.rrd) to a PNG")
    d.add_argument("rrd", type=Path, help="the run.rrd of a ride-vo run")
    d.add_argument("-o", "--out", type=Path, default=None, help="PNG (default: next to the .rrd)")
    d.add_argument("--frame", type=int, default=None, help="frame to show (default: 2/3 in)")
    d.set_defaults(func=rrd)
    s = sub.add_parser("synthetic-vs-real", help="generated frames beside real SCARED frames")
    s.add_argument(
        "--real",
        default=str(REPO.parent / "shared" / "data" / "scared_d9_640" / "left"),
        help="folder of real left frames (default: ../shared/data/scared_d9_640/left)",
    )
    s.add_argument(
        "-o", "--out", default=str(REPO / "docs" / "synthetic_vs_real.png"), help="PNG to write"
    )
    s.set_defaults(func=synthetic_vs_real)
    u = sub.add_parser("runs", help="several training runs' curves overlaid")
    u.add_argument("runs", nargs="+", metavar="LABEL=DIR[+DIR...]", help="run folders")
    u.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    u.add_argument("--from", dest="start", type=float, default=0, help="first iteration shown")
    u.add_argument("--mark", type=float, default=None, help="a dotted line at this iteration")
    u.set_defaults(func=runs)
    args = p.parse_args(argv)
    from ride_vo.errors import RideVOError

    try:
        if args.figure != "synthetic-vs-real" and args.out is not None:
            _check_figure_suffix(args.out)
        return args.func(args)
    except RideVOError as e:
        print(f"figures {args.figure}: {e}", file=sys.stderr)
        return e.exit_code


def _check_figure_suffix(out: Path) -> None:
    """An InputError, before any work, for a file name matplotlib cannot write (no suffix:
    matplotlib adds .png)."""
    from matplotlib.backend_bases import FigureCanvasBase

    from ride_vo.errors import InputError

    kinds = FigureCanvasBase.get_supported_filetypes()
    if out.suffix and out.suffix[1:].lower() not in kinds:
        raise InputError(
            f"-o {out}: matplotlib cannot write {out.suffix} files; name a .png "
            f"(or {', '.join('.' + k for k in sorted(kinds) if k != 'png')})"
        )


if __name__ == "__main__":
    raise SystemExit(main())
