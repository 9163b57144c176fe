"""Markdown tables, JSON and PNG plots of the experiments' results (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(x: Any) -> Any:
    """Plain JSON types; non-finite floats become null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.integer | bool | np.bool_):
        return int(x) if not isinstance(x, bool | np.bool_) else bool(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if np.isfinite(v) else None
    return x


def write_json(path: str | Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(obj), indent=1) + "\n")
    tmp.replace(path)


def md_table(headers: list[str], rows: list[list[Any]], digits: int = 3) -> str:
    """A GitHub Markdown table; floats with ``digits`` decimals, non-finite as '-'."""

    def cell(v: Any) -> str:
        if isinstance(v, float | np.floating):
            return "-" if not np.isfinite(v) else f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _group_parts(group: str) -> dict[str, str]:
    """``"gap 3, roll 90"`` -> ``{"gap": "3", "roll": "90"}``."""
    out = {}
    for part in group.split(","):
        k, _, v = part.strip().partition(" ")
        if v:
            out[k] = v
    return out


def pose_by(results: dict, key: str, thr: float) -> tuple[list[str], dict[str, list[float]]]:
    """AUC@thr per method for each value of ``key`` (``roll``/``gap``) pooled over the other
    groups: (sorted values, {method: [auc per value]})."""
    from ride_vo.eval.metrics import pose_auc

    values: list[str] = []
    for r in results.values():
        for p in r["pairs"]:
            v = _group_parts(p["group"]).get(key)
            if v is not None and v not in values:
                values.append(v)
    values.sort(key=float)
    out = {}
    for label, r in results.items():
        row = []
        for v in values:
            errs = [
                float("inf") if p["error_deg"] is None else p["error_deg"]
                for p in r["pairs"]
                if _group_parts(p["group"]).get(key) == v
            ]
            row.append(pose_auc(errs, [thr])[float(thr)] if errs else float("nan"))
        out[label] = row
    return values, out


def plot_pose_by(results: dict, key: str, path: str | Path, thr: float = 10.0) -> None:
    """AUC@thr against the roll angle or frame gap, one line per method."""
    values, table = pose_by(results, key, thr)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    x = [float(v) for v in values]
    for label, row in table.items():
        ax.plot(x, row, "o-", label=label)
    ax.set_xticks(x)
    ax.set_xlabel("roll of the second image (degrees)" if key == "roll" else f"frame {key}")
    ax.set_ylabel(f"pose AUC @ {thr:g} deg")
    _finish(plt, fig, ax, path)


def pose_pivot(results: dict, key: str, thr: float) -> str:
    """Markdown table of :func:`pose_by` (empty when ``key`` has under two values)."""
    values, table = pose_by(results, key, thr)
    if len(values) < 2:
        return ""
    rows = [[label] + row for label, row in table.items()]
    return md_table(["method"] + [f"{key} {v}" for v in values], rows)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, ax, path: str | Path, unit_y: bool = True, grid_axis: str = "both") -> None:
    """The common end of every plot here: [0, 1] y axis (scores, fractions), grid, legend,
    saved at 110 dpi and closed."""
    if unit_y:
        ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3, axis=grid_axis)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_rotation_curve(results: dict, path: str | Path, eps: float = 3.0) -> None:
    """MMA at ``eps`` px per rotation angle, one line per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, r in results.items():
        angles = sorted(r["per_angle"])
        ax.plot(
            angles, [r["per_angle"][a].get(eps, np.nan) for a in angles], "o-", ms=3, label=label
        )
    ax.set_xlabel("rotation (degrees)")
    ax.set_ylabel(f"MMA @ {eps:g} px")
    ax.set_xticks(range(0, 361, 45))
    _finish(plt, fig, ax, path)


def plot_pose_groups(results: dict, path: str | Path, xlabel: str, thr: float = 10.0) -> None:
    """AUC at ``thr`` degrees per group (roll angle / frame gap), one line per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, r in results.items():
        gs = list(r["groups"])
        ax.plot(range(len(gs)), [r["groups"][g]["auc"][thr] for g in gs], "o-", label=label)
        ax.set_xticks(range(len(gs)), [str(g) for g in gs])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"pose AUC @ {thr:g} deg")
    _finish(plt, fig, ax, path)


def plot_pose_cdf(results: dict, path: str | Path, max_deg: float = 20.0) -> None:
    """Cumulative fraction of pairs under each pose error (failures never arrive)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, r in results.items():
        e = np.sort([p["error_deg"] for p in r["pairs"]])
        n = len(e)
        e = np.where(np.isfinite(e), e, np.inf)
        x = np.concatenate([[0], e[e <= max_deg], [max_deg]])
        y = np.concatenate(
            [[0], np.arange(1, (e <= max_deg).sum() + 1) / n, [(e <= max_deg).sum() / n]]
        )
        ax.step(x, y, where="post", label=label)
    ax.set_xlabel("pose error (degrees)")
    ax.set_ylabel("fraction of pairs")
    ax.set_xlim(0, max_deg)
    _finish(plt, fig, ax, path)


def plot_tracking(results: dict, path: str | Path) -> None:
    """Per-point mean error / image height, grouped bars per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    labels = list(results)
    n = len(labels)
    for k, label in enumerate(labels):
        pp = np.asarray(results[label]["per_point"], float)
        x = np.arange(len(pp)) + (k - (n - 1) / 2) * 0.8 / max(n, 1)
        mean = results[label]["mean_error"]  # None: no valid label to score
        mean = "n/a" if mean is None else f"{mean:.4f}"
        ax.bar(x, pp, width=0.8 / max(n, 1), label=f"{label} (mean {mean})")
    ax.set_xticks(range(max(len(r["per_point"]) for r in results.values())))
    ax.set_xlabel("tracked point")
    ax.set_ylabel("mean error / image height")
    _finish(plt, fig, ax, path, unit_y=False, grid_axis="y")
