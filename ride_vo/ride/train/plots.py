"""Training and validation curves from ``train.csv`` / ``val.csv`` into ``curves.png``."""

from __future__ import annotations

import csv
import math
from pathlib import Path


def _read(path: Path) -> dict[str, list[float]]:
    if not path.exists():
        return {}
    with path.open() as f:
        rows = list(csv.DictReader(f))
    out: dict[str, list[float]] = {}
    for r in rows:
        for k, v in r.items():
            try:
                out.setdefault(k, []).append(float(v))
            except (TypeError, ValueError):
                out.setdefault(k, []).append(float("nan"))
    return out


def plot_curves(folder: str | Path, out: str | Path | None = None) -> Path:
    """Plot the loss terms (train and validation) and the rotated-pair MMA; returns the PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    tr, va = _read(folder / "train.csv"), _read(folder / "val.csv")
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, key in zip(axes[:3], ["orientation", "description", "keypoint"]):
        if tr.get(key):
            ax.plot(tr["iteration"], tr[key], lw=0.8, alpha=0.7, label="train")
        if va.get(key):
            ax.plot(va["iteration"], va[key], "o-", ms=3, label="validation")
        if key == "orientation":  # a uniform histogram's entropy / G: log(8) / 8
            ax.axhline(math.log(8) / 8, ls="--", lw=0.8, color="gray", label="uniform")
        ax.set_title(f"L_{key[0].upper()} ({key})")
        ax.set_xlabel("iteration")
        ax.legend()
    ax = axes[3]
    for key, lab in [("mma3_rot", "MMA@3"), ("mma5_rot", "MMA@5")]:
        if va.get(key):
            ax.plot(va["iteration"], va[key], "o-", ms=3, label=lab)
    ax.set_title("validation MMA, rotated pairs")
    ax.set_xlabel("iteration")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    path = Path(out) if out else folder / "curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
