"""Training image sources: folders of images and videos, with border masking and resizing.

A *source* is one ``--data`` argument: ``PATH[:FIRST-LAST]``. PATH is an image file, a
folder (searched recursively for images) or a video file (frames sampled every
``video_step``). The optional frame range is inclusive and 1-based: for folders it applies
to the number in each file name (``frame_00042.jpg`` -> 42; files without a number use
their 1-based position in sorted order), for videos to the 1-based frame index.

Every image is converted to grayscale, cropped to a box (given, or detected automatically
around the bright, non-black area, e.g. inside the circular endoscope mask), and resized so
that its longest side is ``max_side`` pixels (the paper: 480; images are never enlarged).
Frames kept in memory are uint8 grayscale arrays.

The evaluation frames 101-191 of ``scared_d9_640`` are refused (``check_not_evaluation``):
training on them would leak the test set.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ride_vo.errors import InputError

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v"}

# (folder name, first evaluation frame): frames from that number on are evaluation data.
EVALUATION_FRAMES: dict[str, int] = {"scared_d9_640": 101}


@dataclass
class SourceSpec:
    """One ``--data`` argument, parsed."""

    path: Path
    first: int | None = None  # inclusive, 1-based
    last: int | None = None  # inclusive, 1-based

    def in_range(self, number: int) -> bool:
        return (self.first is None or number >= self.first) and (
            self.last is None or number <= self.last
        )


def parse_source(spec: str) -> SourceSpec:
    """``PATH[:FIRST-LAST]`` -> SourceSpec; the range is inclusive and 1-based."""
    m = re.fullmatch(r"(.+?):(\d*)-(\d*)", spec)
    if m and not Path(spec).exists():
        first = int(m.group(2)) if m.group(2) else None
        last = int(m.group(3)) if m.group(3) else None
        if first is not None and last is not None and last < first:
            raise InputError(f"data {spec}: frame range {first}-{last} is empty")
        return SourceSpec(Path(m.group(1)), first, last)
    return SourceSpec(Path(spec))


def frame_number(path: Path) -> int | None:
    """The last run of digits in a file's stem (``frame_00042`` -> 42), or None."""
    nums = re.findall(r"\d+", path.stem)
    return int(nums[-1]) if nums else None


def check_not_evaluation(path: Path, number: int) -> None:
    """Raise InputError if ``path`` (frame ``number``) belongs to evaluation data."""
    parts = {p.lower() for p in Path(path).resolve().parts}
    for name, first_eval in EVALUATION_FRAMES.items():
        if name.lower() in parts and number >= first_eval:
            raise InputError(
                f"data {path}: frame {number} of {name} is evaluation data (frames "
                f">= {first_eval}); restrict the source with PATH:1-{first_eval - 1}"
            )


# ---- masking and resizing ---------------------------------------------------------------


def detect_valid_box(
    gray: np.ndarray, dark_threshold: int = 20, max_invalid: float = 0.005
) -> tuple[int, int, int, int]:
    """Axis-aligned box (x0, y0, x1, y1), exclusive end, inside the non-black image area.

    ``gray`` is a uint8 image (use the per-pixel maximum of several frames of a video so
    dark tissue does not count as border). Pixels darker than ``dark_threshold`` that are
    connected to the image edge are border (black frame, circular scope mask). The box
    starts as the bounding box of the valid area and its worst edge moves inward until at
    most ``max_invalid`` of its pixels are border.
    """
    h, w = gray.shape
    dark = (cv2.GaussianBlur(gray, (5, 5), 0) < dark_threshold).astype(np.uint8)
    # border = dark components touching the image edge
    n, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    edge = edge[edge != 0]  # label 0 = the non-dark pixels
    invalid = np.isin(labels, edge)
    if invalid.all():
        return 0, 0, w, h
    ys, xs = np.nonzero(~invalid)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    ii = np.pad(invalid.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))

    def count(a0: int, b0: int, a1: int, b1: int) -> int:  # x0, y0, x1, y1
        return int(ii[b1, a1] - ii[b0, a1] - ii[b1, a0] + ii[b0, a0])

    while x1 - x0 > 8 and y1 - y0 > 8:
        area = (x1 - x0) * (y1 - y0)
        if count(x0, y0, x1, y1) <= max_invalid * area:
            break
        step = max(1, min(x1 - x0, y1 - y0) // 200)
        edges = {
            "l": count(x0, y0, x0 + step, y1) / (step * (y1 - y0)),
            "r": count(x1 - step, y0, x1, y1) / (step * (y1 - y0)),
            "t": count(x0, y0, x1, y0 + step) / (step * (x1 - x0)),
            "b": count(x0, y1 - step, x1, y1) / (step * (x1 - x0)),
        }
        worst = max(edges, key=edges.get)
        if worst == "l":
            x0 += step
        elif worst == "r":
            x1 -= step
        elif worst == "t":
            y0 += step
        else:
            y1 -= step
    return int(x0), int(y0), int(x1), int(y1)


def to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def resize_longest(gray: np.ndarray, max_side: int | None) -> np.ndarray:
    """Shrink so the longest side is ``max_side`` px (INTER_AREA); never enlarge."""
    h, w = gray.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return gray
    s = max_side / max(h, w)
    return cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)


@dataclass
class Preprocess:
    """Grayscale -> crop (box, "auto" or none) -> resize of the longest side."""

    crop: tuple[int, int, int, int] | str | None = "auto"  # (x0, y0, x1, y1) in input px
    max_side: int | None = 480
    dark_threshold: int = 20

    def box_for(self, frames: list[np.ndarray]) -> tuple[int, int, int, int] | None:
        if self.crop is None or self.crop == "none":
            return None
        if isinstance(self.crop, str):  # "auto": one box per source from the frames' max
            return detect_valid_box(np.max(np.stack(frames), axis=0), self.dark_threshold)
        return tuple(int(v) for v in self.crop)

    def apply(self, gray: np.ndarray, box: tuple[int, int, int, int] | None) -> np.ndarray:
        if box is not None:
            x0, y0, x1, y1 = box
            gray = gray[y0:y1, x0:x1]
        return np.ascontiguousarray(resize_longest(gray, self.max_side))


# ---- sources ---------------------------------------------------------------------------


@dataclass
class ImageSource:
    """Frames of one source, preprocessed and kept in memory (uint8 grayscale)."""

    name: str
    frames: list[np.ndarray]
    ids: list[str] = field(default_factory=list)  # "path" or "path#frame" per frame
    box: tuple[int, int, int, int] | None = None

    def __len__(self) -> int:
        return len(self.frames)


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"image {path}: cannot be read")
    return to_gray(img)


def _folder_files(spec: SourceSpec) -> list[tuple[Path, int]]:
    files = sorted(p for p in spec.path.rglob("*") if p.suffix.lower() in IMAGE_EXTS)
    out: list[tuple[Path, int]] = []
    by_dir: dict[Path, list[Path]] = {}
    for p in files:
        by_dir.setdefault(p.parent, []).append(p)
    for ps in by_dir.values():
        numbers = [frame_number(p) for p in ps]
        if any(n is None for n in numbers):
            numbers = list(range(1, len(ps) + 1))
        out += [(p, n) for p, n in zip(ps, numbers) if spec.in_range(n)]
    return out


def load_source(
    spec: SourceSpec | str,
    pre: Preprocess | None = None,
    video_step: int = 1,
    min_side: int = 64,
) -> ImageSource:
    """Load and preprocess every frame of one source (see the module docstring)."""
    spec = parse_source(spec) if isinstance(spec, str) else spec
    pre = pre or Preprocess()
    path = spec.path
    if not path.exists():
        raise InputError(f"data {path}: no such file or folder")
    raw: list[np.ndarray] = []
    ids: list[str] = []
    if path.is_dir() or path.suffix.lower() in IMAGE_EXTS:
        items = _folder_files(spec) if path.is_dir() else [(path, frame_number(path) or 1)]
        for p, n in items:
            check_not_evaluation(p, n)
            raw.append(_read_image(p))
            ids.append(str(p))
        # one auto box per folder of equally sized images
    elif path.suffix.lower() in VIDEO_EXTS:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(f"video {path}: cannot be opened")
        idx = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            idx += 1
            if (idx - 1) % max(1, video_step) == 0 and spec.in_range(idx):
                check_not_evaluation(path, idx)
                raw.append(to_gray(frame))
                ids.append(f"{path}#{idx}")
        cap.release()
    else:
        raise InputError(f"data {path}: not an image folder, image or video ({path.suffix})")
    if not raw:
        raise InputError(f"data {path}: no frames (check the frame range and the file types)")
    frames: list[np.ndarray] = []
    box = None
    shapes = {f.shape for f in raw}
    if len(shapes) == 1:
        box = pre.box_for(raw[:: max(1, len(raw) // 32)])
        frames = [pre.apply(f, box) for f in raw]
    else:  # mixed sizes: a box per image
        for f in raw:
            frames.append(pre.apply(f, pre.box_for([f])))
    small = [i for i, f in zip(ids, frames) if min(f.shape) < min_side]
    if small:
        raise InputError(f"data {small[0]}: smaller than {min_side} px after masking")
    return ImageSource(str(path), frames, ids, box)


def split_holdout(source: ImageSource, every: int) -> tuple[ImageSource, ImageSource]:
    """(train, validation): every ``every``-th frame (0, every, 2*every, ...) is held out."""
    if every <= 1 or len(source) < 2:
        return source, ImageSource(source.name, [], [], source.box)
    keep = [i for i in range(len(source)) if i % every != every // 2]
    held = [i for i in range(len(source)) if i % every == every // 2]
    pick = lambda idx: ImageSource(  # noqa: E731
        source.name, [source.frames[i] for i in idx], [source.ids[i] for i in idx], source.box
    )
    return pick(keep), pick(held)
