"""Methods under evaluation: an extractor by name plus a matcher.

A method is written ``NAME[:MATCHER]`` (``sift:ratio``, ``ride-t:dual_softmax``, ``orb``),
the matcher defaulting to ``mnn``. Extractors come from :func:`ride_vo.features.load_extractor`;
matching from :func:`ride_vo.matching.match` when that module exists, else from the small
reference matchers here (MNN, Lowe's ratio test, dual-softmax), so that evaluation runs on
any checkout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ride_vo.errors import InputError
from ride_vo.features.base import Features

MATCHERS = ("mnn", "ratio", "dual_softmax")
RATIO = 0.8  # Lowe's ratio test threshold
DS_TEMPERATURE = 0.1  # the paper's dual-softmax temperature and threshold
DS_THRESHOLD = 0.9


@dataclass
class Method:
    """One evaluated combination: extractor ``name`` (options ``options``) and ``matcher``."""

    name: str
    matcher: str = "mnn"
    options: dict[str, Any] = field(default_factory=dict)
    _extractor: Any = field(default=None, repr=False)

    @property
    def label(self) -> str:
        return f"{self.name}:{self.matcher}"

    def extractor(self):
        if self._extractor is None:
            from ride_vo.features import load_extractor

            self._extractor = load_extractor(self.name, **self.options)
        return self._extractor

    def extract(self, image: np.ndarray) -> Features:
        return self.extractor()(image)

    def match(self, f0: Features, f1: Features) -> np.ndarray:
        """(M, 2) int indices into f0 / f1."""
        return match_features(f0, f1, self.matcher)


def parse_methods(specs: list[str], default_matcher: str = "mnn", **options: Any) -> list[Method]:
    """``["sift", "sift:ratio", "ride-t:dual_softmax"]`` -> methods (options for all)."""
    out = []
    for spec in specs:
        name, _, matcher = spec.partition(":")
        matcher = (matcher or default_matcher).strip().lower().replace("-", "_")
        if matcher not in MATCHERS:
            raise InputError(
                f"method {spec!r}: unknown matcher {matcher!r}; choose from {MATCHERS}"
            )
        out.append(Method(name.strip().lower(), matcher, dict(options)))
    return out


def expand_methods(
    features: list[str], matchers: list[str], sift_ratio: bool = False, **options: Any
) -> list[Method]:
    """Every extractor with every matcher (dual-softmax skipped for binary descriptors),
    plus ``sift:ratio`` when ``sift_ratio``. Explicit ``name:matcher`` specs pass as given."""
    specs: list[str] = []
    for f in features:
        if ":" in f:
            specs.append(f)
            continue
        for m in matchers:
            if m.replace("-", "_") == "dual_softmax" and f.lower() in ("orb", "akaze"):
                continue  # binary descriptors: dual-softmax on cosine is meaningless
            specs.append(f"{f}:{m}")
        if sift_ratio and f.lower() == "sift":
            specs.append("sift:ratio")
    seen, uniq = set(), []
    for s in specs:
        if s not in seen:
            seen.add(s)
            uniq.append(s)
    return parse_methods(uniq, **options)


# ---- matching ---------------------------------------------------------------------------


def match_features(f0: Features, f1: Features, matcher: str = "mnn") -> np.ndarray:
    """Match two feature sets -> (M, 2) int64 index pairs (i into f0, j into f1)."""
    if len(f0) == 0 or len(f1) == 0:
        return np.zeros((0, 2), np.int64)
    try:
        from ride_vo.matching import match as _match  # the project's matcher, when built
    except ImportError:
        _match = None
    if _match is not None:
        m = _match(f0, f1, method=matcher)
        idx = getattr(m, "indices", m)
        if isinstance(idx, tuple):
            idx = np.stack(idx, axis=1)
        return np.asarray(idx, np.int64).reshape(-1, 2)
    return reference_match(f0.descriptors, f1.descriptors, matcher)


def reference_match(d0: np.ndarray, d1: np.ndarray, matcher: str = "mnn") -> np.ndarray:
    """Reference matchers on descriptor arrays (OpenCV brute force where it is faster).

    mnn: mutual nearest neighbours (cosine for float, Hamming for binary); ratio: nearest
    neighbour with distance < RATIO x second nearest (L2 on unit vectors); dual_softmax:
    P = softmax_rows(S/T) * softmax_cols(S/T) on cosine similarity S, mutual, P > 0.9.
    """
    import cv2

    binary = d0.dtype == np.uint8
    norm = cv2.NORM_HAMMING if binary else cv2.NORM_L2
    a = np.ascontiguousarray(d0 if binary else d0.astype(np.float32))
    b = np.ascontiguousarray(d1 if binary else d1.astype(np.float32))
    if matcher == "mnn":
        ms = cv2.BFMatcher(norm, crossCheck=True).match(a, b)
        return np.array([[m.queryIdx, m.trainIdx] for m in ms], np.int64).reshape(-1, 2)
    if matcher == "ratio":
        if len(b) < 2:
            return np.zeros((0, 2), np.int64)
        knn = cv2.BFMatcher(norm).knnMatch(a, b, k=2)
        out = [[p[0].queryIdx, p[0].trainIdx] for p in knn if len(p) == 2]
        keep = [p[0].distance < RATIO * p[1].distance for p in knn if len(p) == 2]
        return np.array(out, np.int64).reshape(-1, 2)[np.array(keep, bool)]
    if matcher == "dual_softmax":
        if binary:
            raise InputError("dual_softmax needs float descriptors (not ORB/AKAZE)")
        S = (a @ b.T) / DS_TEMPERATURE
        r = np.exp(S - S.max(1, keepdims=True))
        r /= r.sum(1, keepdims=True)
        c = np.exp(S - S.max(0, keepdims=True))
        c /= c.sum(0, keepdims=True)
        P = r * c
        del S, r, c
        i = np.arange(len(a))
        j = P.argmax(1)
        mutual = P.argmax(0)[j] == i
        keep = mutual & (P[i, j] > DS_THRESHOLD)
        return np.stack([i[keep], j[keep]], 1).astype(np.int64)
    raise InputError(f"unknown matcher {matcher!r}; choose from {MATCHERS}")
