"""Make docs/synthetic_vs_real.png: generated frames (bottom row) next to real SCARED frames
(top row), so anyone can judge the renderer's realism at a glance.

    python tools/make_synthetic_vs_real.py [--real ../shared/data/scared_d9_640/left]
                                           [--out docs/synthetic_vs_real.png]

Real frames are read from the (not redistributable) local data folder and only appear
downscaled in the figure. Synthetic frames are rendered at 640x512 with ride_vo.synth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]

# (seed, motion, deform, frame): the three synthetic panels
SYNTH = [(0, "gentle", "none", 0), (1, "roll", "none", 60), (2, "gentle", "breathing", 30)]
REAL = [20, 95, 160]  # frame numbers in scared_d9_640/left/frame_%05d.jpg
TILE = (320, 256)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--real", default=str(REPO.parent / "shared" / "data" / "scared_d9_640" / "left")
    )
    ap.add_argument("--out", default=str(REPO / "docs" / "synthetic_vs_real.png"))
    args = ap.parse_args(argv)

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


if __name__ == "__main__":
    sys.exit(main())
