"""Rotated MMA targets and relative-pose pairs: exact geometry on made-up data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ride_vo.eval import pose as P
from ride_vo.eval.metrics import apply_homography, pose_error
from ride_vo.eval.rotation import rotate_keep_scale, rotation_homography

K = np.array([[120.0, 0, 70.0], [0, 118.0, 52.0], [0, 0, 1]])


@pytest.mark.parametrize("angle", [0, 10, 45, 90, 135, 180, 270, 350])
def test_rotated_target_keeps_content_and_homography_is_exact(angle):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (40, 60), dtype=np.uint8)
    out, H = rotate_keep_scale(img, angle)
    a = np.radians(angle)
    # canvas holds the whole rotated image at the same scale
    assert out.shape[1] == int(np.ceil(round(60 * abs(np.cos(a)) + 40 * abs(np.sin(a)), 6)))
    assert out.shape[0] == int(np.ceil(round(60 * abs(np.sin(a)) + 40 * abs(np.cos(a)), 6)))
    assert np.allclose(np.linalg.svd(H[:2, :2])[1], 1.0)  # no scaling
    if angle % 90 == 0:  # pixel-exact for quarter turns
        ys, xs = np.mgrid[0:40, 0:60]
        q = np.rint(apply_homography(H, np.stack([xs.ravel(), ys.ravel()], 1))).astype(int)
        assert np.array_equal(out[q[:, 1], q[:, 0]], img.ravel())
    # the empty area is the flat mean gray
    if angle == 45:
        assert abs(int(out[0, 0]) - round(img.mean())) <= 1


def test_rotation_homography_is_counter_clockwise_as_displayed():
    H, size = rotation_homography((101, 51), 90)
    assert size == (51, 101)
    right_of_centre = apply_homography(H, [[60.0, 25.0]])[0]
    centre = apply_homography(H, [[50.0, 25.0]])[0]
    # a point right of the centre ends up above it (y down)
    assert np.allclose(right_of_centre - centre, [0, -10])


def _scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-30, 30, n), rng.uniform(-25, 25, n), rng.uniform(60, 120, n)]
    R = Rotation.from_euler("xyz", [2, -4, 6], degrees=True).as_matrix()
    t = np.array([4.0, 1.0, 0.5])
    return X, R, t


def _project(K_, X):
    x = X @ K_.T
    return x[:, :2] / x[:, 2:]


@pytest.mark.parametrize("roll", [0, 45, 90, 135, 180])
def test_rolled_pair_truth_matches_exact_correspondences(roll):
    X, R, t = _scene()
    K1 = K.copy()
    K1[0, 2] += 8  # a second camera with other intrinsics (as a stereo right camera)
    img = np.full((104, 140), 100, np.uint8)
    pair = P.PosePair("p", img, img, K, K1, R, t)
    p0 = _project(K, X)
    p1 = _project(K1, X @ R.T + t)
    rp = P.rolled_pair(pair, roll)
    # the rolled image's pixels: x' = K' Rz K1^-1 x
    _, Kr, Rz = P.roll_image(img, K1, None, roll)
    A = Kr @ Rz @ np.linalg.inv(K1)
    p1r = apply_homography(A, p1)
    assert np.allclose(rp.R, Rz @ R) and np.allclose(rp.t, Rz @ t)
    # exact correspondences give the truth back (about zero pose error)
    R_est, t_est, n_in = P.estimate_pair(rp, p0, p1r)
    assert n_in > 250
    assert pose_error(rp.R, rp.t, R_est, t_est) < 0.2
    # and the unrolled truth is wrong by about the roll angle
    if roll >= 45:
        assert pose_error(R, t, R_est, t_est) > roll - 1


def test_roll_image_moves_content_where_its_camera_says():
    Ks = np.array([[120.0, 0, 69.5], [0, 120.0, 51.5], [0, 0, 1]])  # square pixels, centred
    img = np.zeros((104, 140), np.uint8)
    img[30, 100] = 255
    out, Kr, Rz = P.roll_image(img, Ks, None, 90)
    A = Kr @ Rz @ np.linalg.inv(Ks)
    x, y = np.rint(apply_homography(A, [[100.0, 30.0]])[0]).astype(int)
    assert out[y, x] == 255
    assert out[30, 100] == 0 or (y, x) == (30, 100)
    # all content kept: the canvas is the rotated bounding box
    assert out.shape == (140, 104)
    # with non-square pixels K Rz K^-1 also stretches; the canvas still holds everything
    out2, Kr2, Rz2 = P.roll_image(np.full((104, 140), 9, np.uint8), K, None, 90)
    A2 = Kr2 @ Rz2 @ np.linalg.inv(K)
    c = apply_homography(A2, [[-0.5, -0.5], [139.5, -0.5], [139.5, 103.5], [-0.5, 103.5]])
    assert c.min() >= -0.5 - 1e-9 and (c.max(0) <= np.array(out2.shape[::-1]) - 0.5 + 1e-9).all()


def test_temporal_pairs_truth_from_camera_to_world_poses():
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[:3, 3] = [2.0, 0, 0]  # camera moved 2 mm to the right
    imgs = [np.zeros((8, 8), np.uint8)] * 2
    (pair,) = P.temporal_pairs(imgs, [T0, T1], K, None, gaps=[1])
    assert np.allclose(pair.R, np.eye(3)) and np.allclose(pair.t, [-2.0, 0, 0])


def test_keyframe_sampling_follows_overlap_rules():
    # overlap decays with frame distance; frame 0 overlap decays with index
    def overlap(i, j):
        return max(0.0, 1.0 - 0.05 * abs(j - i))

    pairs = P.sample_keyframe_pairs(25, overlap, every=10)
    # starts 0, 10, 20; 0.40 <= 1 - 0.05 d <= 0.95 -> d in 1..12; both frames need
    # overlap(0, k) >= 0.5 -> k <= 10
    assert pairs == [(0, j) for j in range(1, 11)]
    pairs_all = P.sample_keyframe_pairs(25, overlap, every=10, min_first=0.0)
    assert (10, 21) in pairs_all and (10, 23) not in pairs_all and (20, 24) in pairs_all


def test_point_cloud_overlap():
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, [139, 103], (2000, 2))
    z = rng.uniform(50, 80, 2000)
    pts = np.c_[(uv - K[:2, 2]) / np.diag(K)[:2] * z[:, None], z]
    T0 = np.eye(4)
    assert P.point_cloud_overlap(pts, T0, T0, K, (140, 104)) == pytest.approx(1.0)
    T1 = np.eye(4)
    T1[:3, :3] = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    assert P.point_cloud_overlap(pts, T0, T1, K, (140, 104)) == 0.0


def test_resize_view_scales_intrinsics_with_pixel_centres():
    img = np.zeros((1024, 1280), np.uint8)
    Kf = np.array([[1024.0, 0, 639.5], [0, 1024.0, 511.5], [0, 0, 1]])
    small, Ks = P.resize_view(img, Kf, (640, 512))
    assert small.shape == (512, 640)
    assert np.allclose(Ks, [[512.0, 0, 319.5], [0, 512.0, 255.5], [0, 0, 1]])


def test_keyframe_pairs_sample_by_point_cloud_overlap():
    from types import SimpleNamespace

    Kf = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    depth = np.full((96, 128), 50.0)
    depth[:4] = np.nan  # unknown depth is ignored

    def load(i):
        T = np.eye(4)
        T[0, 3] = 1.5 * i  # slides sideways: overlap falls with the distance in frames
        return SimpleNamespace(index=i, left=np.zeros((96, 128), np.uint8), depth_mm=depth, T_wc=T)

    pairs = P.keyframe_pairs(load, 30, Kf, None, every=10, size=(64, 48), step_px=4)
    assert pairs
    # 1.5 mm at 50 mm depth moves the image 3 px of 128: overlap = 1 - 3 d / 128
    for p in pairs:
        i, j = p.meta["frames"]
        o = 1 - 3 * (j - i) / 128
        assert 0.40 - 0.03 <= o <= 0.95 + 0.03
        assert 1 - 3 * j / 128 >= 0.5 - 0.03  # both frames overlap frame 0 by half
        assert np.allclose(p.t, [-1.5 * (j - i), 0, 0]) and np.allclose(p.R, np.eye(3))
        assert p.image0.shape == (48, 64)
    assert {p.meta["frames"][0] for p in pairs} <= {0, 10, 20}


def test_stereo_pairs_on_scared_d9_recover_the_calibration(scared_d9):
    """Two real stereo frames: SIFT + ratio test finds the rig's pose within a degree."""
    from ride_vo.datasets.base import Frame
    from ride_vo.eval.data import open_eval_sequence
    from ride_vo.eval.methods import parse_methods

    seq = open_eval_sequence(scared_d9)
    frames = [Frame(n, 0.0, seq.left(n), seq.right(n)) for n in (101, 150)]
    pairs = P.stereo_pairs(frames, seq.calibration)
    res = P.pose_benchmark(pairs, parse_methods(["sift:ratio"], max_keypoints=2000))
    errs = [p["error_deg"] for p in res["sift:ratio"]["pairs"]]
    assert len(errs) == 2 and max(errs) < 1.0


def test_keyframe_pairs_through_a_generated_scared_keyframe(tmp_path):
    """The paper's sampling on a SCARED keyframe written by ride_vo.synth: pairs are found
    and their truth equals the renderer's exact relative poses (pose direction included)."""
    from ride_vo.datasets import open_sequence
    from ride_vo.synth import Scene, SynthConfig
    from ride_vo.synth.write import write_sequence

    cfg = SynthConfig(frames=12, size=(96, 80), seed=3, motion="gentle")
    scene = Scene(cfg)
    folder = write_sequence(cfg, tmp_path, "scared", scene=scene)
    seq = open_sequence(folder)
    c = seq.calibration
    pairs = P.keyframe_pairs(
        lambda i: seq[i],
        len(seq),
        c.K_left,
        c.D_left,
        every=4,
        size=None,
        step_px=4,
        lo=0.3,
        hi=0.99,
    )
    assert pairs
    T = scene.T_wc
    for p in pairs:
        i, j = p.meta["frames"]
        R, t = P.relative_from_poses(T[i], T[j])
        assert np.allclose(p.R, R, atol=1e-6) and np.allclose(p.t, t, atol=1e-4)


def test_temporal_pairs_leave_out_and_name_the_pairs_of_an_unreadable_frame():
    img = np.zeros((8, 8), np.uint8)
    lost: list[str] = []
    pairs = P.temporal_pairs(
        [img, None, img, img], [np.eye(4)] * 4, K, None, gaps=[1, 2], unreadable=lost
    )
    assert [p.name for p in pairs] == ["gap1-2-3", "gap2-0-2"]
    assert lost == ["gap1-0-1", "gap1-1-2", "gap2-1-3"]


def test_benchmarks_run_method_by_method_and_keep_the_given_order():
    """Methods sharing an extractor run together (one extraction per image for sift:mnn
    and sift:ratio, even apart in the list); each is finished before the next starts, and
    the results keep the order given."""
    import cv2

    from ride_vo.eval.methods import parse_methods
    from ride_vo.eval.rotation import rotation_benchmark

    methods = parse_methods(["sift:mnn", "orb", "sift:ratio"])
    assert [[m.label for m in g] for g in P.feature_groups(methods)] == [
        ["sift:mnn", "sift:ratio"],
        ["orb:mnn"],
    ]
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.uint8), (5, 5), 1.5)
    seen = []
    for m in methods:
        extract = m.extract
        m.extract = lambda image, m=m, extract=extract: seen.append(m.label) or extract(image)
    res = rotation_benchmark([("a", img)], methods, [0.0, 90.0], [3.0])
    assert list(res) == ["sift:mnn", "orb:mnn", "sift:ratio"]
    assert all(r["complete"] and len(r["pairs"]) == 2 for r in res.values())
    assert seen == ["sift:mnn"] * 3 + ["orb:mnn"] * 3  # source + two targets, per extractor
