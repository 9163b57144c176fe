"""End-to-end tracker runs on tiny rendered stereo sequences with known poses."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest
from tracker_scene import break_png_pixels, make_sequence

from ride_vo import outputs
from ride_vo.datasets import open_sequence
from ride_vo.datasets.conventions import read_tum
from ride_vo.errors import InputError
from ride_vo.tracker import (
    PRESETS,
    TrackerConfig,
    _onnx_gpu,
    image_problem,
    load_config,
    parse_frames,
    preset,
    resolve_features,
    track,
)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    root, truth = make_sequence(tmp_path_factory.mktemp("seq") / "clean", n_frames=8)
    out = tmp_path_factory.mktemp("out") / "clean"
    res = track(open_sequence(root), TrackerConfig(features="sift", max_keypoints=800), out)
    return root, truth, out, res


@pytest.fixture(scope="module")
def broken_run(tmp_path_factory):
    root, truth = make_sequence(
        tmp_path_factory.mktemp("seq") / "broken", n_frames=8, black=(3,), corrupt=(5,)
    )
    out = tmp_path_factory.mktemp("out") / "broken"
    res = track(
        open_sequence(root), TrackerConfig(features="orb", max_keypoints=1000, record=False), out
    )
    return root, truth, out, res


def test_run_writes_all_outputs(clean_run):
    _, truth, out, res = clean_run
    for name in (
        outputs.TRAJECTORY,
        outputs.KEYFRAMES,
        outputs.POINTS,
        outputs.SUMMARY,
        outputs.RECORDING,
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    stamps, T = read_tum(out / outputs.TRAJECTORY)  # metres on disk -> mm
    assert len(stamps) == len(truth) == res.summary["frames_posed"]
    kst, _ = read_tum(out / outputs.KEYFRAMES)
    assert 1 <= len(kst) == res.summary["keyframes"]
    pts = outputs.read_ply_points(out / outputs.POINTS)
    assert len(pts) == res.summary["map_points"] > 100
    # map points lie on the rendered surface, ~44-58 mm in front of the first camera
    assert 40 < np.median(pts[:, 2]) < 60
    s = json.loads((out / outputs.SUMMARY).read_text())
    assert s["status"] == "finished" and s["n_segments"] == 1 and s["tracking_losses"] == 0
    assert s["features"]["name"] == "sift"
    for stage in ("read", "rectify", "features", "matching", "pose", "depth", "record"):
        assert stage in s["ms_per_frame"]
    assert s["fps"] > 0


def test_trajectory_is_metric_and_accurate(clean_run):
    _, truth, out, res = clean_run
    _, T = read_tum(out / outputs.TRAJECTORY)
    # world = first camera: compare with ground truth expressed the same way
    rel_truth = np.linalg.inv(truth[0]) @ truth
    err = np.linalg.norm(T[:, :3, 3] - rel_truth[:, :3, 3], axis=1)
    path = np.linalg.norm(np.diff(rel_truth[:, :3, 3], axis=0), axis=1).sum()
    assert err.max() < 0.05 * path, (err, path)  # metric scale from stereo, no alignment
    acc = res.summary["accuracy"]
    assert acc["n_poses"] == len(truth)
    assert acc["ate_se3_rmse_mm"] < 0.03 * acc["path_length_mm"]
    assert 0.9 < acc["sim3_scale"] < 1.1


def test_black_and_corrupt_frames_are_recorded_and_tracking_goes_on(broken_run):
    _, truth, out, res = broken_run
    s = res.summary
    assert [f["frame"] for f in s["lost_frames"]] == [3]
    assert "black" in s["lost_frames"][0]["reason"]
    assert [f["frame"] for f in s["skipped_frames"]] == [5]
    stamps, _ = read_tum(out / outputs.TRAJECTORY)
    assert len(stamps) == len(truth) - 2  # every other frame has a pose
    statuses = {r.index: r.status for r in res.frames}
    assert statuses[3] == "lost" and statuses[5] == "skipped"
    assert statuses[4] in ("tracked", "keyframe") and statuses[7] in ("tracked", "keyframe")


def test_lost_tracking_starts_a_new_segment(tmp_path):
    # two unrelated scenes back to back: the second cannot be tracked from the first
    a, _ = make_sequence(tmp_path / "a", n_frames=3, seed=1)
    b, _ = make_sequence(tmp_path / "b", n_frames=3, seed=7)
    for side in ("left", "right"):
        for k, p in enumerate(sorted((b / side).iterdir())):
            p.rename(a / side / f"frame_{10 + k:04d}.png")
    (a / "groundtruth.txt").unlink()
    (a / "times.txt").unlink()
    res = track(
        open_sequence(a),
        TrackerConfig(features="orb", record=False, refine=False),
        tmp_path / "out",
    )
    s = res.summary
    assert s["n_segments"] == 2 and s["tracking_losses"] == 1
    assert s["segments"][1]["start_frame"] == 3
    assert s["frames_posed"] == 6  # nothing solved was dropped


def _tiny(tmp_path):
    return make_sequence(tmp_path / "tiny", n_frames=2)[0]


def test_config_presets_files_and_frame_ranges(tmp_path):
    assert set(PRESETS) >= {"default", "fast", "accurate", "native"}
    assert preset("fast").refine is False
    # native: learned features at the image's own size (the CPU default shrinks them to 320)
    assert resolve_features(replace(preset("native"), features="ride-t"))[1] is None
    on_cpu = 320 if not _onnx_gpu() else None
    assert resolve_features(replace(preset("default"), features="ride-t"))[1] == on_cpu
    f = tmp_path / "cfg.json"
    f.write_text(json.dumps({"preset": "fast", "min_inliers": 33}))
    c = load_config(f)
    assert c.min_inliers == 33 and c.max_keypoints == PRESETS["fast"]["max_keypoints"]
    f.write_text(json.dumps({"no_such_key": 1}))
    with pytest.raises(InputError, match="no_such_key"):
        load_config(f)
    # values of the wrong type are named before the run starts, not met mid-run
    for bad, why in [
        ({"ba_iterations": "ten"}, "ba_iterations must be int, not 'ten'"),
        ({"max_keypoints": 2.5}, "max_keypoints must be int"),
        ({"record": 1}, "record must be bool"),
        ({"input_size": "320"}, "input_size must be int or null"),
        ({"ratio": True}, "ratio must be float"),
        ({"features": 3}, "features must be str"),
    ]:
        f.write_text(json.dumps(bad))
        with pytest.raises(InputError, match=re.escape(why)):
            load_config(f)
    # and values out of range or choices, all of them in one message
    for bad, why in [
        ({"record_every": 0}, "record_every 0 must be at least 1"),
        ({"ransac_threshold_px": -1}, "ransac_threshold_px -1.0 must be positive"),
        ({"matcher": "foo"}, "matcher 'foo': choose from auto, mnn, ratio, dual_softmax"),
        ({"ratio": 0, "depth": "foo"}, "sgbm, sparse; ratio 0.0 must be in (0, 1]"),
        ({"max_depth_mm": 10}, "max_depth_mm 10.0 must exceed min_depth_mm"),
        ({"sgbm_block_size": 4}, "sgbm_block_size 4 must be odd"),
        ({"sgbm_scale": 0}, "sgbm_scale 0.0 must be in [0.125, 1]"),
        ({"sgbm_scale": 2}, "sgbm_scale 2.0 must be in [0.125, 1]"),
        ({"pnp_lo_method": "newton"}, "pnp_lo_method 'newton': choose from sigma, inner, gc"),
    ]:
        with pytest.raises(InputError, match=re.escape(why)):
            TrackerConfig.from_dict(bad)
    for name in PRESETS:
        preset(name).check()
    # a config built in Python is checked when the tracker starts, before any output
    with pytest.raises(InputError, match="window_keyframes 0 must be at least 1"):
        track(open_sequence(_tiny(tmp_path)), TrackerConfig(window_keyframes=0), tmp_path / "o")
    assert not (tmp_path / "o").exists()
    # an int where a float is expected is taken as that float; null where None is allowed
    c = TrackerConfig.from_dict({"ba_relative_error_tol": 1, "input_size": None})
    assert c.ba_relative_error_tol == 1.0 and isinstance(c.ba_relative_error_tol, float)
    assert c.input_size is None
    assert parse_frames("2:5", 10) == range(2, 5)
    assert parse_frames(":3", 10) == range(0, 3)
    assert parse_frames(None, 4) == range(4)
    assert parse_frames("0:100:2", 50) == range(0, 50, 2)
    assert parse_frames("1::3", 10) == range(1, 10, 3)
    with pytest.raises(InputError, match="STEP"):
        parse_frames("0:10:0", 10)
    with pytest.raises(InputError):
        parse_frames("0:1:2:3", 10)
    with pytest.raises(InputError):
        parse_frames("5:2", 10)
    with pytest.raises(InputError):
        parse_frames("a:b", 10)


def test_image_checks():
    cfg = TrackerConfig()
    rng = np.random.default_rng(0)
    textured = (rng.random((64, 80)) * 255).astype(np.uint8)
    assert image_problem(textured, cfg) == ""
    assert image_problem(np.zeros((64, 80), np.uint8), cfg) == "black frame"
    assert image_problem(np.full((64, 80), 128, np.uint8), cfg) == "flat frame"


def test_interrupted_run_leaves_valid_partial_outputs(tmp_path, monkeypatch):
    from ride_vo import tracker as trk

    root, _ = make_sequence(tmp_path / "seq", n_frames=5)
    orig = trk.Tracker.step

    def step(self, i):
        if i == 3:
            raise KeyboardInterrupt
        return orig(self, i)

    monkeypatch.setattr(trk.Tracker, "step", step)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        track(open_sequence(root), TrackerConfig(features="orb", record=True), out)
    s = json.loads((out / outputs.SUMMARY).read_text())
    assert s["status"] == "interrupted" and s["frames_processed"] == 3
    stamps, _ = read_tum(out / outputs.TRAJECTORY)
    assert len(stamps) == 3
    assert len(outputs.read_ply_points(out / outputs.POINTS)) > 0
    from ride_vo.recording import rrd_entities

    assert "/world/camera" in rrd_entities(out / outputs.RECORDING)


def test_an_internal_error_on_one_frame_does_not_stop_the_run(tmp_path, monkeypatch):
    from ride_vo import tracker as trk

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    orig = trk.Tracker.step

    def step(self, i):
        if i == 2:
            raise RuntimeError("boom")
        return orig(self, i)

    monkeypatch.setattr(trk.Tracker, "step", step)
    res = track(open_sequence(root), TrackerConfig(features="orb", record=False), tmp_path / "out")
    assert res.summary["frames_posed"] == 3
    assert "boom" in res.summary["lost_frames"][0]["reason"]


def _count_right_decodes(monkeypatch, delay_s: float = 0.0) -> list[str]:
    """The file names of the deferred right images decoded from now on (each taking at
    least ``delay_s``)."""
    import time

    from ride_vo.datasets.images import PendingImage

    decoded: list[str] = []
    decode = PendingImage.decode

    def counted(self):
        decoded.append(self.path.name)
        time.sleep(delay_s)
        return decode(self)

    monkeypatch.setattr(PendingImage, "decode", counted)
    return decoded


@pytest.mark.parametrize("prefetch", [0, 1])
def test_right_images_are_decoded_for_keyframes_only_with_the_same_outputs(
    tmp_path, monkeypatch, prefetch
):
    from ride_vo.datasets.stereo_folder import StereoFolderSequence

    root, _ = make_sequence(tmp_path / "seq", n_frames=12, step_mm=1.5)
    cfg = TrackerConfig(features="orb", record=False, prefetch_frames=prefetch)
    decoded = _count_right_decodes(monkeypatch, delay_s=0.03)
    lazy = track(open_sequence(root), cfg, tmp_path / "lazy")
    keyframes = [r for r in lazy.frames if r.status == "keyframe"]
    assert decoded == [f"frame_{r.index:04d}.png" for r in keyframes]
    assert 2 <= len(keyframes) < len(lazy.frames) == 12
    assert lazy.summary["right_image_errors"] == []
    # a keyframe's decode is part of its read time, so the stages still sum to wall time
    assert all(r.times_ms["read"] >= 30.0 for r in keyframes)
    ms = lazy.summary["ms_per_frame"]
    assert sum(ms.values()) == pytest.approx(lazy.summary["wall_ms_per_frame"], rel=1e-9)
    # every right image decoded by the reader (as before the deferral): the same outputs
    monkeypatch.setattr(StereoFolderSequence, "_load_deferred", StereoFolderSequence._load)
    eager = track(open_sequence(root), cfg, tmp_path / "eager")
    assert len(decoded) == len(keyframes)  # nothing deferred
    for name in (outputs.TRAJECTORY, outputs.KEYFRAMES, outputs.POINTS):
        assert (tmp_path / "lazy" / name).read_bytes() == (tmp_path / "eager" / name).read_bytes()
    assert [(r.status, r.reason, r.kf) for r in lazy.frames] == [
        (r.status, r.reason, r.kf) for r in eager.frames
    ]


def test_frame_input_decodes_its_right_image_once_and_keeps_why_it_failed():
    from ride_vo.tracking.state import FrameInput

    img, calls = np.zeros((4, 4), np.uint8), []

    def decode():
        calls.append(1)
        return img, None

    inp = FrameInput(0, decode_right=decode, rectify_right=lambda x: x + 1)
    assert inp.rectified_right()[0, 0] == 1 and inp.raw_right() is img
    assert inp.rectified_right()[0, 0] == 1 and len(calls) == 1 and not inp.right_error
    bad = FrameInput(1, decode_right=lambda: (None, "r.png: not a decodable image"))
    assert bad.rectified_right() is None and bad.right_error == "r.png: not a decodable image"

    def broken():
        raise ValueError("no decoder")

    worse = FrameInput(2, decode_right=broken, rectify_right=lambda x: x)
    assert worse.rectified_right() is None and worse.right_error == "ValueError: no decoder"
    assert FrameInput(3).rectified_right() is None and not FrameInput(3).right_error


def test_a_keyframe_whose_right_image_does_not_decode_goes_on_without_stereo_depth(tmp_path):
    root, _ = make_sequence(tmp_path / "seq", n_frames=12, step_mm=1.5)
    cfg = TrackerConfig(features="orb", record=False)
    clean = track(open_sequence(root), cfg, tmp_path / "clean")
    k = next(r.index for r in clean.frames if r.status == "keyframe" and r.index > 0)
    bad = root / "right" / f"frame_{k:04d}.png"
    break_png_pixels(bad)  # its header is fine: only the keyframe's decode finds it bad
    assert open_sequence(root).load(k, defer_right=True).ok
    res = track(open_sequence(root), cfg, tmp_path / "k")
    s = res.summary
    assert s["right_image_errors"] == [{"frame": k, "reason": f"{bad}: not a decodable image"}]
    rec = res.frames[k]
    assert rec.status in ("tracked", "keyframe")  # posed, as a frame without a right image
    assert "right image not usable, no stereo depth" in rec.reason and str(bad) in rec.reason
    assert s["frames_posed"] == 12 and not s["skipped_frames"] and not s["lost_frames"]
    # the first frame's: no depth to start on, so the next frame starts the map
    break_png_pixels(root / "right" / "frame_0000.png")
    res = track(open_sequence(root), cfg, tmp_path / "first")
    s = res.summary
    assert [f["frame"] for f in s["lost_frames"]] == [0]
    assert s["lost_frames"][0]["reason"].startswith("too few depth points to start; right image")
    assert "frame_0000.png: not a decodable image" in s["lost_frames"][0]["reason"]
    assert s["right_image_errors"][0]["frame"] == 0
    assert s["segments"][0]["start_frame"] == 1 and s["frames_posed"] == 11


def test_dataset_depth_is_used_when_present(tmp_path, monkeypatch):
    root, truth = make_sequence(tmp_path / "seq", n_frames=4, depth=True)
    seq = open_sequence(root)
    assert seq[0].depth_mm is not None
    decoded = _count_right_decodes(monkeypatch)
    res = track(seq, TrackerConfig(features="sift", record=False), tmp_path / "out")
    assert decoded == []  # depth from the dataset: no right image is ever decoded
    s = res.summary
    # exact depth everywhere: (almost) every keypoint gets a 3D point, no SGBM holes
    assert s["depth"]["dense_coverage_mean"] > 0.99
    assert s["depth"]["keypoints_with_depth_mean"] > 0.9
    assert s["accuracy"]["ate_se3_rmse_mm"] < 0.03  # measured 0.007 mm (SGBM: ~0.05 mm)


def test_yaml_config_and_monocular_sequence_is_a_clear_error(tmp_path):
    pytest.importorskip("yaml")
    f = tmp_path / "c.yaml"
    f.write_text("preset: accurate\nmin_inliers: 25\n")
    c = load_config(f)
    assert c.min_inliers == 25 and c.window_keyframes == PRESETS["accurate"]["window_keyframes"]
    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    seq = open_sequence(root)
    seq.calibration.K_right = None  # as a monocular reader would give
    seq.rectification.is_stereo = False
    with pytest.raises(InputError, match="stereo"):
        track(seq, TrackerConfig(features="orb", record=False), tmp_path / "out")


def test_nms_radius_and_subpixel_reach_learned_extractors_only(tmp_path, monkeypatch):
    import ride_vo.features as features
    from ride_vo.tracker import Tracker

    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    seq = open_sequence(root)
    seen: dict[str, dict] = {}
    real = features.load_extractor

    def spy(name, **opts):
        seen[name] = dict(opts)
        return real("sift", max_keypoints=opts["max_keypoints"])

    monkeypatch.setattr(features, "load_extractor", spy)
    Tracker(seq, TrackerConfig(features="ride-t", record=False), tmp_path / "a")
    assert seen["ride-t"]["nms_radius"] == TrackerConfig().nms_radius == 2
    assert seen["ride-t"]["input_size"] == 320
    assert seen["ride-t"]["subpixel"] is True and TrackerConfig().subpixel  # the default
    Tracker(seq, TrackerConfig(features="silk-t", nms_radius=0, record=False), tmp_path / "b")
    assert "nms_radius" not in seen["silk-t"]
    Tracker(seq, TrackerConfig(features="ride-t", subpixel=False, record=False), tmp_path / "d")
    assert "subpixel" not in seen["ride-t"]
    Tracker(seq, TrackerConfig(features="sift", record=False), tmp_path / "c")
    assert "nms_radius" not in seen["sift"] and "input_size" not in seen["sift"]
    assert "subpixel" not in seen["sift"]


def test_auto_features_follow_the_machine(tmp_path, monkeypatch):
    import ride_vo.tracker as tr
    import ride_vo.tracking.extraction as extraction

    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: False)
    assert tr.resolve_features(TrackerConfig())[:2] == ("sift", None)
    (tmp_path / "ride-t.onnx").write_bytes(b"")
    (tmp_path / "ride.onnx").write_bytes(b"")
    assert tr.resolve_features(TrackerConfig())[:2] == ("ride-t", 320)  # no ride-p: ride-t
    (tmp_path / "ride-p.onnx").write_bytes(b"")
    assert tr.resolve_features(TrackerConfig())[:2] == ("ride-p", 320)  # CPU: the light trunk
    # ride-p is measured at 320 px: that size set explicitly keeps it, any other is ride-t's
    assert tr.resolve_features(TrackerConfig(input_size=320))[:2] == ("ride-p", 320)
    assert tr.resolve_features(TrackerConfig(input_size=480))[:2] == ("ride-t", 480)
    assert tr.resolve_features(TrackerConfig(input_size=0))[:2] == ("ride-t", None)  # native
    assert tr.resolve_features(TrackerConfig(features="ride-p", input_size=0))[:2] == (
        "ride-p",
        None,
    )
    # the report's note says the network and size that are used
    note = tr.resolve_features(TrackerConfig())[2]
    assert note.startswith("auto: ride-p") and note.endswith("at 320 px input on the CPU")
    assert tr.resolve_features(preset("native"))[2].endswith("at full size on the CPU")
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: True)
    assert tr.resolve_features(TrackerConfig())[:2] == ("ride", None)  # GPU: full size
    assert tr.resolve_features(TrackerConfig())[2].endswith("at full size on the GPU")
    assert tr.resolve_features(TrackerConfig(features="ride-t"))[:2] == ("ride-t", None)


def test_a_pnp_that_misses_within_its_budget_is_retried_before_tracking_is_lost(
    tmp_path, monkeypatch
):
    from ride_vo import tracker as trk

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    real = trk.geo.pnp_pose
    budgets = []

    def unlucky(*args, **kw):  # RANSAC that finds nothing within the normal budget
        budget = args[5]
        budgets.append(budget)
        res = real(*args, **kw)
        if budget <= 1000:
            res = trk.geo.PnPResult(True, res.T_cr, np.zeros_like(res.inliers))
        return res

    monkeypatch.setattr(trk.geo, "pnp_pose", unlucky)
    cfg = TrackerConfig(features="orb", record=False)
    res = track(open_sequence(root), cfg, tmp_path / "retried")
    s = res.summary
    assert s["n_segments"] == 1 and s["tracking_losses"] == 0 and s["frames_posed"] == 4
    assert s["pnp_retries"] == 3 and budgets.count(cfg.pnp_retry_iters) == 3
    # without the retry, every frame after the first is lost
    res = track(open_sequence(root), replace(cfg, pnp_retry_iters=0), tmp_path / "no_retry")
    assert res.summary["pnp_retries"] == 0 and res.summary["tracking_losses"] >= 1


def test_keyframes_beyond_recovery_drop_their_descriptors(tmp_path):
    root, _ = make_sequence(tmp_path / "seq", n_frames=10)
    cfg = TrackerConfig(features="sift", max_keypoints=800, record=False, recover_keyframes=1)
    cfg = replace(cfg, kf_max_translation_ratio=0.0)  # a keyframe on every frame
    res = track(open_sequence(root), cfg, tmp_path / "out")
    kfs = res.keyframes
    assert len(kfs) > 3
    keep = cfg.recover_keyframes + 1
    for k in kfs[:-keep]:  # never matched again: descriptors dropped, the rest kept
        assert k.retired and k.features.descriptors.shape == (0, 128)
        assert len(k.features.keypoints) == len(k.landmark) == len(k.points_cam) > 0
    for k in kfs[-keep:]:
        assert not k.retired and len(k.features.descriptors) == len(k.features.keypoints)
    assert res.summary["frames_posed"] == 10


def test_window_tolerance_reaches_the_refinement_and_its_iterations_are_reported(
    tmp_path, monkeypatch
):
    import ride_vo.graph as graph

    root, _ = make_sequence(tmp_path / "seq", n_frames=12, step_mm=3.0)
    seen: list[float] = []
    real = graph.refine_window

    def spy(*a, **k):
        seen.append(k["cfg"].relative_error_tol)
        return real(*a, **k)

    monkeypatch.setattr(graph, "refine_window", spy)
    runs = {}
    for tol in (1e-3, 0.5):
        cfg = TrackerConfig(features="orb", record=False, ba_relative_error_tol=tol)
        runs[tol] = track(open_sequence(root), cfg, tmp_path / f"o{tol}").summary["refinement"]
    assert TrackerConfig().ba_relative_error_tol == 1e-3
    assert set(seen) == {1e-3, 0.5}
    default, loose = runs[1e-3], runs[0.5]
    assert default["windows"] >= 2 and default["windows"] == loose["windows"]
    assert 1 <= loose["mean_iterations"] < default["mean_iterations"] <= 10


def test_sgbm_scale_reaches_the_stereo_depth(tmp_path, monkeypatch):
    """``sgbm_scale`` is the scale SGBM runs at on keyframes (full size by default)."""
    import ride_vo.stereo_depth as sd

    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    seen: list[float] = []
    real = sd.sgbm_disparity

    def spy(left, right, fx, baseline_mm, cfg=None):
        seen.append(cfg.scale)
        return real(left, right, fx, baseline_mm, cfg)

    monkeypatch.setattr(sd, "sgbm_disparity", spy)
    for scale, out in ((1.0, "a"), (0.5, "b")):
        seen.clear()
        cfg = TrackerConfig(features="orb", record=False, sgbm_scale=scale)
        track(open_sequence(root), cfg, tmp_path / out)
        assert seen and set(seen) == {scale}


def test_trajectory_header_states_columns_unit_order_and_segments(tmp_path):
    """trajectory.txt says its columns, unit (read back as metres even under a *_mm name)
    and quaternion order; after tracking losses it says the segments do not connect."""
    import shutil

    from ride_vo.datasets.ground_truth import read_ground_truth

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out = tmp_path / "out"
    # no frame can reach this many inliers: every frame starts a new segment
    cfg = TrackerConfig(features="orb", record=False, min_inliers=100000)
    res = track(open_sequence(root), cfg, out)
    assert res.summary["n_segments"] == 4 and res.summary["tracking_losses"] == 3
    assert "xyzw" in res.summary["conventions"]["quaternions"]  # summary.json says its units
    head = [ln for ln in (out / outputs.TRAJECTORY).read_text().splitlines() if ln[:1] == "#"]
    assert "timestamp tx ty tz qx qy qz qw (unit: m; seconds; quaternion order xyzw" in head[1]
    assert head[2].startswith("# 4 segments (tracking was lost 3 times)")
    shutil.copy(out / outputs.TRAJECTORY, tmp_path / "est_mm.txt")
    assert not read_ground_truth(tmp_path / "est_mm.txt").unit_mm  # the header's unit wins


def test_track_checks_its_arguments(tmp_path):
    """The Python API refuses bad arguments with an InputError, before any output."""
    from ride_vo.errors import InputError

    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    seq = open_sequence(root)
    cfg = TrackerConfig(features="orb", record=False)
    (tmp_path / "afile").write_text("x")
    for kwargs, why in [
        ({"frames": range(1, 10)}, r"\[3, 4, 5\] outside the sequence's frames 0-2"),
        ({"frames": range(-2, 2)}, "outside"),
        ({"frames": [0, 1, 1]}, "must increase"),
        ({"frames": 4}, "expected a range or a list"),
        ({"frames": []}, "empty"),
        ({"frames": [0.0, 1.0]}, "must be integers"),
        ({"out_dir": None}, "out_dir must be a folder path"),
        ({"out_dir": tmp_path / "afile"}, "exists and is not a folder"),
        ({"config": "orb"}, "config must be a TrackerConfig or a dict"),
        ({"config": TrackerConfig(max_keypoints="a")}, "max_keypoints 'a' must be int"),
        ({"config": {"max_keypoints": "a"}}, "max_keypoints must be int"),
    ]:
        args = {"config": cfg, "out_dir": tmp_path / "out", **kwargs}
        with pytest.raises(InputError, match=why):
            track(seq, **args)
        assert not (tmp_path / "out").exists()
    # a path is opened as ride-vo run opens it
    res = track(str(root), cfg, tmp_path / "by_path", frames=[0, 2])
    assert res.summary["frames_processed"] == 2


def test_learned_only_settings_on_classical_features_are_said(tmp_path, caplog):
    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    cfg = TrackerConfig(features="orb", record=False, precision="int8", alignment="peak")
    with caplog.at_level("WARNING", logger="ride_vo"):
        res = track(open_sequence(root), cfg, tmp_path / "out")
    assert "precision int8 has no effect on orb" in caplog.text
    assert "alignment peak has no effect on orb" in caplog.text
    assert res.summary["features"]["model_file"] is None  # no network file runs for orb
