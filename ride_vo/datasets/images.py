"""Image-file helpers shared by the readers: listing in natural order and checked reading.

``read_image`` returns ``(image, None)`` or ``(None, reason)``, never raises: a missing,
empty, undecodable or truncated file gives a reason. Truncation is checked explicitly
(OpenCV decodes a cut JPEG into a grey-padded image with only a libjpeg warning): a JPEG
must end with the EOI marker ``FF D9``, a PNG must contain its ``IEND`` chunk.

``read_image`` is ``read_image_bytes`` (the file's checks that need no decode) then
``decode_image``. A reader that may not need an image (the right image of a frame that
does not become a keyframe) checks it with ``read_image_bytes`` and ``header_size`` (the
size from the JPEG SOF / PNG IHDR header) and keeps a :class:`PendingImage`, which decodes
on demand with the same checks and messages as an eager read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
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


def read_image_bytes(path: str | Path) -> tuple[bytes | None, str | None]:
    """A file's bytes -> ``(data, None)``, or ``(None, reason)`` for a file that cannot be
    read, is empty or is truncated (the checks of :func:`read_image` that need no decode)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, f"{path}: cannot read ({exc.strerror or exc})"
    if not data:
        return None, f"{path}: empty file"
    if _truncated(data, path.suffix.lower()):
        return None, f"{path}: truncated image file"
    return data, None


def decode_image(
    data: bytes, path: str | Path, flags: int = cv2.IMREAD_COLOR
) -> tuple[np.ndarray | None, str | None]:
    """Decode a file's bytes -> ``(array, None)`` or ``(None, reason)`` (reason names the file)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        return None, f"{Path(path)}: not a decodable image"
    return img, None


def read_image(
    path: str | Path, flags: int = cv2.IMREAD_COLOR
) -> tuple[np.ndarray | None, str | None]:
    """Read an image -> ``(array, None)`` or ``(None, reason)`` (reason names the file)."""
    data, why = read_image_bytes(path)
    if data is None:
        return None, why
    return decode_image(data, path, flags)


# JPEG start-of-frame markers (C0-CF but DHT C4, JPG C8, DAC CC), which hold the size
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD8:  # markers without a length
            i += 2
            continue
        if m in (0xD9, 0xDA):  # end of image / start of scan before any SOF
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if m == 0xE1 and data[i + 4 : i + 10] == b"Exif\x00\x00":
            return None  # an EXIF orientation may rotate the decoded image: decode to know
        if m in _SOF:
            if length < 7 or i + 9 > n:
                return None
            h = int.from_bytes(data[i + 5 : i + 7], "big")
            w = int.from_bytes(data[i + 7 : i + 9], "big")
            return (w, h) if w > 0 and h > 0 else None
        i += 2 + length
    return None


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF or a PNG's IHDR header without decoding; None
    for another format, a header that does not parse, or a JPEG with EXIF (its orientation
    may rotate the decoded image)."""
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return (w, h) if w > 0 and h > 0 else None
    return None


def size_problem(path: str | Path, got: tuple[int, int], expected: tuple[int, int]) -> str | None:
    """The reason an image of size ``got`` (w, h) does not fit ``expected``, else None."""
    if tuple(got) == tuple(expected):
        return None
    return f"{path}: image is {got[0]}x{got[1]}, calibration {expected[0]}x{expected[1]}"


@dataclass(frozen=True)
class PendingImage:
    """An image file read and checked (readable, not empty, not truncated, header size =
    ``size``) but not decoded yet. ``decode()`` -> ``(array, None)`` or ``(None, reason)``
    with :func:`read_image`'s messages and the size check of :func:`size_problem`."""

    path: Path
    data: bytes = field(repr=False)
    size: tuple[int, int]  # the (width, height) the decoded image must have
    flags: int = cv2.IMREAD_COLOR

    def decode(self) -> tuple[np.ndarray | None, str | None]:
        img, why = decode_image(self.data, self.path, self.flags)
        if img is None:
            return None, why
        problem = size_problem(self.path, image_size_of(img), self.size)
        return (None, problem) if problem else (img, None)


def read_or_defer(
    path: str | Path, size: tuple[int, int], flags: int = cv2.IMREAD_COLOR
) -> tuple[np.ndarray | None, PendingImage | None, str | None]:
    """An image checked up to its header -> ``(None, pending, None)`` when the header gives
    ``size``; else decoded now (``(image, None, None)`` or ``(None, None, reason)``), so a
    file of another size or format meets every check of :func:`read_image`, with its
    message. A file that cannot be read, is empty or truncated is ``(None, None, reason)``."""
    path = Path(path)
    data, why = read_image_bytes(path)
    if data is None:
        return None, None, why
    if header_size(data) == tuple(size):
        return None, PendingImage(path, data, (int(size[0]), int(size[1])), flags), None
    img, why = decode_image(data, path, flags)
    return img, None, why


def image_size_of(img: np.ndarray) -> tuple[int, int]:
    """(width, height) of an array image."""
    return int(img.shape[1]), int(img.shape[0])
