"""Matching under large in-plane rotation (the paper's Table II and its MMA@3 figure).

Targets are the source rotated about its centre by 0, 10, ..., 350 degrees at the same
content scale: the canvas grows to hold the whole rotated image and the empty area is a
smooth grayscale background (the source's mean gray, blended over the anti-aliased edge).
Angles are counter-clockwise as displayed (OpenCV's ``getRotationMatrix2D`` sign).
The returned 3x3 homography maps source pixels (x, y) (integer = pixel centre) to target
pixels exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import cv2
import numpy as np

from ride_vo.eval.metrics import DEFAULT_MMA_EPS, matching_accuracy, mean_matching_accuracy

DEFAULT_ANGLES = tuple(range(0, 360, 10))
GROUP_STEP_DEG = 45.0  # C8's elements; RIDE is pixel-exact at quarter turns only
OFF_GRID_MIN_DEG = 15.0  # "off-grid": at least this far from a multiple of 45 degrees


def offset_from_group(angle_deg: float, step: float = GROUP_STEP_DEG) -> float:
    """Distance (degrees, in [0, step/2]) from ``angle_deg`` to the nearest multiple of
    ``step``, rounded to 1e-6 so that sampled angles group exactly."""
    r = float(angle_deg) % step
    return round(min(r, step - r), 6)


def offset_group(angle_deg: float, step: float = GROUP_STEP_DEG) -> str:
    """The group an angle falls in: ``"quarter turns"`` (multiples of 90), ``"0"`` (the
    other multiples of 45), else its distance to the nearest multiple of 45 (``"15"``)."""
    off = offset_from_group(angle_deg, step)
    if off == 0.0:
        return "quarter turns" if offset_from_group(angle_deg, 2 * step) == 0.0 else "0"
    return f"{off:g}"


def group_by_offset(pairs: Sequence[dict], eps: Sequence[float]) -> dict:
    """Per-pair results (``rotation_benchmark``'s ``pairs``) pooled by :func:`offset_group`,
    plus ``"off-grid"`` (at least 15 degrees from a multiple of 45) and ``"all"``.

    Each group: ``{"angles": [...], "pairs": n, "mma": {eps: v}, "matches": mean matches,
    "correct": mean correct matches at the first eps}``, ordered quarter turns, 0, then by
    increasing offset, off-grid, all.
    """
    eps = [float(e) for e in eps]
    members: dict[str, list[dict]] = {}
    for p in pairs:
        members.setdefault(offset_group(p["angle"]), []).append(p)

    def order(key: str) -> float:
        return -2.0 if key == "quarter turns" else -1.0 if key == "0" else float(key)

    groups = {k: members[k] for k in sorted(members, key=order)}
    off = [p for p in pairs if offset_from_group(p["angle"]) >= OFF_GRID_MIN_DEG]
    if off:
        groups["off-grid"] = off
    if pairs:
        groups["all"] = list(pairs)
    e0 = eps[0] if eps else None
    return {
        k: {
            "angles": sorted({float(p["angle"]) for p in ps}),
            "pairs": len(ps),
            "mma": mean_matching_accuracy([p["mma"] for p in ps]),
            "matches": float(np.mean([p["matches"] for p in ps])),
            "correct": float(np.mean([p["mma"][e0] * p["matches"] for p in ps]))
            if e0 is not None
            else 0.0,
        }
        for k, ps in groups.items()
    }


def rotation_homography(
    size: tuple[int, int], angle_deg: float
) -> tuple[np.ndarray, tuple[int, int]]:
    """Homography of a rotation about the image centre onto a canvas holding all content.

    ``size`` is (width, height); returns (H 3x3 float64, (canvas width, canvas height)).
    """
    w, h = size
    c = ((w - 1) / 2.0, (h - 1) / 2.0)
    A = np.vstack([cv2.getRotationMatrix2D(c, float(angle_deg), 1.0), [0, 0, 1]])
    # the outer pixel edges (not centres) must stay inside the canvas
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    rc = corners @ A[:2, :2].T + A[:2, 2]
    span = rc.max(0) - rc.min(0)
    # round away float noise (e.g. 90 degrees: exactly h x w)
    W = int(np.ceil(np.round(span[0], 6)))
    Hh = int(np.ceil(np.round(span[1], 6)))
    shift = np.array([(W - 1) / 2.0 - c[0], (Hh - 1) / 2.0 - c[1]])
    A[:2, 2] += shift
    return A, (W, Hh)


def warp_on_background(
    image: np.ndarray, M: np.ndarray, size: tuple[int, int], background: float
) -> np.ndarray:
    """Warp ``image`` by the affine part of ``M`` onto a ``size`` (w, h) canvas; pixels the
    image does not cover get the gray level ``background`` (blended at the edge)."""
    h, w = image.shape[:2]
    warped = cv2.warpAffine(
        image.astype(np.float32),
        M[:2],
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    mask = cv2.warpAffine(
        np.ones((h, w), np.float32),
        M[:2],
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    out = warped * mask + background * (1.0 - mask)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def rotate_keep_scale(
    gray: np.ndarray, angle_deg: float, background: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate a uint8 image about its centre without cropping or rescaling content.

    Returns (rotated uint8 image on the grown canvas, exact 3x3 homography source->target).
    ``background``: gray level of the empty area (default: the image's mean).
    """
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    H, (W, Hh) = rotation_homography((w, h), angle_deg)
    bg = float(gray.mean()) if background is None else float(background)
    return warp_on_background(gray, H, (W, Hh), bg), H


def rotation_benchmark(
    images: Sequence[tuple[str, np.ndarray]],
    methods: Sequence,
    angles: Iterable[float] = DEFAULT_ANGLES,
    eps: Iterable[float] = DEFAULT_MMA_EPS,
    progress: Callable[[int], None] | None = None,
    results: dict | None = None,
) -> dict:
    """MMA of every method over every (image, angle) pair.

    ``methods``: objects with ``label``, ``extract(image) -> Features`` and
    ``match(f0, f1) -> (M, 2)`` (see :mod:`ride_vo.eval.methods`). ``progress(n)`` is
    called after each pair. Returns ``{label: {"mma": {eps: v}, "per_angle": {angle:
    {eps: v}}, "by_offset": {group: ...}, "mean_keypoints": .., "mean_matches": ..,
    "complete": .., "pairs": [...]}}``; ``by_offset`` pools the pairs by their angle's
    distance to the nearest multiple of 45 degrees (:func:`group_by_offset`).

    The methods run one after the other over all pairs (those sharing features together,
    :func:`ride_vo.eval.pose.feature_groups`); ``results``, when given, is filled in place
    as each method finishes, so a caller that catches KeyboardInterrupt (Ctrl-C, SIGTERM)
    keeps the finished methods; the ones it stopped have an entry over the pairs they
    completed, with ``"complete": False``.
    """
    angles = [float(a) for a in angles]
    eps = [float(e) for e in eps]
    from ride_vo.eval.pose import by_feature_group

    out = {} if results is None else results
    by_feature_group(
        methods,
        out,
        lambda ms, pairs_of: _rotation_pairs(images, ms, angles, eps, pairs_of, progress),
        # a stopped method's per-angle table covers the angles it reached (no ``angles``)
        lambda ps, complete: _rotation_result(ps, eps, complete, angles if complete else None),
    )
    return out


def _rotation_pairs(images, methods, angles, eps, pairs_of, progress) -> None:
    """Each (image, angle) pair's result for each of ``methods`` (one feature group) into
    ``pairs_of``."""
    from ride_vo.eval.pose import extractor_key

    for name, img in images:
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        src: dict[str, object] = {}
        for a in angles:
            tgt, H = rotate_keep_scale(gray, a)
            dst: dict[str, object] = {}  # features shared by methods of one extractor
            for m in methods:
                k = extractor_key(m)
                if k not in src:
                    src[k] = m.extract(gray)
                if k not in dst:
                    dst[k] = m.extract(tgt)
                f0, f1 = src[k], dst[k]
                idx = m.match(f0, f1)
                acc = matching_accuracy(f0.keypoints[idx[:, 0]], f1.keypoints[idx[:, 1]], H, eps)
                pairs_of[m.label].append(
                    {
                        "image": name,
                        "angle": a,
                        "keypoints": [len(f0), len(f1)],
                        "matches": int(len(idx)),
                        "mma": acc,
                    }
                )
                if progress:
                    progress(1)


def _rotation_result(
    pairs: list[dict], eps: list[float], complete: bool, angles: list[float] | None = None
) -> dict:
    """One method's entry of :func:`rotation_benchmark` (``angles``: the per-angle keys,
    default those of ``pairs``)."""
    if angles is None:
        angles = list(dict.fromkeys(p["angle"] for p in pairs))
    per_angle = {
        a: mean_matching_accuracy([p["mma"] for p in pairs if p["angle"] == a]) for a in angles
    }
    return {
        "mma": mean_matching_accuracy([p["mma"] for p in pairs]),
        "per_angle": per_angle,
        "by_offset": group_by_offset(pairs, eps),
        "mean_keypoints": float(np.mean([np.mean(p["keypoints"]) for p in pairs]))
        if pairs
        else 0.0,
        "mean_matches": float(np.mean([p["matches"] for p in pairs])) if pairs else 0.0,
        "complete": complete,
        "pairs": pairs,
    }
