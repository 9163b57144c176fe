"""Training data: sources, frame ranges, the evaluation-frame guard, masking, pairs."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from ride_vo.errors import InputError
from ride_vo.ride.train import data, pairs


def scope_image(h: int = 180, w: int = 320, seed: int = 0) -> np.ndarray:
    """Texture inside a circle cut by the top and bottom edges, black outside."""
    rng = np.random.default_rng(seed)
    img = (60 + 150 * cv2.GaussianBlur(rng.random((h, w)), (0, 0), 3)).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(mask, (w // 2, h // 2), int(0.55 * w / 2 * 1.6) // 2 + 40, 255, -1)
    img[mask == 0] = 0
    return img, mask


def test_parse_source_and_ranges(tmp_path: Path):
    s = data.parse_source("/x/frames:1-100")
    assert (s.path, s.first, s.last) == (Path("/x/frames"), 1, 100)
    assert s.in_range(1) and s.in_range(100) and not s.in_range(101)
    assert data.parse_source("/x/v.mp4").first is None
    assert data.parse_source("/x/v.mp4:5-").last is None
    with pytest.raises(InputError):
        data.parse_source("/x/f:9-3")
    assert data.frame_number(Path("frame_00042.jpg")) == 42


def test_folder_range_and_video_sampling(tmp_path: Path):
    img, _ = scope_image(96, 128)
    folder = tmp_path / "seq"
    (folder / "left").mkdir(parents=True)
    for i in range(1, 8):
        cv2.imwrite(str(folder / "left" / f"frame_{i:05d}.png"), img)
    src = data.load_source(f"{folder}:2-4", data.Preprocess(crop=None))
    assert [Path(i).name for i in src.ids] == [f"frame_{i:05d}.png" for i in (2, 3, 4)]
    video = tmp_path / "v.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for i in range(9):
        vw.write(cv2.cvtColor(np.full((96, 128), 20 * i + 40, np.uint8), cv2.COLOR_GRAY2BGR))
    vw.release()
    v = data.load_source(
        data.parse_source(f"{video}:2-9"), data.Preprocess(crop=None), video_step=3
    )
    assert [i.split("#")[1] for i in v.ids] == ["4", "7"]  # frames 1, 4, 7 sampled; 1 < 2
    assert abs(int(v.frames[0].mean()) - (20 * 3 + 40)) <= 3


def test_evaluation_frames_are_refused(tmp_path: Path):
    folder = tmp_path / "scared_d9_640" / "left"
    folder.mkdir(parents=True)
    img, _ = scope_image(96, 128)
    for i in (99, 100, 101):
        cv2.imwrite(str(folder / f"frame_{i:05d}.jpg"), img)
    with pytest.raises(InputError, match="evaluation data"):
        data.load_source(str(folder.parent))
    ok = data.load_source(f"{folder.parent}:1-100")
    assert len(ok) == 2


def test_real_scared_training_range(scared_d9):
    with pytest.raises(InputError, match="frame 101"):
        data.check_not_evaluation(scared_d9 / "left" / "frame_00101.jpg", 101)
    spec = data.parse_source(f"{scared_d9}:1-100")
    files = data._folder_files(spec)
    assert len(files) == 200 and max(n for _, n in files) == 100
    assert {p.parent.name for p, _ in files} == {"left", "right"}


def test_auto_box_excludes_the_black_circle_border():
    img, mask = scope_image()
    # dark tissue inside the circle must not count as border
    img[80:100, 150:170] = 5
    x0, y0, x1, y1 = data.detect_valid_box(img)
    inside = mask[y0:y1, x0:x1] > 0
    assert inside.mean() > 0.99
    assert (x1 - x0) * (y1 - y0) > 0.5 * mask.sum() / 255  # not a tiny box
    pre = data.Preprocess(crop="auto", max_side=100)
    out = pre.apply(img, pre.box_for([img]))
    assert max(out.shape) == 100


def test_resize_never_enlarges():
    assert data.resize_longest(np.zeros((50, 80), np.uint8), 480).shape == (50, 80)
    assert data.resize_longest(np.zeros((512, 640), np.uint8), 480).shape == (384, 480)


def test_pairs_correspondences_are_bijective_and_consistent():
    img, _ = scope_image(200, 200)
    img = cv2.GaussianBlur(
        np.random.default_rng(1).integers(0, 255, (200, 200)).astype(np.uint8), (0, 0), 2
    )
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = pairs.make_pair(img, rng, 80, 18, pparams=None)
        assert len(p.ia) > 100
        assert len(np.unique(p.ia)) == len(p.ia) and len(np.unique(p.ib)) == len(p.ib)
        n = 80 - 36
        a = p.img_a[p.ia // n + 18, p.ia % n + 18]
        b = p.img_b[p.ib // n + 18, p.ib % n + 18]
        assert np.abs(a - b).mean() < 0.5 * np.abs(a - np.roll(b, 7)).mean()
        assert set(np.unique(p.rot)) <= {0, 1, 7}  # +-22.5 deg rotation (+ tilt)


def test_local_rotation_matches_finite_differences():
    m = pairs.view_matrix(90, (100, 80), 0.7, 0.3, -0.2, 0.35)
    h = np.linalg.inv(m)
    pt = np.array([[30.0, 50.0]])
    e = 1e-5
    jac = np.column_stack(
        [(pairs.apply_h(h, pt + [e, 0]) - pairs.apply_h(h, pt - [e, 0]))[0] / (2 * e),
         (pairs.apply_h(h, pt + [0, e]) - pairs.apply_h(h, pt - [0, e]))[0] / (2 * e)]
    )  # fmt: skip
    ref = math.atan2(jac[0, 1] - jac[1, 0], jac[0, 0] + jac[1, 1])
    assert pairs.local_rotation(h, pt)[0] == pytest.approx(ref, abs=1e-6)
    # pure in-plane rotation of the view content by +30 deg (CCW on screen): theta = +30
    m_a = pairs.view_matrix(90, (100, 80))
    m_b = pairs.view_matrix(90, (100, 80), rotation=math.radians(30))
    th = pairs.local_rotation(np.linalg.inv(m_b) @ m_a, np.array([[10.0, 20.0]]))[0]
    assert th == pytest.approx(math.radians(30), abs=1e-9)
    assert pairs.orientation_target(np.radians([30.0, -30.0, 180.0, 89.0])).tolist() == [1, 7, 4, 2]
