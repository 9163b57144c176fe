#!/usr/bin/env python
"""The tracker's matches and keypoint depth against the exact geometry of generated sequences.

    python tools/synth_matches.py --features ride-p ride-p@DIR [--kinds gentle roll]
        [--seeds 0 1 2] [--frames 60] [--steps 1 3] [--set KEY=VALUE ...] [--json OUT]

``NAME@DIR`` takes a learned feature's weights from ``DIR/NAME.onnx`` (and its int8 and
trunk/head files beside it: a ``ride-vo export`` folder) instead of the shipped ones, so
several checkpoints are scored on the same rendered frames in one run.

Renders rigid synthetic stereo sequences (``ride_vo.synth``, the tracker benchmark's
``gentle`` and ``roll`` kinds; render seed = scene, texture and camera path) and, for each
feature type at the tracker's settings (``TrackerConfig``: input size, keypoints, NMS,
sub-pixel keypoints, alignment, precision, matcher), scores what the tracker's front end
gets from it, with the renderer's exact depth and poses as the reference:

- matches of frame i to frame i + step (i every ``--every`` frames), by the tracker's
  matcher: per pair, how many land within 0.5 / 1 / 2 / 3 px of where the exact geometry
  puts their partner, and the median error of those within 3 px (keypoint localisation);
- stereo depth at the keypoints (the tracker's SGBM on the rectified pair, sampled as the
  tracker samples it): the share with a depth, its median relative error against the
  exact depth and the share off by more than 5 %.

No tracking runs: these are the inputs of PnP and of the keyframes' 3D points, so a
checkpoint's features can be compared without the tracker's keyframe decisions, which
make trajectory errors on short sequences depend on a few frames. Prints a Markdown table
(all sequences pooled per feature type) and writes every figure to JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ride_vo import geometry as geo

REPO = Path(__file__).resolve().parents[1]
THRESHOLDS_PX = (0.5, 1.0, 2.0, 3.0)
RIGID_KINDS = ("gentle", "roll")  # bench_tracker's kinds without tissue deformation


def rectified_views(frames: list, rect) -> list[dict]:
    """Per rendered frame: rectified left/right images, the exact depth of the rectified
    left camera and its camera-to-world pose (mm)."""
    return [
        {
            "left": rect.rectify_left(fr.left),
            "right": rect.rectify_right(fr.right),
            "depth": rect.rectify_depth(fr.depth_left),
            "T_wc": rect.pose_to_rectified(fr.T_wc),
        }
        for fr in frames
    ]


def bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float map at pixels (N, 2) (x, y); NaN outside or in holes."""
    h, w = img.shape
    x, y = pts[:, 0], pts[:, 1]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    out = np.full(len(pts), np.nan)
    xi, yi = x0[inside], y0[inside]
    ax, ay = x[inside] - xi, y[inside] - yi
    out[inside] = (
        img[yi, xi] * (1 - ax) * (1 - ay)
        + img[yi, xi + 1] * ax * (1 - ay)
        + img[yi + 1, xi] * (1 - ax) * ay
        + img[yi + 1, xi + 1] * ax * ay
    )
    return out


def transfer_errors(
    K: np.ndarray,
    p0: np.ndarray,
    z0: np.ndarray,
    T_wc0: np.ndarray,
    T_wc1: np.ndarray,
    p1: np.ndarray,
) -> np.ndarray:
    """Pixel distance between p1 and where p0 (with z-depth z0, mm) projects into view 1."""
    X1 = geo.transform_points(geo.inv_se3(T_wc1) @ T_wc0, geo.backproject(K, p0, z0))
    return np.linalg.norm(geo.project(K, X1)[0] - p1, axis=1)


def score_sequence(views: list[dict], rect, extractor, match, steps, every) -> dict:
    """One feature type on one rendered sequence; ``views[i]["disparity"]`` (the tracker's
    SGBM map) is set for the frames a pair starts at."""
    from ride_vo.stereo_depth import keypoint_depth_from_disparity, sample_map

    K = np.asarray(rect.K, np.float64)
    feats = [extractor(cv2.cvtColor(v["left"], cv2.COLOR_BGR2GRAY)) for v in views]
    starts = list(range(0, len(views), every))
    res: dict = {"keypoints_per_frame": float(np.mean([len(f) for f in feats]))}
    for s in steps:
        counts = {t: 0 for t in THRESHOLDS_PX}
        n_matches, pairs, within3 = 0, 0, []
        for i in starts:
            j = i + s
            if j >= len(views):
                continue
            f0, f1 = feats[i], feats[j]
            m = np.asarray(match(f0, f1), np.int64).reshape(-1, 2)
            p0 = f0.keypoints[m[:, 0]].astype(np.float64)
            p1 = f1.keypoints[m[:, 1]].astype(np.float64)
            z0 = bilinear(views[i]["depth"].astype(np.float64), p0)
            err = transfer_errors(K, p0, z0, views[i]["T_wc"], views[j]["T_wc"], p1)
            err = np.where(np.isfinite(err), err, np.inf)  # no exact depth: not correct
            pairs += 1
            n_matches += len(m)
            for t in THRESHOLDS_PX:
                counts[t] += int((err < t).sum())
            within3.append(err[err < 3.0])
        e3 = np.concatenate(within3) if within3 else np.zeros(0)
        res[f"step_{s}"] = {
            "pairs": pairs,
            "matches_per_pair": n_matches / max(pairs, 1),
            **{f"within_{t:g}px_per_pair": counts[t] / max(pairs, 1) for t in THRESHOLDS_PX},
            "precision_3px": counts[3.0] / max(n_matches, 1),
            "median_error_within_3px": float(np.median(e3)) if len(e3) else None,
        }
    rel, n_kp, n_valid = [], 0, 0
    for i in starts:
        f = feats[i]
        z = keypoint_depth_from_disparity(
            views[i]["disparity"], f.keypoints, K[0, 0], rect.baseline_mm
        )
        zt = sample_map(views[i]["depth"], f.keypoints)
        ok = np.isfinite(z) & (z > 0) & np.isfinite(zt)
        n_kp += len(f)
        n_valid += int(ok.sum())
        rel.append(np.abs(z[ok] - zt[ok]) / zt[ok])
    r = np.concatenate(rel) if rel else np.zeros(0)
    res["depth"] = {
        "frames": len(starts),
        "share_with_depth": n_valid / max(n_kp, 1),
        "median_relative_error": float(np.median(r)) if len(r) else None,
        "share_over_5pc": float((r > 0.05).mean()) if len(r) else None,
    }
    return res


def pooled(seqs: list[dict], steps) -> dict:
    """Per feature type: the sequences' figures averaged (each sequence weighs the same)."""
    out: dict = {
        "sequences": len(seqs),
        "keypoints_per_frame": float(np.mean([r["keypoints_per_frame"] for r in seqs])),
    }
    for s in steps:
        rows = [r[f"step_{s}"] for r in seqs]
        out[f"step_{s}"] = {
            k: float(np.mean([r[k] for r in rows if r[k] is not None]))
            for k in rows[0]
            if k != "pairs"
        }
    rows = [r["depth"] for r in seqs]
    out["depth"] = {
        k: float(np.mean([r[k] for r in rows if r[k] is not None]))
        for k in rows[0]
        if k != "frames"
    }
    return out


def table(results: dict, steps) -> str:
    head = ["features", "keypoints"]
    for s in steps:
        head += [f"step {s}: matches", "< 0.5 px", "< 1 px", "< 3 px", "median px (< 3)"]
    head += ["with depth", "depth error, median", "depth off > 5 %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        p = r["pooled"]
        cells = [name, f"{p['keypoints_per_frame']:.0f}"]
        for s in steps:
            q = p[f"step_{s}"]
            cells += [
                f"{q['matches_per_pair']:.0f}",
                f"{q['within_0.5px_per_pair']:.0f}",
                f"{q['within_1px_per_pair']:.0f}",
                f"{q['within_3px_per_pair']:.0f}",
                f"{q['median_error_within_3px']:.3f}",
            ]
        d = p["depth"]
        cells += [
            f"{d['share_with_depth']:.3f}",
            f"{100 * d['median_relative_error']:.2f} %",
            f"{100 * d['share_over_5pc']:.2f} %",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--features",
        nargs="+",
        default=["ride-p"],
        metavar="NAME[@DIR]",
        help="feature types (ride-p); NAME@DIR: a learned one's weights from DIR/NAME.onnx",
    )
    ap.add_argument("--kinds", nargs="+", default=list(RIGID_KINDS), help="gentle roll")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="render seeds (0)")
    ap.add_argument("--frames", type=int, default=60, help="frames per sequence (60)")
    ap.add_argument("--size", default="640x512", help="image size WxH (640x512)")
    ap.add_argument("--steps", nargs="+", type=int, default=[1, 3], help="frame gaps (1 3)")
    ap.add_argument("--every", type=int, default=2, help="a pair starts every N frames (2)")
    ap.add_argument(
        "--set", nargs="+", default=[], metavar="KEY=VALUE", help="tracker settings (JSON values)"
    )
    ap.add_argument("--json", type=Path, help="write every figure here")
    args = ap.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"synth_matches: {msg}", file=sys.stderr)
        return 2

    bad = [k for k in args.kinds if k not in RIGID_KINDS]
    if bad:
        return fail(
            f"kind {bad[0]!r}: choose from {', '.join(RIGID_KINDS)} (the exact geometry needs a "
            "rigid scene)"
        )
    if args.frames < 2 or args.every < 1 or min(args.steps) < 1:
        return fail("--frames must be >= 2, --every and --steps >= 1")
    if min(args.seeds) < 0:
        return fail(f"--seeds {min(args.seeds)}: must be at least 0")
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        return fail(f"--size {args.size!r}: expected WxH, e.g. 640x512")
    sys.path.insert(0, str(REPO / "tools"))
    from bench_tracker import SYNTH

    from ride_vo.datasets.rectify import Rectification
    from ride_vo.errors import InputError, NotAvailableError
    from ride_vo.features import LEARNED, load_extractor
    from ride_vo.matching import match as match_features
    from ride_vo.stereo_depth import sgbm_disparity
    from ride_vo.synth.render import Scene, SynthConfig
    from ride_vo.tracking import TrackerConfig
    from ride_vo.tracking.config import parse_settings
    from ride_vo.tracking.extraction import extractor_options, matcher_for, resolve_features
    from ride_vo.tracking.mapping import stereo_config

    try:
        cfg = TrackerConfig.from_dict(parse_settings(args.set))
        extractors = {}
        for spec in args.features:
            name, _, folder = spec.partition("@")
            fname, size, _ = resolve_features(dataclasses.replace(cfg, features=name))
            opts = extractor_options(cfg, fname, size)
            if folder:
                if fname not in LEARNED:
                    return fail(f"{spec}: @DIR applies to learned features only")
                opts["model_path"] = Path(folder) / f"{fname}.onnx"
            method, mopts = matcher_for(cfg, fname)
            extractors[spec] = (load_extractor(fname, **opts), method, mopts)
    except (InputError, NotAvailableError, ValueError) as e:
        return fail(str(e))
    stereo_cfg = stereo_config(cfg)

    per_seq: dict[str, list[dict]] = {n: [] for n in args.features}
    for seed in args.seeds:
        for kind in args.kinds:
            t0 = time.perf_counter()
            scfg = SynthConfig(frames=args.frames, size=(w, h), seed=seed, **SYNTH[kind])
            scene = Scene(scfg)
            frames = [scene.render(k) for k in range(args.frames)]
            rect = Rectification(scene.calibration)
            views = rectified_views(frames, rect)
            for v in views[:: args.every]:  # one SGBM map per start frame, for every feature
                v["disparity"] = sgbm_disparity(
                    v["left"], v["right"], rect.K[0, 0], rect.baseline_mm, stereo_cfg
                )
            print(
                f"[synth_matches] {kind} seed {seed}: rendered in {time.perf_counter() - t0:.0f} s",
                file=sys.stderr,
            )
            for name, (ex, method, mopts) in extractors.items():

                def match(f0, f1, method=method, mopts=mopts):
                    return match_features(f0, f1, method=method, **mopts)

                r = score_sequence(views, rect, ex, match, args.steps, args.every)
                r.update({"kind": kind, "seed": seed})
                per_seq[name].append(r)
    results = {
        n: {"pooled": pooled(rows, args.steps), "sequences": rows} for n, rows in per_seq.items()
    }
    print(table(results, args.steps))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        out = {
            "command": " ".join(["python", "tools/synth_matches.py"] + (argv or sys.argv[1:])),
            "machine": f"{platform.machine()} cpus={os.cpu_count()}",
            "settings": parse_settings(args.set),
            "results": results,
        }
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
