"""Geometry of the synthetic renderer: depth, poses, calibration and correspondences are exact.

Tiny scenes (96x80, 3 frames) so the module runs in seconds.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ride_vo.synth import Scene, SynthConfig

W, H = 96, 80


@pytest.fixture(scope="module")
def roll_scene():
    cfg = SynthConfig(frames=3, size=(W, H), seed=3, motion="roll", deform="breathing")
    scene = Scene(cfg)
    return scene, [scene.render(k) for k in range(cfg.frames)]


def _backproject(depth: np.ndarray, K: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Integer pixels (N, 2) with depth -> left-camera points (N, 3) mm."""
    z = depth[px[:, 1], px[:, 0]].astype(np.float64)
    x = (px[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (px[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1)


def _random_pixels(rng, n=300, margin=2):
    return np.stack([rng.integers(margin, W - margin, n), rng.integers(margin, H - margin, n)], 1)


def test_frame_arrays_and_first_pose(roll_scene):
    scene, frames = roll_scene
    f = frames[0]
    assert f.left.shape == (H, W, 3) and f.left.dtype == np.uint8
    assert f.right.shape == (H, W, 3) and f.right.dtype == np.uint8
    assert f.depth_left.shape == (H, W) and f.depth_left.dtype == np.float32
    assert np.allclose(f.T_wc, np.eye(4), atol=1e-12)  # world = first left camera
    d = f.depth_left
    assert np.isfinite(d).mean() > 0.99
    assert 30 < np.nanmin(d) and np.nanmax(d) < 120  # mm, the endoscopic working range
    assert f.left.std() > 10  # there is texture, not a flat colour
    c = scene.calibration
    assert c.T[0] == pytest.approx(-4.2) and np.allclose(c.R, np.eye(3))
    assert c.K_left[0, 0] == pytest.approx(512.0 * W / 640)


def test_left_depth_lands_on_the_same_surface_point_in_the_right_image(roll_scene):
    """Back-project the left depth map with K, map it into the right camera with the
    calibration (x_r = R x_l + T) and project: that pixel is where the renderer put the
    surface point, and the disparity is fx * baseline / depth."""
    scene, frames = roll_scene
    c = scene.calibration
    K = c.K_left
    rng = np.random.default_rng(0)
    for f in frames:
        px = _random_pixels(rng)
        Xl = _backproject(f.depth_left, K, px)
        Xr = Xl @ c.R.T + c.T
        pr = np.stack(
            [K[0, 0] * Xr[:, 0] / Xr[:, 2] + K[0, 2], K[1, 1] * Xr[:, 1] / Xr[:, 2] + K[1, 2]], 1
        )
        # the material point the renderer drew at the left pixel, projected by the renderer
        uv = f.uv_left[px[:, 1], px[:, 0]].astype(np.float64)
        Xw = scene.surface_point(f.index, uv[:, 0], uv[:, 1])
        pr_true, _ = scene.project(f.index, Xw, "right")
        err = np.linalg.norm(pr - pr_true, axis=1)
        assert np.max(err) < 0.5, np.max(err)
        # the right camera's own ray through that pixel hits the same point (unless occluded)
        uv_r, z_r = scene.raycast(f.index, pr, "right")
        same = np.linalg.norm(uv_r - uv, axis=1) < 1e-3
        assert same.mean() > 0.9
        Xw_r = scene.surface_point(f.index, uv_r[same, 0], uv_r[same, 1])
        back, _ = scene.project(f.index, Xw_r, "right")
        assert np.max(np.linalg.norm(back - pr[same], axis=1)) < 0.5
        assert np.allclose(z_r[same], Xr[same, 2], atol=1e-3)
        # rectified rig: same row, disparity = fx * b / z
        z = Xl[:, 2]
        assert np.max(np.abs(pr[:, 1] - px[:, 1])) < 1e-6
        disparity = px[:, 0] - pr[:, 0]
        assert np.allclose(disparity, K[0, 0] * c.baseline_mm / z, atol=1e-6)


def test_left_depth_lands_on_the_same_point_in_the_next_frame(roll_scene):
    """Back-project with the ground-truth pose, follow the material point's (breathing)
    motion to the next frame, project with the next pose: the next frame's renderer sees
    the same material point there."""
    scene, frames = roll_scene
    K = scene.calibration.K_left
    rng = np.random.default_rng(1)
    moved = []
    for f0, f1 in zip(frames[:-1], frames[1:]):
        px = _random_pixels(rng)
        Xc = _backproject(f0.depth_left, K, px)
        Xw = Xc @ f0.T_wc[:3, :3].T + f0.T_wc[:3, 3]
        uv = f0.uv_left[px[:, 1], px[:, 0]].astype(np.float64)
        assert np.max(np.abs(Xw - scene.surface_point(f0.index, uv[:, 0], uv[:, 1]))) < 1e-3
        X1 = scene.surface_point(f1.index, uv[:, 0], uv[:, 1])  # where the tissue moved
        T_cw1 = np.linalg.inv(f1.T_wc)
        Xc1 = X1 @ T_cw1[:3, :3].T + T_cw1[:3, 3]
        p1 = np.stack(
            [K[0, 0] * Xc1[:, 0] / Xc1[:, 2] + K[0, 2], K[1, 1] * Xc1[:, 1] / Xc1[:, 2] + K[1, 2]],
            1,
        )
        uv1, z1 = scene.raycast(f1.index, p1, "left")
        same = np.linalg.norm(uv1 - uv, axis=1) < 1e-3
        assert same.mean() > 0.9
        assert np.allclose(z1[same], Xc1[same, 2], atol=1e-3)
        back, _ = scene.project(f1.index, scene.surface_point(f1.index, uv1[same, 0], uv1[same, 1]))
        assert np.max(np.linalg.norm(back - p1[same], axis=1)) < 0.5
        # and the rendered depth map of the next frame agrees at the nearest pixels
        inside = same & (p1[:, 0] > 1) & (p1[:, 0] < W - 2) & (p1[:, 1] > 1) & (p1[:, 1] < H - 2)
        q = np.rint(p1[inside]).astype(int)
        assert np.nanmedian(np.abs(f1.depth_left[q[:, 1], q[:, 0]] - Xc1[inside, 2])) < 0.2
        moved.append(np.median(np.linalg.norm(p1 - px, axis=1)))
    assert min(moved) > 0.2  # the camera does move between frames


def test_breathing_moves_the_tissue_and_depth_stays_exact():
    cfg = SynthConfig(frames=12, size=(48, 40), seed=5, deform="breathing")
    scene = Scene(cfg)
    assert scene.breathing(0) == 0.0 and scene.breathing(10) > 2.0
    u = np.linspace(-20, 20, 50)
    v = np.linspace(-15, 15, 50)
    dz = scene.surface_point(10, u, v) - scene.surface_point(0, u, v)
    assert np.median(np.linalg.norm(dz, axis=1)) > 0.5  # mm of breathing displacement
    f = scene.render(10)
    K = scene.calibration.K_left
    px = np.stack(np.meshgrid(np.arange(0, 48, 5), np.arange(0, 40, 5)), -1).reshape(-1, 2)
    uv = f.uv_left[px[:, 1], px[:, 0]].astype(np.float64)
    X = scene.surface_point(10, uv[:, 0], uv[:, 1])
    p, z = scene.project(10, X)
    assert np.max(np.abs(p - px)) < 1e-2  # float32 labels
    assert np.allclose(z, f.depth_left[px[:, 1], px[:, 0]], atol=1e-3)
    Xc = _backproject(f.depth_left, K, px)  # the depth map alone gives the same points
    T = f.T_wc
    assert np.max(np.abs(Xc @ T[:3, :3].T + T[:3, 3] - X)) < 1e-3


def test_photometric_consistency_of_the_stereo_pair(roll_scene):
    """The right image warped into the left view through the left depth matches the left
    image far better than the unwarped right image does (the images, not only the
    geometry API, obey the calibration)."""
    scene, frames = roll_scene
    f = frames[1]
    K = scene.calibration.K_left
    disp = K[0, 0] * scene.calibration.baseline_mm / f.depth_left
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    warped = cv2.remap(f.right, xs - disp.astype(np.float32), ys, cv2.INTER_LINEAR)
    valid = (xs - disp > 1) & (xs - disp < W - 2)
    left = f.left.astype(np.float32)
    e_warp = np.median(np.abs(warped.astype(np.float32) - left)[valid])
    e_raw = np.median(np.abs(f.right.astype(np.float32) - left)[valid])
    assert e_warp < 0.5 * e_raw, (e_warp, e_raw)


def test_same_seed_same_images_other_seed_other_images(roll_scene):
    scene, frames = roll_scene
    again = Scene(scene.cfg).render(1)
    assert np.array_equal(again.left, frames[1].left)
    assert np.array_equal(again.right, frames[1].right)
    assert np.array_equal(again.depth_left, frames[1].depth_left, equal_nan=True)
    assert np.array_equal(again.T_wc, frames[1].T_wc)
    other = Scene(SynthConfig(frames=3, size=(W, H), seed=4, motion="roll", deform="breathing"))
    o = other.render(1)
    assert np.mean(np.abs(o.left.astype(int) - frames[1].left.astype(int))) > 10
    assert not np.allclose(o.T_wc, frames[1].T_wc)


def test_roll_preset_rolls_far_and_gentle_does_not():
    def total_roll(motion):
        scene = Scene(SynthConfig(frames=100, size=(32, 24), seed=2, motion=motion))
        T = scene.T_wc
        x = T[:, :3, 0]  # camera x axis in the world
        ang = np.unwrap(np.arctan2(x[:, 1], x[:, 0]))
        return np.rad2deg(np.ptp(ang)), scene

    roll, scene = total_roll("roll")
    gentle, _ = total_roll("gentle")
    assert 100 < roll <= 200
    assert gentle < 45
    # always looking at the tissue: every frame sees surface in most pixels
    d = scene.render(99).depth_left
    assert np.isfinite(d).mean() > 0.99


def test_distortion_keeps_raycast_and_projection_consistent():
    scene = Scene(SynthConfig(frames=1, size=(64, 48), seed=1, distortion=True))
    assert np.any(scene.calibration.D_left != 0)
    rng = np.random.default_rng(2)
    px = np.stack([rng.uniform(0, 63, 100), rng.uniform(0, 47, 100)], 1)
    for cam in ("left", "right"):
        uv, z = scene.raycast(0, px, cam)
        p, zz = scene.project(0, scene.surface_point(0, uv[:, 0], uv[:, 1]), cam)
        assert np.max(np.abs(p - px)) < 1e-4
        assert np.allclose(z, zz, atol=1e-6)
        # and OpenCV's projection agrees with ours
        T_cw = np.linalg.inv(scene.camera_pose(0, cam))
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        K, D = (
            (scene.calibration.K_left, scene.calibration.D_left)
            if cam == "left"
            else (scene.calibration.K_right, scene.calibration.D_right)
        )
        X = scene.surface_point(0, uv[:, 0], uv[:, 1])
        pc, _ = cv2.projectPoints(X, rvec, T_cw[:3, 3], K, D)
        assert np.max(np.abs(pc.reshape(-1, 2) - px)) < 1e-4


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        SynthConfig(motion="loop")
    with pytest.raises(ValueError):
        SynthConfig(deform="melt")
    with pytest.raises(ValueError):
        SynthConfig(frames=0)


def test_track_follows_material_points_through_breathing(roll_scene):
    scene, frames = roll_scene
    px0 = np.array([[20, 20], [50, 40], [70, 60], [10, 70]])
    uv = frames[0].uv_left[px0[:, 1], px0[:, 0]].astype(np.float64)
    tracks, visible = scene.track(uv)
    assert tracks.shape == (3, 4, 2) and visible.shape == (3, 4)
    assert np.max(np.abs(tracks[0] - px0)) < 1e-2  # float32 labels
    assert visible[0].all()
    for k, f in enumerate(frames):
        ok = visible[k]
        q = np.rint(tracks[k, ok]).astype(int)
        inb = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
        # the rendered label map at the tracked pixel names (nearly) the same material point
        got = f.uv_left[q[inb, 1], q[inb, 0]]
        assert np.max(np.linalg.norm(got - uv[ok][inb], axis=1)) < 0.5  # mm, one pixel's extent


def test_synth_imports_without_torch():
    import subprocess
    import sys

    code = "import sys, ride_vo.synth, ride_vo.synth.write, ride_vo.commands.synth; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
