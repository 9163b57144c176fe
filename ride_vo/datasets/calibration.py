"""Reading and writing stereo-endoscope calibration files -> :class:`StereoCalibration`.

Formats read by :func:`read_calibration` (chosen by the file suffix):

* ``.yaml`` / ``.yml`` / ``.xml``: OpenCV FileStorage with SCARED's keys ``M1`` ``D1``
  (left K 3x3, distortion 1xN), ``M2`` ``D2`` (right), ``R`` (3x3, or a 3-vector Rodrigues
  rotation) and ``T`` (3 values, mm). ``x_right = R @ x_left + T`` (``cv2.stereoCalibrate``).
  Optional image size: ``image_width`` + ``image_height`` (ints) or ``image_size`` /
  ``imageSize`` (``[width, height]``). A file with only ``M1`` ``D1`` is monocular.
* ``.json``, any of three layouts:

  - the project's layout (as ``scared_d9_640/calibration.json``):
    ``{"image_size": [w, h], "unit": "mm", "left": {"K", "distortion"},
    "right": {"K", "distortion"}, "stereo": {"R", "T"}}`` (``right``/``stereo`` optional);
  - a SCARED ``frame_data`` file or its ``camera-calibration`` object:
    ``{"KL", "KR", "DL", "DR", "R", "T"}`` (see :func:`calibration_from_frame_data`);
  - the FileStorage keys as JSON: ``{"M1", "D1", "M2", "D2", "R", "T"}``.

``unit``, when given, must be ``"mm"`` (or ``"m"``, converted to mm).

Image size: taken from the file when it has one, else from the caller's ``image_size``
(the readers pass the size of the first images). :func:`check_image_size` raises
``InputError`` when a calibration's size disagrees with the images; when the file gives
no size it still rejects a calibration whose principal point lies outside the central
half of the image (the typical sign of a calibration made at another resolution, e.g. a
1280x1024 calibration on 640x512 images).

:func:`write_calibration_yaml` writes the FileStorage layout above (plus
``image_width``/``image_height``), readable by ``cv2.FileStorage`` and by this module.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride_vo.datasets.base import StereoCalibration
from ride_vo.errors import InputError

CALIBRATION_NAMES = (
    "endoscope_calibration.yaml",
    "endoscope_calibration.yml",
    "calibration.yaml",
    "calibration.yml",
    "calibration.json",
    "endoscope_calibration.json",
)


def find_calibration(folder: str | Path) -> Path | None:
    """The first of :data:`CALIBRATION_NAMES` present in ``folder`` (None if none)."""
    folder = Path(folder)
    for name in CALIBRATION_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


# ---- validation helpers ------------------------------------------------------------------


def _as_K(value: Any, path: Path, key: str) -> np.ndarray:
    try:
        K = np.asarray(value, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError):
        raise InputError(f"calibration {path}: {key!r} is not a 3x3 matrix") from None
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"calibration {path}: {key!r} has a non-positive or non-finite focal")
    return K


def _as_D(value: Any, path: Path, key: str) -> np.ndarray:
    if value is None:
        return np.zeros(5)
    try:
        D = np.asarray(value, dtype=np.float64).ravel()
    except (ValueError, TypeError):
        raise InputError(f"calibration {path}: {key!r} is not a list of numbers") from None
    if D.size not in (0, 4, 5, 8, 12, 14):
        raise InputError(
            f"calibration {path}: {key!r} has {D.size} coefficients (want 4/5/8/12/14)"
        )
    if not np.all(np.isfinite(D)):
        raise InputError(f"calibration {path}: {key!r} has a NaN or infinite coefficient")
    return D if D.size else np.zeros(5)


def _as_R(value: Any, path: Path) -> np.ndarray:
    try:
        R = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise InputError(f"calibration {path}: 'R' is not numeric") from None
    if R.size == 3:
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    elif R.size == 9:
        R = R.reshape(3, 3)
    else:
        raise InputError(f"calibration {path}: 'R' has {R.size} values (want 3x3 or 3)")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputError(f"calibration {path}: 'R' is not a rotation matrix")
    return R


def _as_T(value: Any, path: Path, scale: float) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64).ravel() * scale
    except (ValueError, TypeError):
        raise InputError(f"calibration {path}: 'T' is not numeric") from None
    if T.size != 3:
        raise InputError(f"calibration {path}: 'T' needs 3 values, found {T.size}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"calibration {path}: 'T' has a NaN or infinite value")
    if np.linalg.norm(T) <= 0:
        raise InputError(f"calibration {path}: 'T' is zero (no stereo baseline)")
    return T


def _as_size(value: Any, path: Path) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        w, h = (int(round(float(v))) for v in np.asarray(value).ravel())
    except (ValueError, TypeError):
        raise InputError(
            f"calibration {path}: image size {value!r} is not [width, height]"
        ) from None
    if w <= 0 or h <= 0:
        raise InputError(f"calibration {path}: image size {w}x{h} is not positive")
    return (w, h)


def _build(
    path: Path,
    K1: Any,
    D1: Any,
    K2: Any = None,
    D2: Any = None,
    R: Any = None,
    T: Any = None,
    size: tuple[int, int] | None = None,
    image_size: tuple[int, int] | None = None,
    t_scale: float = 1.0,
) -> StereoCalibration:
    if K1 is None:
        raise InputError(f"calibration {path}: missing the left camera matrix (M1 / KL / left.K)")
    stereo_parts = [K2 is not None, R is not None, T is not None]
    if any(stereo_parts) and not all(stereo_parts):
        missing = [n for n, ok in zip(("M2/KR", "R", "T"), stereo_parts) if not ok]
        raise InputError(f"calibration {path}: stereo calibration lacks {', '.join(missing)}")
    final_size = size or (tuple(image_size) if image_size is not None else None)
    calib = StereoCalibration(
        K_left=_as_K(K1, path, "left K"),
        D_left=_as_D(D1, path, "left distortion"),
        image_size=final_size if final_size is not None else (0, 0),
    )
    if all(stereo_parts):
        calib.K_right = _as_K(K2, path, "right K")
        calib.D_right = _as_D(D2, path, "right distortion")
        calib.R = _as_R(R, path)
        calib.T = _as_T(T, path, t_scale)
    return calib


# ---- readers -------------------------------------------------------------------------------


def read_calibration(
    path: str | Path, image_size: tuple[int, int] | None = None
) -> StereoCalibration:
    """Read a calibration file (YAML/XML FileStorage or JSON, see the module docstring).

    ``image_size`` (width, height) is used when the file has none; if neither gives one
    the result has ``image_size == (0, 0)``. Raises ``InputError`` naming the file on a
    missing file, a parse error or a missing/malformed key.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration {path}: file not found")
    if path.stat().st_size == 0:
        raise InputError(f"calibration {path}: empty file")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _read_json(path, image_size)
    if suffix in (".yaml", ".yml", ".xml"):
        return _read_filestorage(path, image_size)
    raise InputError(
        f"calibration {path}: unknown calibration format (want .yaml, .yml, .xml or .json)"
    )


def _fs_value(fs: cv2.FileStorage, key: str) -> Any:
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if node.isInt() or node.isReal():
        return node.real()
    if node.isSeq():
        return [node.at(i).real() for i in range(node.size())]
    if node.isString():
        return node.string()
    mat = node.mat()
    return None if mat is None else np.asarray(mat)


def _cv_error_text(exc: BaseException) -> str:
    """The useful part of an OpenCV parse error: ``line N: what`` (file name dropped)."""
    err = exc if isinstance(exc, cv2.error) else (exc.__cause__ or exc.__context__ or exc)
    text = " ".join(str(err).split())
    m = re.search(r"\((\d+)\):\s*(.*?)'?$", text)
    if m:
        return f"line {m.group(1)}: {m.group(2).rstrip(chr(39))}"
    m = re.search(r"error: \(-?\d+:([^)]*)\)", text)
    return m.group(1).strip() if m else "parse error"


def _fs_entry(fs: cv2.FileStorage, key: str, path: Path) -> Any:
    """:func:`_fs_value`, with a malformed entry (an ``!!opencv-matrix`` whose ``data`` does
    not fill its ``rows`` x ``cols``, text where numbers belong) named in the error."""
    try:
        return _fs_value(fs, key)
    except cv2.error:
        raise InputError(
            f"calibration {path}: {key!r} is malformed (an opencv-matrix needs rows x cols "
            "numbers in its data)"
        ) from None


def _read_filestorage(path: Path, image_size: tuple[int, int] | None) -> StereoCalibration:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        msg = _cv_error_text(exc)
        raise InputError(
            f"calibration {path}: cannot parse as OpenCV FileStorage ({msg})"
        ) from None
    try:
        if not fs.isOpened():
            raise InputError(f"calibration {path}: cannot open as OpenCV FileStorage")
        vals = {k: _fs_entry(fs, k, path) for k in ("M1", "D1", "M2", "D2", "R", "T")}
        w, h = _fs_entry(fs, "image_width", path), _fs_entry(fs, "image_height", path)
        size_val = [w, h] if w is not None and h is not None else None
        if size_val is None:
            size_val = _fs_entry(fs, "image_size", path)
        if size_val is None:
            size_val = _fs_entry(fs, "imageSize", path)
    finally:
        fs.release()
    if vals["M1"] is None:
        raise InputError(f"calibration {path}: missing key 'M1' (left camera matrix)")
    return _build(
        path,
        vals["M1"],
        vals["D1"],
        vals["M2"],
        vals["D2"],
        vals["R"],
        vals["T"],
        size=_as_size(size_val, path),
        image_size=image_size,
    )


def _read_json(path: Path, image_size: tuple[int, int] | None) -> StereoCalibration:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"calibration {path}: not valid JSON ({exc})") from None
    return calibration_from_dict(data, path, image_size)


def calibration_from_dict(
    data: Any, path: str | Path = "<dict>", image_size: tuple[int, int] | None = None
) -> StereoCalibration:
    """A calibration from a parsed JSON object in any layout of the module docstring."""
    path = Path(str(path))
    if not isinstance(data, dict):
        raise InputError(f"calibration {path}: expected a JSON object at the top level")
    if "camera-calibration" in data:
        return calibration_from_frame_data(data["camera-calibration"], path, image_size)
    if "KL" in data:
        return calibration_from_frame_data(data, path, image_size)
    size = _as_size(data.get("image_size"), path)
    unit = data.get("unit", "mm")
    if unit not in ("mm", "m"):
        raise InputError(f"calibration {path}: unit {unit!r} is not 'mm' or 'm'")
    t_scale = 1000.0 if unit == "m" else 1.0
    if "left" in data:
        left, right, stereo = data["left"], data.get("right"), data.get("stereo") or {}
        if not isinstance(left, dict) or "K" not in left:
            raise InputError(f"calibration {path}: 'left' needs a 'K' entry")
        if not isinstance(stereo, dict):
            raise InputError(f"calibration {path}: 'stereo' must be a mapping with 'R' and 'T'")
        return _build(
            path,
            left["K"],
            left.get("distortion"),
            right.get("K") if isinstance(right, dict) else None,
            right.get("distortion") if isinstance(right, dict) else None,
            stereo.get("R"),
            stereo.get("T"),
            size=size,
            image_size=image_size,
            t_scale=t_scale,
        )
    if "M1" in data:
        return _build(
            path,
            data["M1"],
            data.get("D1"),
            data.get("M2"),
            data.get("D2"),
            data.get("R"),
            data.get("T"),
            size=size,
            image_size=image_size,
            t_scale=t_scale,
        )
    raise InputError(
        f"calibration {path}: no known calibration keys (want 'left'/'right'/'stereo', "
        "'M1'..'T' or SCARED 'camera-calibration')"
    )


def calibration_from_frame_data(
    cc: Any, path: str | Path = "<frame_data>", image_size: tuple[int, int] | None = None
) -> StereoCalibration:
    """SCARED ``camera-calibration`` {KL, KR, DL, DR, R, T} -> :class:`StereoCalibration`.

    ``KL``/``KR`` 3x3, ``DL``/``DR`` as ``[[k1, k2, p1, p2, k3]]``, ``R`` 3x3, ``T`` as
    ``[[tx], [ty], [tz]]`` in mm (left -> right camera, as ``cv2.stereoCalibrate``).
    The file has no image size: ``image_size`` is used, else (0, 0).
    """
    path = Path(str(path))
    if not isinstance(cc, dict):
        raise InputError(f"calibration {path}: 'camera-calibration' is not an object")
    missing = [k for k in ("KL", "KR", "DL", "DR", "R", "T") if k not in cc]
    if missing:
        raise InputError(f"calibration {path}: 'camera-calibration' lacks {', '.join(missing)}")
    return _build(
        path, cc["KL"], cc["DL"], cc["KR"], cc["DR"], cc["R"], cc["T"], image_size=image_size
    )


# ---- checks ----------------------------------------------------------------------------------


def check_image_size(
    calib: StereoCalibration,
    image_size: tuple[int, int],
    source: str | Path,
    calib_path: str | Path | None = None,
) -> StereoCalibration:
    """Fill a missing calibration size from the images, or raise ``InputError`` on a mismatch.

    ``image_size`` is the (width, height) of the images in ``source``. A calibration
    without a size is still rejected when its left principal point lies outside the
    central half of the image (a calibration made at another resolution).
    """
    w, h = int(image_size[0]), int(image_size[1])
    where = f"calibration {calib_path}" if calib_path else "calibration"
    if tuple(calib.image_size) == (0, 0):
        cx, cy = calib.K_left[0, 2], calib.K_left[1, 2]
        if not (0.25 * w <= cx <= 0.75 * w and 0.25 * h <= cy <= 0.75 * h):
            raise InputError(
                f"{where}: principal point ({cx:.1f}, {cy:.1f}) does not fit the {w}x{h} "
                f"images in {source} (calibration made for another image size?)"
            )
        calib.image_size = (w, h)
    elif tuple(calib.image_size) != (w, h):
        cw, ch = calib.image_size
        raise InputError(
            f"{where}: image size {cw}x{ch} does not match the {w}x{h} images in {source}"
        )
    return calib


# ---- writer ----------------------------------------------------------------------------------


def write_calibration_yaml(path: str | Path, calib: StereoCalibration) -> None:
    """Write ``calib`` as SCARED-style OpenCV FileStorage YAML.

    Keys: ``M1`` ``D1`` (``M2`` ``D2`` ``R`` ``T`` when stereo; ``T`` 1x3 in mm,
    ``D`` 1xN), and ``image_width`` / ``image_height`` when the size is known.
    Float64 values, so a read back is exact to the printed precision (~1e-15).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise InputError(f"calibration {path}: cannot open for writing")
    try:
        if tuple(calib.image_size) != (0, 0):
            fs.write("image_width", int(calib.image_size[0]))
            fs.write("image_height", int(calib.image_size[1]))
        fs.write("M1", np.asarray(calib.K_left, np.float64).reshape(3, 3))
        fs.write("D1", np.asarray(calib.D_left, np.float64).reshape(1, -1))
        if calib.is_stereo:
            fs.write("M2", np.asarray(calib.K_right, np.float64).reshape(3, 3))
            D2 = calib.D_right if calib.D_right is not None else np.zeros(5)
            fs.write("D2", np.asarray(D2, np.float64).reshape(1, -1))
            fs.write("R", np.asarray(calib.R, np.float64).reshape(3, 3))
            fs.write("T", np.asarray(calib.T, np.float64).reshape(1, 3))
    finally:
        fs.release()
