#!/usr/bin/env python
"""Benchmark `ride-vo run`: accuracy, losses and speed per feature type.

Sequences:
- synthetic 640x512 stereo sequences rendered with ride_vo.synth (gentle, roll-heavy,
  breathing = gentle motion on deforming tissue), written as stereo folders (no depth:
  the tracker uses stereo SGBM) with exact ground truth; ``--synth-seeds`` renders each
  kind with other seeds (another scene, texture and camera path each), independent
  samples where RANSAC seeds only rerun the same frames;
- the real SCARED d9 sequence (../shared/data/scared_d9_640), frames 1-100 against its
  pseudo-ground-truth (Sim(3) and SE(3) ATE).

Prints a Markdown table and writes every number to JSON.

    python tools/bench_tracker.py --features sift orb --frames 60 --json runs/bench/tracker.json
    python tools/bench_tracker.py --pool runs/a.json runs/b.json --json runs/ab.json  # merge
    python tools/bench_tracker.py --features ride-t sift --preset native \
        --scared-frames 0:100 0:100:2 0:50     # several SCARED samples: ratio table to SIFT
    python tools/bench_tracker.py --features ride-t --synth --model-dir <dir> \
        --set ransac_threshold_px=2 pixel_sigma=2    # other weights, other tracker settings
    python tools/bench_tracker.py --features ride-p sift --synth-seeds 1 2 3 4 5 --scared ''

Paths in the JSON are relative to the repository root (../shared/data/... for the data).
Tables and their commands: docs/benchmarks/tracker.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCARED_DEFAULT = REPO.parent / "shared" / "data" / "scared_d9_640"
SYNTH = {
    "gentle": {"motion": "gentle", "deform": "none"},
    "roll": {"motion": "roll", "deform": "none"},
    "breathing": {"motion": "gentle", "deform": "breathing"},
}


def write_synth(kind: str, out: Path, frames: int, seed: int = 0) -> Path:
    """Render one synthetic sequence into a stereo folder (cached: kept if complete)."""
    import cv2
    import numpy as np

    from ride_vo.datasets.calibration import write_calibration_yaml
    from ride_vo.datasets.conventions import write_tum
    from ride_vo.synth.render import Scene, SynthConfig

    done = out / "groundtruth.txt"
    if done.is_file() and len(list((out / "left").glob("*.png"))) == frames:
        return out
    cfg = SynthConfig(frames=frames, size=(640, 512), seed=seed, **SYNTH[kind])
    scene = Scene(cfg)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "right").mkdir(parents=True, exist_ok=True)
    write_calibration_yaml(out / "endoscope_calibration.yaml", scene.calibration)
    stamps, poses = [], []
    for k in range(frames):
        fr = scene.render(k)
        cv2.imwrite(str(out / "left" / f"frame_{k:05d}.png"), fr.left)
        cv2.imwrite(str(out / "right" / f"frame_{k:05d}.png"), fr.right)
        stamps.append(fr.timestamp)
        poses.append(fr.T_wc)
    (out / "times.txt").write_text("".join(f"{t:.6f}\n" for t in stamps))
    write_tum(done, np.array(stamps), np.array(poses), unit_mm=False)
    return out


def synth_name(kind: str, seed: int) -> tuple[str, str]:
    """(row name, folder suffix) of a synthetic sequence: render seed 0 keeps the plain
    names ("synth roll"), so rows pool with earlier JSONs; others add " s<seed>"."""
    return (f"synth {kind}", "") if seed == 0 else (f"synth {kind} s{seed}", f"_s{seed}")


def run_one(
    seq_path: Path,
    features: str,
    out: Path,
    frames: str | None,
    gt: Path | None,
    preset: str,
    settings: dict | None = None,
) -> dict:
    from ride_vo.datasets import open_sequence
    from ride_vo.tracker import TrackerConfig, parse_frames, track
    from ride_vo.tracker import preset as get_preset

    seq = open_sequence(seq_path, ground_truth=gt)
    cfg = TrackerConfig.from_dict(
        {**(settings or {}), "features": features, "record": False}, base=get_preset(preset)
    )
    t0 = time.perf_counter()
    res = track(seq, cfg, out, frames=parse_frames(frames, len(seq)))
    wall = time.perf_counter() - t0
    s = res.summary
    acc = s.get("accuracy") or {}
    ms = s["ms_per_frame"]
    total = sum(ms.values())
    net = ms.get("features", 0.0)
    return {
        "features": s["features"]["name"],
        "frames": s["frames_processed"],
        "posed": s["frames_posed"],
        "keyframes": s["keyframes"],
        "segments": s["n_segments"],
        "losses": s["tracking_losses"],
        "lost_frames": len(s["lost_frames"]),
        "inliers_mean": s["inliers"]["mean"],
        "depth_coverage": s["depth"]["keypoints_with_depth_mean"],
        "ate_se3_mm": acc.get("ate_se3_rmse_mm"),
        "ate_se3_pct_path": acc.get("ate_se3_pct_of_path"),
        "ate_sim3_mm": acc.get("ate_sim3_rmse_mm"),
        "sim3_scale": acc.get("sim3_scale"),
        "path_mm": acc.get("path_length_mm"),
        "rpe_trans_pct": acc.get("rpe_trans_pct"),
        "rpe_rot_deg": acc.get("rpe_rot_deg_per_frame"),
        "fps": s["fps"],
        "wall_s": wall,
        "ms_per_frame": ms,
        "load_average": list(os.getloadavg()),
        "non_feature_share": (total - net) / total if total > 0 else None,
        "out": rel(out),
    }


def rel(path: str | Path | None) -> str | None:
    """A path as the JSON records it: relative to the repository root (../shared/... for
    the data next to it), so that no machine's absolute path ends up in the results."""
    if path is None:
        return None
    p = Path(path).resolve()
    try:
        return os.path.relpath(p, REPO)
    except ValueError:  # another drive
        return str(path)


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def table(rows: list[dict]) -> str:
    head = (
        "| sequence | features | frames | KF | segments | lost | inliers | ATE SE(3) mm | % path | "
        "ATE Sim(3) mm | RPE % | RPE deg/frame | fps | ms/frame: features / depth / match / pose / refine | non-feature share |"
    )
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        ms = r["ms_per_frame"]
        stages = " / ".join(
            _f(ms.get(k), ".0f") for k in ("features", "depth", "matching", "pose", "refine")
        )
        lines.append(
            f"| {r['sequence']} | {r['features']} | {r['posed']}/{r['frames']} | {r['keyframes']} | {r['segments']} | "
            f"{r['lost_frames']} | {_f(r['inliers_mean'], '.0f')} | {_f(r['ate_se3_mm'], '.3f')} | "
            f"{_f(r['ate_se3_pct_path'], '.2f')} | {_f(r['ate_sim3_mm'], '.3f')} | {_f(r['rpe_trans_pct'], '.1f')} | "
            f"{_f(r['rpe_rot_deg'], '.3f')} | {_f(r['fps'], '.2f')} | {stages} | {_f(r['non_feature_share'], '.0%')} |"
        )
    return "\n".join(lines)


def ratios_vs_sift(rows: list[dict]) -> dict:
    """Per feature type: ATE / SIFT's ATE on each sequence both ran, and their geometric mean.

    The issue's SCARED target is a ratio (RIDE's Sim(3) ATE at most 0.8x SIFT's); one run is
    one sample of it, so the benchmark can run several (``--scared-frames``) and pool them.
    """
    sift = {r["sequence"]: r for r in rows if r["features"] == "sift"}
    out: dict = {}
    for r in rows:
        s = sift.get(r["sequence"])
        if r["features"] == "sift" or s is None:
            continue
        d = out.setdefault(r["features"], {"sequences": [], "sim3": [], "se3": []})
        d["sequences"].append(r["sequence"])
        for key, col in (("sim3", "ate_sim3_mm"), ("se3", "ate_se3_mm")):
            ok = r.get(col) is not None and s.get(col) and r[col] > 0
            d[key].append(r[col] / s[col] if ok else None)
    for d in out.values():
        for key in ("sim3", "se3"):
            v = [x for x in d[key] if x is not None]
            d[f"{key}_geomean"] = float(np.exp(np.mean(np.log(v)))) if v else None
    return out


def ratio_table(ratios: dict) -> str:
    lines = [
        "| features | sequence | Sim(3) ATE / SIFT's | SE(3) ATE / SIFT's |",
        "|---|---|---|---|",
    ]
    for feat, d in ratios.items():
        for seq, a, b in zip(d["sequences"], d["sim3"], d["se3"]):
            lines.append(f"| {feat} | {seq} | {_f(a, '.2f')} | {_f(b, '.2f')} |")
        lines.append(
            f"| {feat} | geometric mean of {len(d['sequences'])} | "
            f"{_f(d['sim3_geomean'], '.2f')} | {_f(d['se3_geomean'], '.2f')} |"
        )
    return "\n".join(lines)


def pool_rows(paths: list[str]) -> list[dict]:
    """The rows of several benchmark JSONs, each tagged with its file, settings and weights.

    ``PATH:FEAT[,FEAT...]`` takes only those feature types' rows from PATH. A (features,
    sequence) pair found twice is ambiguous and refused (InputError).
    """
    from ride_vo.errors import InputError

    rows: list[dict] = []
    seen: dict[tuple[str, str], str] = {}
    for spec in paths:
        path, only = spec, None
        if not Path(spec).exists() and ":" in spec:
            path, feats = spec.rsplit(":", 1)
            only = set(feats.split(","))
        try:
            d = json.loads(Path(path).read_text())
            file_rows = d["rows"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{path}: not a benchmark JSON ({e})") from None
        if not isinstance(file_rows, list) or not all(
            isinstance(r, dict) and {"features", "sequence"} <= set(r) for r in file_rows
        ):
            raise InputError(f"{path}: not a benchmark JSON (rows without features / sequence)")
        for r in file_rows:
            if only is not None and r["features"] not in only:
                continue
            key = (r["features"], r["sequence"])
            if key in seen:
                raise InputError(f"{key[0]} on {key[1]} is in both {seen[key]} and {path}")
            seen[key] = path
            rows.append(
                dict(r, pooled_from=spec, settings=d.get("settings"), model_dir=d.get("model_dir"))
            )
    return rows


def pool(paths: list[str], out: Path, argv: list[str] | None) -> int:
    rows = pool_rows(paths)
    print(table(rows))
    ratios = ratios_vs_sift(rows)
    if ratios:
        print(ratio_table(ratios))
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = ["python", "tools/bench_tracker.py"] + (argv if argv is not None else sys.argv[1:])
    out.write_text(
        json.dumps(
            {
                "command": " ".join(cmd),
                "pooled_from": paths,
                "rows": rows,
                "ratios_vs_sift": ratios,
            },
            indent=2,
        )
    )
    print(f"[bench] wrote {out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--features",
        nargs="+",
        default=None,
        help="default: sift orb (+ ride-p and ride-t where their shipped models are found, see "
        "ride_vo.features.model_dir)",
    )
    p.add_argument("--synth", nargs="*", default=list(SYNTH), help="synthetic kinds (none: skip)")
    p.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    p.add_argument(
        "--synth-seeds",
        nargs="+",
        type=int,
        default=[0],
        metavar="SEED",
        help="render seeds of the synthetic sequences, one scene and path each (default 0); "
        "RANSAC seeds (--set ransac_seed=N) rerun the same scenes, render seeds give others",
    )
    p.add_argument(
        "--scared",
        default=None,
        help="SCARED d9 folder ('' to skip; default ../shared/data/scared_d9_640 next to the "
        "repository)",
    )
    p.add_argument(
        "--scared-frames",
        nargs="+",
        default=["0:100"],
        metavar="START:END[:STEP]",
        help="0-based samples of the SCARED frames, one run each (default 0:100 = frames 1-100)",
    )
    p.add_argument("--preset", default="default")
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="TrackerConfig overrides on top of the preset, e.g. ransac_threshold_px=2",
    )
    p.add_argument(
        "--model-dir",
        default=None,
        help="folder of <name>.onnx weights to use instead of model/ (sets RIDE_VO_MODEL_DIR)",
    )
    p.add_argument("--work", default=None, help="sequences and runs go here (default: runs/bench)")
    p.add_argument("--json", default=None, help="JSON output (default: WORK/tracker.json)")
    p.add_argument(
        "--pool",
        nargs="+",
        default=None,
        metavar="JSON",
        help="run nothing: merge the rows of earlier benchmark JSONs (e.g. deterministic SIFT "
        "rows with new RIDE rows) into one table, ratio table and JSON; JSON:FEAT[,FEAT] "
        "takes only those feature types from a file",
    )
    args = p.parse_args(argv)
    if args.scared is None:
        args.scared = str(SCARED_DEFAULT)
    if args.work is None:
        args.work = str(REPO / "runs" / "bench")
    if args.pool:
        from ride_vo.errors import RideVOError

        try:
            return pool(args.pool, Path(args.json or Path(args.work) / "tracker.json"), argv)
        except RideVOError as e:
            print(f"bench_tracker: {e}", file=sys.stderr)
            return e.exit_code
    logging.basicConfig(level=logging.WARNING)
    if args.model_dir:
        os.environ["RIDE_VO_MODEL_DIR"] = str(Path(args.model_dir).resolve())
    from ride_vo.errors import InputError, NotAvailableError, RideVOError
    from ride_vo.features import LEARNED, NAMES, default_model_path
    from ride_vo.tracker import TrackerConfig
    from ride_vo.tracker import preset as get_preset
    from ride_vo.tracking.config import parse_settings

    try:  # bad input fails here, before any sequence is rendered or run
        settings = parse_settings(args.set)
        TrackerConfig.from_dict(settings, base=get_preset(args.preset))
        for f in args.features or []:
            key = f.strip().lower()
            if key != "auto" and key not in NAMES:
                raise InputError(f"--features {f!r}: unknown; choose from auto, {', '.join(NAMES)}")
            if key in LEARNED and not default_model_path(key).is_file():
                raise NotAvailableError(
                    f"--features {f}: model file {default_model_path(key)} is missing "
                    f"(--model-dir DIR: a folder that has {key}.onnx)"
                )
        if min(args.synth_seeds) < 0:
            raise InputError(f"--synth-seeds {min(args.synth_seeds)}: must be at least 0")
    except RideVOError as e:
        print(f"bench_tracker: {e}", file=sys.stderr)
        return e.exit_code

    feats = args.features or (
        ["sift", "orb"] + [n for n in ("ride-p", "ride-t") if default_model_path(n).is_file()]
    )
    work = Path(args.work)
    rows = []
    for kind, seed in [(k, s) for s in args.synth_seeds for k in args.synth]:
        t0 = time.perf_counter()
        name, tag = synth_name(kind, seed)
        seq = write_synth(
            kind, work / "seq" / f"synth_{kind}_{args.frames}{tag}", args.frames, seed
        )
        print(
            f"[bench] {name}: sequence ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr
        )
        for feat in feats:
            r = run_one(
                seq, feat, work / "runs" / f"{kind}{tag}_{feat}", None, None, args.preset, settings
            )
            r["sequence"] = name
            rows.append(r)
            print(table([r]).splitlines()[-1], file=sys.stderr)
    if args.scared and Path(args.scared).is_dir():
        gt = Path(args.scared) / "pseudo_gt_frames_001-100_tum_mm.txt"
        for spec in args.scared_frames:
            tag = "" if spec == "0:100" else "_" + spec.replace(":", "_")
            for feat in feats:
                r = run_one(
                    Path(args.scared),
                    feat,
                    work / "runs" / f"scared_d9{tag}_{feat}",
                    spec,
                    gt,
                    args.preset,
                    settings,
                )
                r["sequence"] = f"SCARED d9 {spec}"
                rows.append(r)
                print(table([r]).splitlines()[-1], file=sys.stderr)
    print(table(rows))
    ratios = ratios_vs_sift(rows)
    if ratios:
        print(ratio_table(ratios))
    out = Path(args.json) if args.json else work / "tracker.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "command": " ".join(
            ["python", "tools/bench_tracker.py"] + (argv if argv is not None else sys.argv[1:])
        ),
        "machine": f"{platform.machine()} {platform.processor() or ''} cpus={os.cpu_count()}",
        "load_average_at_end": list(os.getloadavg()),
        "settings": settings,
        "model_dir": rel(os.environ.get("RIDE_VO_MODEL_DIR")),
        "rows": rows,
        "ratios_vs_sift": ratios,
    }
    out.write_text(json.dumps(meta, indent=2))
    print(f"[bench] wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
