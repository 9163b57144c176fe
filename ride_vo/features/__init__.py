"""Feature extractors by name: RIDE (learned, onnxruntime) and classical baselines.

>>> from ride_vo.features import load_extractor
>>> ex = load_extractor("orb", max_keypoints=2000)
>>> f = ex(image)            # uint8 gray (H, W), BGR (H, W, 3) or BGRA  ->  Features

Every extractor checks its image the same way (:func:`ride_vo.features.base.to_gray_uint8`):
any other dtype (float, uint16, bool) or shape is an InputError, not a guess at its range;
an empty image, or for the learned ones a uniform image, gives no features.

Every extractor returns :class:`ride_vo.features.base.Features`: keypoints (N, 2) (x, y)
in the given image's pixels, scores (N,), descriptors (N, D) float32 L2-normalised or uint8
binary, orientations (N,) in degrees (NaN where the method has none), image_size (w, h).

Names: ``ride``, ``ride-l``, ``ride-t``, ``ride-n``, ``ride-p``, ``silk``, ``silk-t`` (learned; need ``<name>.onnx``
and its JSON sidecar in :func:`model_dir`, written by ``ride-vo train`` + ``ride-vo export``;
``ride-t``, ``ride-p`` and ``silk-t`` ship inside the package, in :func:`packaged_model_dir`) and
``sift``, ``orb``, ``akaze`` (OpenCV). Common options: ``max_keypoints`` (default 10000), ``input_size`` (resize the
longest side to this many px before extraction; keypoints are still returned in the
given image's pixels), ``nms_radius``, ``subpixel`` (learned), ``border_margin``, ``score_threshold``, ``threads``
(None: the library's default, else >= 1; 0 is refused by all, as it means "default" to
onnxruntime but "no threading" to OpenCV). An option of the wrong type is an InputError
naming it.
Learned extractors also take ``model_path`` and ``providers`` (onnxruntime: a list of
provider names, or one name); classical ones
pass other keyword options to the OpenCV create function (e.g. ``fastThreshold`` for ORB)
and SIFT takes ``rootsift``.

Orientation conventions differ by method and are documented by each extractor: OpenCV's
angle (classical) is measured from +x towards +y (clockwise as displayed).

This package imports without torch (onnxruntime and OpenCV only).
"""

from __future__ import annotations

import importlib.resources
import inspect
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ride_vo.errors import InputError, NotAvailableError
from ride_vo.features.base import Features

LEARNED: tuple[str, ...] = ("ride", "ride-l", "ride-t", "ride-n", "ride-p", "silk", "silk-t")
CLASSICAL_NAMES: tuple[str, ...] = ("sift", "orb", "akaze")
NAMES: tuple[str, ...] = LEARNED + CLASSICAL_NAMES

__all__ = [
    "CLASSICAL_NAMES",
    "LEARNED",
    "NAMES",
    "Extractor",
    "ExtractorInfo",
    "Features",
    "available_extractors",
    "default_model_path",
    "load_extractor",
    "model_dir",
    "packaged_model_dir",
]


class Extractor(Protocol):
    """Anything that maps a uint8 gray or BGR image to :class:`Features`."""

    def __call__(self, image: np.ndarray) -> Features: ...


@dataclass(frozen=True)
class ExtractorInfo:
    name: str
    kind: str  # "learned" or "classical"
    available: bool
    detail: str  # the model file, or why the extractor is not usable now


def packaged_model_dir() -> Path:
    """Folder of the shipped ONNX models and their JSON sidecars: ``ride_vo/models/``.

    Found with :mod:`importlib.resources`, so it is ``<repository>/ride_vo/models`` in a
    source checkout (and an editable install) and ``site-packages/ride_vo/models`` in an
    installed wheel (the files are package data). ``tools/ship.sh`` writes newly
    shipped models here; ``model/`` at the top of the repository keeps the model card,
    the torch checkpoints and the training logs, which the wheel does not carry.
    """
    return Path(str(importlib.resources.files("ride_vo").joinpath("models")))


def model_dir() -> Path:
    """Folder the learned extractors load from: ``$RIDE_VO_MODEL_DIR`` when set, else
    :func:`packaged_model_dir`."""
    env = os.environ.get("RIDE_VO_MODEL_DIR")
    return Path(env) if env else packaged_model_dir()


def default_model_path(name: str) -> Path:
    """``<name>.onnx`` in :func:`model_dir`."""
    return model_dir() / f"{name}.onnx"


def _missing_model_message(name: str, path: Path) -> str:
    return (
        f"{name}: model file {path} is missing; train and export it with "
        f"`ride-vo train` then `ride-vo export` (writes {path.name} there), "
        "set RIDE_VO_MODEL_DIR to a folder that has it, or (from Python) pass model_path="
    )


def _ride_extractor_class() -> Callable[..., Extractor]:
    try:
        from ride_vo.features.ride import RideExtractor
    except ImportError as e:  # ride.py or onnxruntime absent
        raise NotAvailableError(f"learned extractors are not available: {e}") from None
    return RideExtractor


def load_extractor(name: str, **options: Any) -> Extractor:
    """An extractor ``image -> Features`` by name (see the module docstring for options).

    Raises InputError for an unknown name or option or a model path that is a folder,
    NotAvailableError when a learned model file (``<name>.onnx`` in :func:`model_dir`, or
    ``model_path=``) is missing.
    """
    if not isinstance(name, str):
        raise InputError(
            f"extractor name: expected a string, got {name!r}; choose from {', '.join(NAMES)}"
        )
    key = name.strip().lower()
    if key in CLASSICAL_NAMES:
        from ride_vo.features.classical import CLASSICAL

        if "model_path" in options or "providers" in options:
            raise InputError(f"{key}: model_path/providers apply to learned extractors only")
        return CLASSICAL[key](**options)
    if key in LEARNED:
        model_path = options.pop("model_path", None)
        path = Path(model_path) if model_path is not None else default_model_path(key)
        if path.is_dir():
            raise InputError(f"{key}: model file {path} is a folder; expected the .onnx file")
        if not path.is_file():
            raise NotAvailableError(_missing_model_message(key, path))
        cls = _ride_extractor_class()
        try:
            inspect.signature(cls).bind(path, **options)
        except TypeError as e:  # unknown keyword option
            raise InputError(f"{key}: bad option: {e}") from None
        return cls(path, **options)
    raise InputError(f"unknown extractor {name!r}; choose from {', '.join(NAMES)}")


def available_extractors() -> list[ExtractorInfo]:
    """Every name with whether it can be loaded now (model file present, OpenCV support)."""
    out: list[ExtractorInfo] = []
    for name in LEARNED:
        path = default_model_path(name)
        if not path.is_file():
            out.append(ExtractorInfo(name, "learned", False, f"missing {path}"))
            continue
        try:
            _ride_extractor_class()
        except NotAvailableError as e:
            out.append(ExtractorInfo(name, "learned", False, str(e)))
            continue
        out.append(ExtractorInfo(name, "learned", True, str(path)))
    from ride_vo.features.classical import akaze_factory

    for name in CLASSICAL_NAMES:
        ok, detail = True, "OpenCV"
        if name == "akaze":
            try:
                akaze_factory()
            except NotAvailableError as e:
                ok, detail = False, str(e)
        out.append(ExtractorInfo(name, "classical", ok, detail))
    return out
