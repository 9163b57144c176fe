"""Surgical tissue tracking, SuPeR's protocol (the paper's Fig. 5, after ReTRo).

SuPeR layout: ``rgb/{:06d}-left.png`` frames and a pickled dict of labels mapping
``'000010'`` ... ``'000520'`` (every 10th frame) to (20, 3) homogeneous pixel coordinates
``(x, y, 1)``; a label with x <= 0 or y <= 0 (or w == 0) is missing. The pickle may hold
that dict directly or under the key ``'gt'``.

Protocol: each labelled frame is matched against the first labelled frame; every tracked
point of the first frame takes the mean motion of its 4 nearest matched keypoints (nearest
in the first frame); the error is the distance to the label divided by the image height.
Reported: the mean per point over frames and the mean over all (point, frame) errors.
Matches are GMS-filtered after matching, as the paper does after dual-softmax.

:func:`write_deforming_sequence` writes a SuPeR-layout sequence with exactly known tracked
points: a textured image under a smooth, time-varying deformation (2D), so the protocol
can be run without SuPeR's frames. It and :func:`write_synth_super` write into a new or
empty folder, or over an earlier such sequence, which their ``synth.json`` marks; they
refuse any other folder.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from ride_vo.errors import InputError

N_NEIGHBOURS = 4
# what the writers of generated sequences put in their folder; synth.json (written first)
# marks it as theirs, since SuPeR's own folders have the same names
SYNTH_MARKER = "synth.json"
_WRITTEN = re.compile(r"synth\.json|labels\.pkl|rgb|rgb/\d{6,}-left\.png")


# ---- SuPeR layout -----------------------------------------------------------------------


def frame_path(folder: str | Path, key: str | int) -> Path:
    """``<folder>/rgb/{:06d}-left.png`` of a label key (``'000010'`` or 10)."""
    return Path(folder) / "rgb" / f"{int(key):06d}-left.png"


def find_labels(folder: str | Path) -> Path:
    """The labels pickle of a SuPeR folder: the one ``*.pkl``/``*.pickle`` file in it."""
    folder = Path(folder)
    if not folder.is_dir():
        what = "not a folder" if folder.exists() else "no such folder"
        raise InputError(f"{folder}: {what} (want a SuPeR folder with a labels pickle)")
    cands = sorted(list(folder.glob("*.pkl")) + list(folder.glob("*.pickle")))
    if not cands:
        raise InputError(f"{folder}: no labels file (*.pkl) in the SuPeR folder")
    if len(cands) > 1:
        names = [c.name for c in cands]
        gt = [c for c in cands if c.stem.lower() in ("gt", "labels", "label")]
        if len(gt) != 1:
            raise InputError(f"{folder}: several label files {names}; pass --labels")
        return gt[0]
    return cands[0]


def read_labels(path: str | Path) -> dict[str, np.ndarray]:
    """Label dict ``{'000010': (20, 3) float64, ...}`` sorted by key."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            obj = pickle.load(fh)
    except FileNotFoundError:
        raise InputError(f"{path}: labels file not found") from None
    except Exception as e:  # noqa: BLE001 - any unpickling problem is bad input
        raise InputError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None
    if isinstance(obj, dict) and "gt" in obj and isinstance(obj["gt"], dict):
        obj = obj["gt"]
    if not isinstance(obj, dict) or not obj:
        raise InputError(f"{path}: expected a dict of frame -> (N, 3) labels")
    frame = {}
    for k in obj:
        try:
            frame[k] = int(k)  # '000010' or 10
        except (TypeError, ValueError, OverflowError):
            raise InputError(
                f"{path}: label key {k!r} is not a frame number (want e.g. '000010')"
            ) from None
        if frame[k] < 0:
            raise InputError(f"{path}: label key {k!r} is a negative frame number")
    out = {}
    for k in sorted(obj, key=frame.__getitem__):
        try:
            a = np.asarray(obj[k], np.float64)
        except (TypeError, ValueError):
            v = repr(obj[k])
            v = v if len(v) <= 40 else v[:37] + "..."
            raise InputError(
                f"{path}: labels of frame {k!r} are not numbers ({v}); want (N, 3) x, y, w"
            ) from None
        if a.ndim != 2 or a.shape[1] not in (2, 3):
            raise InputError(f"{path}: labels of frame {k!r} have shape {a.shape}, want (N, 3)")
        out[str(k)] = a
    return out


def check_labels(labels: dict[str, np.ndarray], path: str | Path, hint: str = "") -> None:
    """An InputError naming ``path`` unless the protocol has something to score: two
    labelled frames or more, and a point valid (:func:`labels_xy`) in the reference (first)
    frame and in a later one, with as many points in every frame. ``hint`` ends the
    message of the last case."""
    keys = list(labels)
    if len(keys) < 2:
        raise InputError(f"{path}: only one labelled frame; tracking needs at least two")
    n = len(labels[keys[0]])
    for k in keys[1:]:
        if len(labels[k]) != n:
            raise InputError(
                f"{path}: frame {k!r} has {len(labels[k])} labelled points, the reference "
                f"frame {keys[0]!r} {n}"
            )
    _, ref_ok = labels_xy(labels[keys[0]])
    if not any((labels_xy(labels[k])[1] & ref_ok).any() for k in keys[1:]):
        raise InputError(
            f"{path}: no valid labels to score: no point is labelled (x > 0, y > 0, w != 0) "
            f"in both the reference frame {keys[0]!r} and a later frame{hint}"
        )


def labels_xy(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous (N, 3) labels -> ((N, 2) pixels, (N,) valid mask)."""
    h = np.asarray(h, np.float64)
    if h.shape[1] == 2:
        xy, w = h, np.ones(len(h))
    else:
        w = h[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = h[:, :2] / np.where(w == 0, np.nan, w)[:, None]
    valid = np.all(np.isfinite(xy), 1) & (xy[:, 0] > 0) & (xy[:, 1] > 0) & (w != 0)
    return np.where(valid[:, None], xy, np.nan), valid


def write_super_layout(
    folder: str | Path, frames: Sequence[np.ndarray], labels: dict[int, np.ndarray]
) -> Path:
    """Write frames as ``rgb/{:06d}-left.png`` (frame i -> index i) and the labels
    ``{frame index: (N, 2) pixels}`` as ``labels.pkl`` (dict ``'%06d'`` -> (N, 3))."""
    folder = Path(folder)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(frames):
        if not cv2.imwrite(str(frame_path(folder, i)), img):
            raise InputError(f"{frame_path(folder, i)}: cannot write image")
    gt = {
        f"{int(k):06d}": np.c_[np.asarray(v, np.float64), np.ones(len(v))]
        for k, v in sorted(labels.items())
    }
    with open(folder / "labels.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    return folder


def check_synthetic_folder(folder: str | Path) -> bool:
    """Whether ``folder`` holds an earlier generated sequence (then the next one replaces
    it); False when it is new or empty; an InputError when it holds anything else."""
    folder = Path(folder)
    if not folder.exists():
        return False
    if not folder.is_dir():
        raise InputError(f"--synthetic {folder}: not a folder")
    paths = []  # relative to folder; links are never the writers' own
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root, name)
            paths.append((p.relative_to(folder).as_posix(), p.is_symlink()))
    if not paths:
        return False
    marked = (folder / SYNTH_MARKER).is_file()
    other = sorted(rel for rel, link in paths if link or not _WRITTEN.fullmatch(rel))
    if marked and not other:
        return True
    why = [] if marked else [f"has no {SYNTH_MARKER}"]
    if other:
        why.append(f"holds {', '.join(other[:5])}{' ...' if len(other) > 5 else ''}")
    raise InputError(
        f"--synthetic {folder}: the folder is not empty and not an earlier --synthetic "
        f"sequence (it {' and '.join(why)}); choose a new or empty folder"
    )


def _start_synthetic_folder(folder: Path, **about) -> None:
    """Replace an earlier generated sequence in ``folder`` (refuse anything else, see
    :func:`check_synthetic_folder`) and mark the folder as the writer's own."""
    if check_synthetic_folder(folder):
        for p in folder.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"written_by": "ride_vo.eval.tracking", **about}, indent=2, default=str)
    (folder / SYNTH_MARKER).write_text(text + "\n")


# ---- the protocol -----------------------------------------------------------------------


def move_points(
    points: np.ndarray, kp_ref: np.ndarray, kp_cur: np.ndarray, k: int = N_NEIGHBOURS
) -> np.ndarray:
    """Move each point by the mean motion of its ``k`` nearest matched reference keypoints.

    ``kp_ref[i] <-> kp_cur[i]`` are matches (pixels); returns (N, 2), NaN without matches.
    """
    points = np.asarray(points, np.float64).reshape(-1, 2)
    kp_ref = np.asarray(kp_ref, np.float64).reshape(-1, 2)
    kp_cur = np.asarray(kp_cur, np.float64).reshape(-1, 2)
    if len(kp_ref) == 0:
        return np.full_like(points, np.nan)
    from scipy.spatial import cKDTree

    k = min(k, len(kp_ref))
    ok = np.all(np.isfinite(points), 1)
    out = np.full_like(points, np.nan)
    _, idx = cKDTree(kp_ref).query(points[ok], k=k)
    idx = np.asarray(idx).reshape(ok.sum(), k)
    motion = (kp_cur - kp_ref)[idx].mean(1)
    out[ok] = points[ok] + motion
    return out


def tracking_benchmark(
    frames: Callable[[str], np.ndarray],
    labels: dict[str, np.ndarray],
    methods: Sequence,
    gms: bool = True,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Run SuPeR's protocol for every method.

    ``frames(key) -> uint8 image`` of a label key; ``labels`` from :func:`read_labels`.
    Returns ``{label: {"mean_error": .., "per_point": [...], "per_frame": {key: ..},
    "mean_matches": ..}}``; errors are pixel distances divided by the image height.
    """
    keys = list(labels)
    if len(keys) < 2:
        raise InputError("tracking needs at least two labelled frames")
    ref_key = keys[0]
    ref_img = frames(ref_key)
    height = ref_img.shape[0]
    ref_pts, ref_ok = labels_xy(labels[ref_key])
    out = {}
    for m in methods:
        f0 = m.extract(ref_img)
        errors = np.full((len(keys) - 1, len(ref_pts)), np.nan)
        n_matches = []
        for r, key in enumerate(keys[1:]):
            f1 = m.extract(frames(key))
            idx = m.match(f0, f1)
            if gms and len(idx):
                from ride_vo.matching import gms_filter

                idx = gms_filter(f0, f1, idx)
            n_matches.append(len(idx))
            pred = move_points(ref_pts, f0.keypoints[idx[:, 0]], f1.keypoints[idx[:, 1]])
            gt, ok = labels_xy(labels[key])
            ok &= ref_ok
            e = np.linalg.norm(pred - gt, axis=1) / height
            e[~ok] = np.nan
            # a point whose prediction failed (no matches) counts as its label's distance
            # from the unmoved start: no motion estimate
            miss = ok & ~np.isfinite(e)
            e[miss] = np.linalg.norm(ref_pts[miss] - gt[miss], axis=1) / height
            errors[r] = e
            if progress:
                progress(1)
        per_point = _nanmean(errors, axis=0)
        out[m.label] = {
            "mean_error": float(_nanmean(errors)) if np.isfinite(errors).any() else None,
            "per_point": per_point.tolist(),
            "per_frame": {k: float(_nanmean(errors[r])) for r, k in enumerate(keys[1:])},
            "mean_matches": float(np.mean(n_matches)),
            "image_height": int(height),
            "gms": bool(gms),
        }
    return out


def no_motion_error(labels: dict[str, np.ndarray], height: int) -> float:
    """The protocol's error if every point stayed where the first labelled frame has it:
    the scale of the motion to be tracked (distance / image height)."""
    keys = list(labels)
    ref, ref_ok = labels_xy(labels[keys[0]])
    errs = []
    for k in keys[1:]:
        xy, ok = labels_xy(labels[k])
        ok &= ref_ok
        errs.append(np.linalg.norm(xy[ok] - ref[ok], axis=1) / height)
    e = np.concatenate(errs) if errs else np.zeros(0)
    return float(e.mean()) if len(e) else float("nan")


def _nanmean(a: np.ndarray, axis: int | None = None):
    """nanmean that returns NaN for all-NaN slices without a warning."""
    a = np.asarray(a, np.float64)
    ok = np.isfinite(a)
    n = ok.sum(axis=axis)
    s = np.where(ok, a, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


# ---- a deforming sequence with known points ---------------------------------------------


def _texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    try:
        from ride_vo.synth.noise import fractal_field

        f = fractal_field(rng, shape, (48.0, 16.0, 6.0, 2.5), (1.0, 0.6, 0.45, 0.3))
    except ImportError:
        f = sum(
            cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), s) * s
            for s in (12.0, 4.0, 1.5)
        )
    f = (f - f.mean()) / (f.std() + 1e-9)
    img = 120 + 45 * np.tanh(f)
    return np.clip(img, 0, 255).astype(np.float32)


def _displacement(shape: tuple[int, int], t: float, amp: float, seed: int):
    """Backward map offset e_t(y) (px) of a smooth deformation at time t in [0, 1]."""
    h, w = shape
    rng = np.random.default_rng(seed)
    waves = [
        (rng.uniform(0.6, 1.6, 2) * 2 * np.pi / np.array([w, h]), rng.uniform(0, 2 * np.pi, 2))
        for _ in range(3)
    ]
    s = np.sin(np.pi * t)  # breathing-like: out and back

    def e(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ex = np.zeros_like(x, dtype=np.float64)
        ey = np.zeros_like(x, dtype=np.float64)
        for (kx, ky), (p, q) in waves:
            ex += np.sin(kx * x + p) * np.cos(ky * y + q)
            ey += np.cos(kx * x + q) * np.sin(ky * y + p)
        drift = 4.0 * t  # slow translation on top of the deformation
        return amp * s * ex / 3 + drift, amp * s * ey / 3 + 0.5 * drift

    return e


def make_deforming_sequence(
    size: tuple[int, int] = (640, 480),
    n_frames: int = 521,
    label_every: int = 10,
    n_points: int = 20,
    amplitude_px: float = 12.0,
    seed: int = 0,
) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """Frames of a textured sheet under a smooth deformation, and the exact pixel positions
    of ``n_points`` material points at every ``label_every``-th frame (from frame
    ``label_every``, like SuPeR's '000010'...).

    Frame t shows ``I_t(y) = I_0(y + e_t(y))``; a material point p0 of I_0 sits where
    ``y + e_t(y) = p0``, solved by fixed-point iteration to 1e-6 px.
    ``size`` is (width, height); BGR uint8 frames.
    """
    w, h = size
    rng = np.random.default_rng(seed)
    tex = _texture(rng, (h, w))
    margin = 0.15
    pts0 = np.c_[
        rng.uniform(margin * w, (1 - margin) * w, n_points),
        rng.uniform(margin * h, (1 - margin) * h, n_points),
    ]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    frames, labels = [], {}
    for i in range(n_frames):
        t = i / max(1, n_frames - 1)
        e = _displacement((h, w), t, amplitude_px, seed + 1)
        ex, ey = e(xs, ys)
        img = cv2.remap(
            tex,
            (xs + ex).astype(np.float32),
            (ys + ey).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        g = np.clip(np.round(img), 0, 255).astype(np.uint8)
        frames.append(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
        if i >= label_every and i % label_every == 0:
            p = pts0.copy()
            for _ in range(100):
                dx, dy = e(p[:, 0], p[:, 1])
                q = pts0 - np.c_[dx, dy]
                done = np.abs(q - p).max() < 1e-7
                p = q
                if done:
                    break
            labels[i] = p
    return frames, labels


def write_deforming_sequence(folder: str | Path, **kwargs) -> Path:
    """:func:`make_deforming_sequence` written in SuPeR's layout (see its options) into a
    new or empty ``folder`` or over an earlier generated sequence there (module docstring)."""
    _start_synthetic_folder(Path(folder), kind="warp", **kwargs)
    frames, labels = make_deforming_sequence(**kwargs)
    return write_super_layout(folder, frames, labels)


def make_synth_super(
    n_frames: int = 201,
    size: tuple[int, int] = (640, 480),
    label_every: int = 10,
    n_points: int = 20,
    seed: int = 0,
    motion: str = "gentle",
    breathing_mm: float = 4.0,
    fps: float = 25.0,
    path_frames: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Labelled frames of a rendered deforming tissue scene (:mod:`ride_vo.synth`).

    Returns ``({frame: BGR image}, {frame: (n_points, 2) pixels, NaN where hidden})`` for
    frames ``label_every, 2 * label_every, ...`` below ``n_frames``. The tracked points are
    material points of the breathing tissue picked on a grid in the first labelled frame;
    at every labelled frame they are re-projected exactly (``Scene.surface_point`` +
    ``Scene.project``) and marked missing when outside the image or occluded (a ray cast
    at the projection hits another material point).

    SuPeR's camera hardly moves while the tissue deforms: the camera path is laid out over
    ``path_frames`` (default ``10 * n_frames``) of which only the first ``n_frames`` are
    used, so the camera drifts slowly; ``fps`` (25) sets the breathing clock (period 4 s).
    """
    from ride_vo.synth import Scene, SynthConfig

    path_frames = max(n_frames, path_frames if path_frames is not None else 10 * n_frames)
    cfg = SynthConfig(
        frames=path_frames,
        size=size,
        seed=seed,
        motion=motion,
        fps=fps,
        deform="breathing",
        breathing_mm=breathing_mm,
    )
    scene = Scene(cfg)
    w, h = size
    keys = list(range(label_every, n_frames, label_every))
    if len(keys) < 2:
        raise InputError(f"need at least two labelled frames: n_frames {n_frames} too small")
    gx = max(1, int(np.ceil(np.sqrt(n_points * w / h))))
    gy = int(np.ceil(n_points / gx))
    xs = np.linspace(0.2 * w, 0.8 * w, gx)
    ys = np.linspace(0.2 * h, 0.8 * h, gy)
    pix0 = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)[:n_points]
    uv, _ = scene.raycast(keys[0], pix0)
    frames, labels = {}, {}
    for k in keys:
        X = scene.surface_point(k, uv[:, 0], uv[:, 1])
        px, _ = scene.project(k, X)
        inside = np.all(np.isfinite(px), 1) & (px[:, 0] >= 0) & (px[:, 1] >= 0)
        inside &= (px[:, 0] <= w - 1) & (px[:, 1] <= h - 1)
        seen = np.full(len(px), False)
        if inside.any():
            uv_k, _ = scene.raycast(k, px[inside])
            seen[inside] = np.linalg.norm(uv_k - uv[inside], axis=1) < 0.05  # mm
        px[~(inside & seen)] = np.nan
        labels[k] = px
        frames[k] = scene.render(k).left
        if progress:
            progress(1)
    return frames, labels


def write_synth_super(folder: str | Path, **kwargs) -> Path:
    """:func:`make_synth_super` written in SuPeR's layout (labelled frames only; hidden
    points as (0, 0, 0), which the protocol skips) into a new or empty ``folder`` or over an
    earlier generated sequence there (module docstring)."""
    folder = Path(folder)
    _start_synthetic_folder(
        folder, kind="render", **{k: v for k, v in kwargs.items() if k != "progress"}
    )
    frames, labels = make_synth_super(**kwargs)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    for k, img in frames.items():
        if not cv2.imwrite(str(frame_path(folder, k)), img):
            raise InputError(f"{frame_path(folder, k)}: cannot write image")
    gt = {}
    for k, p in labels.items():
        hpts = np.c_[p, np.ones(len(p))]
        hpts[~np.all(np.isfinite(p), 1)] = 0.0
        gt[f"{k:06d}"] = hpts
    with open(folder / "labels.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    return folder
