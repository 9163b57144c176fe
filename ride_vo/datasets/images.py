"""Image-file helpers shared by the readers: listing in natural order and checked reading.

``read_image`` returns ``(image, None)`` or ``(None, reason)``, never raises: a missing,
empty, undecodable or truncated file gives a reason. Truncation is checked explicitly
(OpenCV decodes a cut JPEG into a grey-padded image with only a libjpeg warning): a JPEG
must end with the EOI marker ``FF D9``, a PNG must contain its ``IEND`` chunk.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")

_num = re.compile(r"(\d+)")


def natural_key(name: str) -> list:
    """Sort key: ``frame_2`` before ``frame_10``."""
    return [int(t) if t.isdigit() else t.lower() for t in _num.split(name)]


def list_images(folder: str | Path) -> list[Path]:
    """Image files directly inside ``folder`` in natural order (hidden files ignored)."""
    folder = Path(folder)
    files = [
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


def frame_number(path: str | Path) -> int | None:
    """The last integer in a file's stem (``frame_00017.jpg`` -> 17), or None."""
    nums = _num.findall(Path(path).stem)
    return int(nums[-1]) if nums else None


def _truncated(data: bytes, suffix: str) -> bool:
    if data[:2] == b"\xff\xd8":  # JPEG, whatever the suffix
        return not data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9")
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" not in data[-64:]
    return False


def read_image(
    path: str | Path, flags: int = cv2.IMREAD_COLOR
) -> tuple[np.ndarray | None, str | None]:
    """Read an image -> ``(array, None)`` or ``(None, reason)`` (reason names the file)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, f"{path}: cannot read ({exc.strerror or exc})"
    if not data:
        return None, f"{path}: empty file"
    if _truncated(data, path.suffix.lower()):
        return None, f"{path}: truncated image file"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        return None, f"{path}: not a decodable image"
    return img, None


def image_size_of(img: np.ndarray) -> tuple[int, int]:
    """(width, height) of an array image."""
    return int(img.shape[1]), int(img.shape[0])
