#!/usr/bin/env python
"""Render a `ride-vo run` recording (run.rrd) to a PNG without the Rerun viewer.

Reads the .rrd back with ``rerun.chunk.RrdReader`` and draws the same content the
viewer's default layout shows, with matplotlib: the left image with keypoints and matches
to the keyframe (inliers green, outliers red) at one frame, the 3D view (estimated and
ground-truth trajectories, keyframes, map points) and the inlier / per-stage time plots.

    python tools/render_rrd.py runs/sample/run.rrd -o docs/images/run.png [--frame N]
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """entity path -> [(frame or -1 when static, {column: value})] in file order."""
    import rerun.chunk as rc

    rows: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    for chunk in rc.RrdReader(str(path)).stream().to_chunks():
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
    strips = _at(rows.get("/world/trajectory/estimated", []), frame, "LineStrips3D:strips")
    if strips:
        P = np.array(strips[0])
        ax3.plot(P[:, 0], P[:, 1], P[:, 2], color=(0, 0.63, 1), lw=2, label="estimated")
    gt = _at(rows.get("/world/trajectory/ground_truth", []), 10**12, "LineStrips3D:strips")
    if gt:
        G = np.array(gt[0])
        ax3.plot(G[:, 0], G[:, 1], G[:, 2], color=(1, 0.47, 0), lw=1.5, label="ground truth")
    kfs = _at(rows.get("/world/keyframes", []), frame, "Points3D:positions")
    if kfs:
        K = np.array(kfs)
        ax3.scatter(K[:, 0], K[:, 1], K[:, 2], color=(0, 0.4, 0.8), s=12, label="keyframes")
    mp = _at(rows.get("/world/map_points", []), frame, "Points3D:positions")
    mc = _at(rows.get("/world/map_points", []), frame, "Points3D:colors")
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
        if ent.startswith("/plots/time_ms/"):
            axt.plot(
                [f for f, _ in r],
                [d["Scalars:scalars"][0] for _, d in r],
                lw=1,
                label=ent.rsplit("/", 1)[-1],
            )
    axt.set_ylabel("ms")
    axt.set_xlabel("frame")
    axt.legend(loc="upper right", fontsize=7, ncol=4)
    fig.suptitle(f"{path} (rendered from the .rrd with matplotlib)", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("rrd", type=Path)
    p.add_argument("-o", "--out", type=Path, default=None, help="PNG (default: next to the .rrd)")
    p.add_argument("--frame", type=int, default=None)
    a = p.parse_args(argv)
    if not a.rrd.is_file():
        print(f"render_rrd: {a.rrd}: no such file", file=sys.stderr)
        return 2
    out = render(a.rrd, a.out or a.rrd.with_suffix(".png"), a.frame)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
