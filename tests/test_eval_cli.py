"""Each `ride-vo eval` action end to end on tiny generated inputs (classical features)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ride_vo.cli import main
from ride_vo.datasets.base import StereoCalibration
from ride_vo.datasets.calibration import write_calibration_yaml
from ride_vo.datasets.conventions import write_tum

W, H = 192, 144
K = np.array([[170.0, 0, 95.5], [0, 170.0, 71.5], [0, 0, 1]])
DEPTH = 80.0  # mm, a textured plane facing the camera
BASELINE = 4.0


def _texture(seed: int = 0, size=(H, W)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = sum(
        cv2.GaussianBlur(rng.standard_normal(size).astype(np.float32), (0, 0), s) * s
        for s in (6.0, 2.5, 1.2)
    )
    f = (f - f.mean()) / f.std()
    return np.clip(128 + 50 * np.tanh(f), 0, 255).astype(np.uint8)


def _plane_view(tex: np.ndarray, T_c0: np.ndarray) -> np.ndarray:
    """Image of the plane z = DEPTH (camera-0 frame, textured as camera 0 sees it) from a
    camera with x_c = R x_0 + t."""
    R, t = T_c0[:3, :3], T_c0[:3, 3]
    n = np.array([0, 0, 1.0])
    Hm = K @ (R + np.outer(t, n) / DEPTH) @ np.linalg.inv(K)
    return cv2.warpPerspective(tex, Hm, (W, H), borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
def stereo_seq(tmp_path_factory) -> Path:
    """A 5-frame stereo folder: the camera slides over a textured plane; groundtruth.txt."""
    root = tmp_path_factory.mktemp("seq")
    (root / "left").mkdir()
    (root / "right").mkdir()
    tex = _texture(size=(H * 2, W * 2))[H // 2 : H // 2 + H, W // 2 : W // 2 + W]
    poses = []
    for i in range(5):
        T_wc = np.eye(4)
        T_wc[:3, 3] = [1.5 * i, 0.7 * i, 0.3 * i * i]
        a = np.radians(2.0 * i)
        T_wc[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        poses.append(T_wc)
        T_c0 = np.linalg.inv(T_wc)
        S = np.eye(4)
        S[0, 3] = -BASELINE  # x_right = x_left + (-b, 0, 0)
        cv2.imwrite(str(root / "left" / f"frame_{i + 1:05d}.png"), _plane_view(tex, T_c0))
        cv2.imwrite(str(root / "right" / f"frame_{i + 1:05d}.png"), _plane_view(tex, S @ T_c0))
    calib = StereoCalibration(
        K, np.zeros(5), (W, H), K.copy(), np.zeros(5), np.eye(3), np.array([-BASELINE, 0, 0])
    )
    write_calibration_yaml(root / "endoscope_calibration.yaml", calib)
    write_tum(
        root / "groundtruth.txt",
        np.arange(5) * 0.2,
        np.array(poses),
        unit_mm=True,
        header="translation unit: mm; timestamp = (frame_index-1)*0.2 s",
    )
    return root


def _run(argv: list[str]) -> int:
    return main(["eval", *argv])


def test_eval_rotation_end_to_end(tmp_path):
    imgs = []
    for s in range(2):
        p = tmp_path / f"img{s}.png"
        cv2.imwrite(str(p), _texture(s))
        imgs.append(str(p))
    out = tmp_path / "rot"
    rc = _run(
        ["rotation", *imgs, "--angle-step", "90", "--features", "sift", "orb", "-o", str(out), "-q"]
    )
    assert rc == 0
    res = json.loads((out / "results.json").read_text())["results"]
    assert set(res) == {"sift:mnn", "orb:mnn"}
    # quarter turns are pixel-exact: SIFT matches almost perfectly
    assert res["sift:mnn"]["mma"]["3.0"] > 0.9
    assert len(res["sift:mnn"]["per_angle"]) == 4
    assert (out / "mma_per_angle.png").stat().st_size > 1000
    assert "| sift:mnn |" in (out / "results.md").read_text()


def test_eval_pose_stereo_and_rolled_temporal(stereo_seq, tmp_path):
    out = tmp_path / "stereo"
    rc = _run(["pose", str(stereo_seq), "--features", "sift", "--sift-ratio", "-o", str(out), "-q"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())["results"]
    assert set(res) == {"sift:mnn", "sift:ratio"}
    assert res["sift:mnn"]["n_pairs"] == 5
    for v in res.values():
        assert all(0.0 <= a <= 1.0 for a in v["auc"].values())
    assert (out / "pose_error_cdf.png").is_file()
    out2 = tmp_path / "temporal"
    rc = _run(
        [
            "pose",
            str(stereo_seq),
            "--pairs",
            "temporal",
            "--gaps",
            "1",
            "2",
            "--rolls",
            "0",
            "90",
            "--features",
            "sift",
            "-o",
            str(out2),
            "-q",
        ]
    )
    assert rc == 0
    r2 = json.loads((out2 / "results.json").read_text())["results"]["sift:mnn"]
    assert r2["n_pairs"] == (4 + 3) * 2
    assert set(r2["groups"]) == {
        "gap 1, roll 0",
        "gap 1, roll 90",
        "gap 2, roll 0",
        "gap 2, roll 90",
    }
    assert (out2 / "auc_by_roll.png").is_file() and (out2 / "auc_by_gap.png").is_file()
    md = (out2 / "results.md").read_text()
    assert "## Per group" in md and "gap 2, roll 90" in md
    assert "## AUC@10 by roll" in md and "| roll 0 | roll 90 |" in md


@pytest.mark.parametrize("kind", ["render", "warp"])
def test_eval_tracking_synthetic(tmp_path, kind):
    from ride_vo.eval.tracking import labels_xy, read_labels

    out = tmp_path / "trk"
    data = tmp_path / "super"
    rc = _run(
        [
            "tracking",
            "--synthetic",
            str(data),
            "--synthetic-kind",
            kind,
            "--synthetic-frames",
            "41",
            "--synthetic-size",
            "240x180",
            "--features",
            "sift",
            "-o",
            str(out),
            "-q",
        ]
    )
    assert rc == 0
    assert (data / "rgb" / "000040-left.png").is_file() and (data / "labels.pkl").is_file()
    labels = read_labels(data / "labels.pkl")
    assert list(labels) == ["000010", "000020", "000030", "000040"]
    res = json.loads((out / "results.json").read_text())["results"]["sift:mnn"]
    assert len(res["per_point"]) == 20
    if kind == "warp":  # an easy 2D deformation: matching must beat assuming no motion
        ref = labels_xy(labels["000010"])[0]
        moved = [np.linalg.norm(labels_xy(v)[0] - ref, axis=1) for v in list(labels.values())[1:]]
        still = float(np.nanmean(np.concatenate(moved))) / 180
        assert res["mean_error"] < 0.5 * still
    else:  # rendered 3D tissue: labels are exact projections, hidden ones marked missing
        first = labels_xy(labels["000010"])[1]
        assert first.all()
        assert res["mean_error"] is not None
    assert (out / "tracking_per_point.png").is_file()


def test_eval_traj_known_offset_from_files_folders_and_sequence(stereo_seq, tmp_path):
    from ride_vo.datasets.ground_truth import read_ground_truth

    gt = read_ground_truth(stereo_seq / "groundtruth.txt")
    est = gt.T_wc.copy()
    est[:, 1, 3] += 3.0  # 3 mm off along y
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    write_tum(run_dir / "trajectory.txt", gt.timestamps, est)  # metres, as `ride-vo run` writes
    out = tmp_path / "traj"
    # a run output folder against a sequence folder holding ground truth
    rc = _run(["traj", str(run_dir), str(stereo_seq), "--align", "none", "-o", str(out)])
    assert rc == 0
    r = json.loads((out / "results.json").read_text())
    assert r["ate_mm"]["rmse"] == pytest.approx(3.0, abs=1e-5)
    assert r["n_poses"] == 5
    # SE(3) alignment removes the offset; TUM files on both sides
    rc = _run(
        [
            "traj",
            str(run_dir / "trajectory.txt"),
            str(stereo_seq / "groundtruth.txt"),
            "-o",
            str(out),
        ]
    )
    assert rc == 0
    assert json.loads((out / "results.json").read_text())["ate_mm"]["rmse"] == pytest.approx(
        0.0, abs=1e-5
    )
    assert (out / "trajectory.png").stat().st_size > 1000


def test_eval_bad_input_is_one_line_error(tmp_path, capsys):
    rc = _run(
        ["traj", str(tmp_path / "missing.txt"), str(tmp_path / "gt.txt"), "-o", str(tmp_path / "o")]
    )
    assert rc != 0
    err = capsys.readouterr().err
    assert "missing.txt" in err and "Traceback" not in err
    rc = _run(
        [
            "rotation",
            str(tmp_path / "nope.png"),
            "--features",
            "sift",
            "-o",
            str(tmp_path / "o"),
            "-q",
        ]
    )
    assert rc != 0
    capsys.readouterr()
    for bad, why in [
        (["--count", "0"], "--count 0: need at least 1"),
        (["--angle-step", "0"], "--angle-step 0.0: must be positive"),
    ]:
        rc = _run(["rotation", str(tmp_path), *bad, "--features", "sift", "-q"])
        err = capsys.readouterr().err
        assert rc == 2 and why in err and "Traceback" not in err, err


def test_method_lists_and_missing_model_message(tmp_path, monkeypatch, capsys):
    from ride_vo.errors import InputError
    from ride_vo.eval.methods import expand_methods, parse_methods

    labels = [
        m.label
        for m in expand_methods(["sift", "orb", "ride-t"], ["mnn", "dual_softmax"], sift_ratio=True)
    ]
    assert labels == [
        "sift:mnn",
        "sift:dual_softmax",
        "sift:ratio",
        "orb:mnn",
        "ride-t:mnn",
        "ride-t:dual_softmax",
    ]  # no dual-softmax on binary ORB descriptors
    with pytest.raises(InputError, match="unknown matcher"):
        parse_methods(["sift:nearest"])
    # a learned extractor without its model file: one clear line, non-zero exit
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path / "no-models"))
    p = tmp_path / "img.png"
    cv2.imwrite(str(p), _texture())
    rc = _run(["rotation", str(p), "--features", "ride-t", "-o", str(tmp_path / "o"), "-q"])
    assert rc != 0
    err = capsys.readouterr().err
    assert "ride-t.onnx" in err and "Traceback" not in err


def test_matcher_options_reach_the_matcher():
    """Identical descriptors pass dual-softmax at the defaults; a hot temperature or plain
    cosines (descriptor_scale=1) keep nothing: the options must reach ride_vo.matching."""
    from ride_vo.eval.methods import Method
    from ride_vo.features.base import Features

    rng = np.random.default_rng(0)
    d = rng.standard_normal((2000, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    f = Features(
        np.zeros((2000, 2), np.float32),
        np.ones(2000, np.float32),
        d,
        np.full(2000, np.nan, np.float32),
        (10, 10),
    )
    m = Method("sift", "dual_softmax")
    idx = m.match(f, f)  # defaults: t = 0.1 on SiLK-scaled (1.41 x) descriptors
    assert len(idx) == 2000 and (idx[:, 0] == idx[:, 1]).all()
    m.match_options = {"dual_softmax": {"temperature": 1.0}}
    assert len(m.match(f, f)) == 0  # a hot softmax: nothing reaches P > 0.9
    m.match_options = {"dual_softmax": {"temperature": 0.1, "descriptor_scale": 1.0}}
    assert len(m.match(f, f)) == 0  # plain cosines at t = 0.1 cannot pass with 2000 rows


def test_nms_radius_reaches_the_learned_extractors_only(tmp_path, capsys):
    """--nms-radius (the tracker's keypoint selection) on the learned methods, not on SIFT;
    a negative radius is a one-line input error."""
    import argparse

    from ride_vo.commands.eval import _learned_options
    from ride_vo.eval.methods import expand_methods

    args = argparse.Namespace(alignment=["argmax"], input_size=320, nms_radius=2, threads=1)
    ms = _learned_options(
        expand_methods(["ride-t", "sift"], ["mnn"], False, max_keypoints=50), args
    )
    by = {m.name: m for m in ms}
    assert by["ride-t"].extractor().nms_radius == 2
    assert "nms_radius" not in by["sift"].options
    # the radius changes the selection: no two kept keypoints within 2 px of each other
    f = by["ride-t"].extractor()(cv2.resize(_texture(0), (320, 240)))
    d = np.abs(f.keypoints[:, None, :] - f.keypoints[None, :, :]).max(axis=2)
    np.fill_diagonal(d, np.inf)
    assert len(f.keypoints) > 10 and d.min() > 2
    p = tmp_path / "img.png"
    cv2.imwrite(str(p), _texture())
    rc = _run(["rotation", str(p), "--features", "ride-t", "--nms-radius", "-1", "-q"])
    err = capsys.readouterr().err
    assert rc != 0 and "--nms-radius -1" in err and "Traceback" not in err


def test_subpixel_reaches_the_learned_extractors_only():
    """--subpixel (the tracker's sub-pixel keypoints) on the learned methods, not on SIFT:
    the same keypoints as without it, moved by less than a network pixel, some off the grid."""
    import argparse

    from ride_vo.commands.eval import _learned_options, _match_desc
    from ride_vo.eval.methods import expand_methods

    def methods(subpixel):
        args = argparse.Namespace(
            alignment=["argmax"], input_size=320, subpixel=subpixel, threads=1
        )
        return {m.name: m for m in _learned_options(
            expand_methods(["ride-t", "sift"], ["mnn"], False, max_keypoints=50), args
        )}  # fmt: skip

    on, off = methods(True), methods(False)
    assert on["ride-t"].extractor().subpixel and not off["ride-t"].extractor().subpixel
    assert "subpixel" not in on["sift"].options
    img = cv2.resize(_texture(0), (320, 240))
    a, b = off["ride-t"].extractor()(img), on["ride-t"].extractor()(img)
    assert len(a.keypoints) == len(b.keypoints) > 10
    shift = np.abs(b.keypoints - a.keypoints)
    assert shift.max() <= 0.5 + 1e-6 and (shift > 1e-3).any()
    args = argparse.Namespace(
        max_keypoints=50, ratio=None, ds_temperature=None, ds_threshold=None, subpixel=True
    )
    assert "sub-pixel keypoints" in _match_desc(args)


def test_input_scale_keeps_one_content_scale_across_canvas_sizes(tmp_path, capsys):
    """--input-scale resizes every image by one factor (a rolled copy on its grown canvas
    keeps the source's scale, where --input-size shrinks it); on the source image it is the
    same network input as the matching --input-size. Both options at once, or a scale out
    of range, is a one-line input error."""
    import argparse

    from ride_vo.commands.eval import _learned_options
    from ride_vo.eval.methods import expand_methods
    from ride_vo.features.ride import net_input_size

    assert net_input_size((640, 512), None, 0.5) == (320, 256) == net_input_size((640, 512), 320)
    assert net_input_size((815, 815), None, 0.5) == (408, 408)  # a 45-degree roll's canvas
    assert net_input_size((815, 815), 320) == (320, 320)

    def extractor(**opts):
        args = argparse.Namespace(alignment=["argmax"], nms_radius=2, threads=1, **opts)
        (m,) = _learned_options(expand_methods(["ride-t"], ["mnn"], False, max_keypoints=200), args)
        return m.extractor()

    img = cv2.resize(_texture(0), (640, 480))
    by_scale = extractor(input_size=None, input_scale=0.5)
    assert by_scale.input_scale == 0.5 and by_scale.input_size is None
    a, b = by_scale(img), extractor(input_size=320, input_scale=None)(img)
    assert len(a.keypoints) > 10
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    p = tmp_path / "img.png"
    cv2.imwrite(str(p), _texture())
    for bad, what in (
        (["--input-size", "320", "--input-scale", "0.5"], "give one of the two"),
        (["--input-scale", "9"], "--input-scale 9"),
    ):
        rc = _run(["rotation", str(p), "--features", "ride-t", *bad, "-q"])
        err = capsys.readouterr().err
        assert rc != 0 and what in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, why",
    [
        (["traj", "{gt}", "{gt}", "--max-diff", "-1"], "--max-diff -1.0: must be positive"),
        (["traj", "{gt}", "{gt}", "--max-diff", "nan"], "--max-diff nan: must be positive"),
        (["traj", "{gt}", "{gt}", "--max-diff", "inf"], "--max-diff inf: must be positive"),
        (["traj", "{gt}", "{gt}", "--rpe-delta", "0"], "--rpe-delta 0: must be >= 1 (frames)"),
        (["traj", "{gt}", "{gt}", "--rpe-delta", "-1"], "--rpe-delta -1: must be >= 1"),
        (["rotation", "{seq}", "--eps", "-1"], "--eps -1.0: must be positive and finite"),
        (["rotation", "{seq}", "--eps", "3", "nan"], "--eps nan: must be positive"),
        (["rotation", "{seq}", "--angle-step", "nan"], "--angle-step nan: must be positive"),
        (["rotation", "{seq}", "--angle-step", "400"], "--angle-step 400.0: must be below 360"),
        (["rotation", "{seq}", "--angle-step", "360"], "--angle-step 360.0: must be below 360"),
        (["rotation", "{seq}", "--ds-threshold", "5"], "--ds-threshold 5.0: must be in [0, 1)"),
        (["rotation", "{seq}", "--ds-threshold", "-0.5"], "--ds-threshold -0.5: must be in"),
        (["rotation", "{seq}", "--ds-temperature", "inf"], "--ds-temperature inf: must be"),
        (["rotation", "{seq}", "--ratio", "nan"], "--ratio nan: must be in (0, 1]"),
        (["rotation", "{seq}", "--max-keypoints", "0"], "--max-keypoints 0: must be >= 1"),
        (["rotation", "{seq}", "--threads", "0"], "--threads 0: must be >= 1"),
        (["pose", "{seq}", "--thresholds", "-5"], "--thresholds -5.0: must be positive"),
        (["pose", "{seq}", "--thresholds", "5", "inf"], "--thresholds inf: must be positive"),
        (["pose", "{seq}", "--ransac-px", "-1"], "--ransac-px -1.0: must be positive"),
        (["pose", "{seq}", "--ransac-px", "nan"], "--ransac-px nan: must be positive"),
        (["pose", "{seq}", "--step", "0"], "--step 0: must be >= 1"),
        (["pose", "{seq}", "--every", "0"], "--every 0: must be >= 1"),
        (["pose", "{seq}", "--gaps", "1", "0"], "--gaps 0: must be >= 1"),
        (["pose", "{seq}", "--rolls", "inf"], "--rolls inf: must be a finite angle"),
        (["pose", "{seq}", "--size", "0x5"], "--size 0x5: must be at least 16x16"),
        (["pose", "{seq}", "--size", "big"], "--size 'big': want WxH"),
        (["tracking", "--synthetic", "{tmp}/syn", "--synthetic-size", "0x0"], "at least 16x16"),
        (
            [
                "tracking",
                "--synthetic",
                "{tmp}/syn",
                "--synthetic-size=0x0",
                "--synthetic-kind=warp",
            ],
            "--synthetic-size 0x0: must be at least 16x16",
        ),
        (
            [
                "tracking",
                "--synthetic",
                "{tmp}/syn",
                "--synthetic-size=1x1",
                "--synthetic-kind=warp",
            ],
            "--synthetic-size 1x1: must be at least 16x16",
        ),
        (
            ["tracking", "--synthetic", "{tmp}/syn", "--synthetic-size=-64x48"],
            "--synthetic-size -64x48: must be at least 16x16",
        ),
        (["tracking", "--synthetic", "{tmp}/syn", "--seed", "-1"], "--seed -1: must be >= 0"),
        (
            ["tracking", "--synthetic", "{tmp}/syn", "--synthetic-frames", "5"],
            "--synthetic-frames 5: need at least 21",
        ),
        (["tracking", "{tmp}/nonexist"], "nonexist: no such folder"),
        (["tracking", "{gt}"], "groundtruth.txt: not a folder"),
    ],
)
def test_eval_bad_option_values_exit_2_before_anything_is_written(
    stereo_seq, tmp_path, capsys, argv, why
):
    """Each bad option value: exit 2, one line naming the option and what is allowed, no
    traceback, and nothing read or written (no output folder, no --synthetic sequence)."""
    argv = [a.format(seq=stereo_seq, gt=stereo_seq / "groundtruth.txt", tmp=tmp_path) for a in argv]
    rc = _run([*argv, "-o", str(tmp_path / "o")] + (["-q"] if argv[0] != "traj" else []))
    err = capsys.readouterr().err
    assert rc == 2 and why in err and "Traceback" not in err, err
    assert err.strip().count("\n") == 0 and err.startswith("ride-vo eval: error: "), err
    assert not any(tmp_path.iterdir())


def _labels_folder(root: Path, obj) -> Path:
    import pickle

    root.mkdir()
    (root / "labels.pkl").write_bytes(pickle.dumps(obj))
    return root


@pytest.mark.parametrize(
    "labels, why",
    [
        ({"a": np.ones((3, 3)), "000010": np.ones((3, 3))}, "label key 'a' is not a frame number"),
        ({"0": "abc", "10": np.ones((3, 3))}, "labels of frame '0' are not numbers ('abc')"),
        ({"10": np.ones((3, 3))}, "only one labelled frame; tracking needs at least two"),
        (
            {"10": np.c_[np.full((3, 2), 20.0), np.zeros(3)], "20": np.full((3, 3), 20.0)},
            "no valid labels to score",
        ),  # w = 0 everywhere in the reference frame
        ({"10": np.ones((3, 3)), "20": np.ones((4, 3))}, "frame '20' has 4 labelled points"),
    ],
)
def test_eval_tracking_bad_labels_name_the_file_and_entry(tmp_path, capsys, labels, why):
    data = _labels_folder(tmp_path / "super", labels)
    rc = _run(["tracking", str(data), "--features", "sift", "-o", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "labels.pkl: " in err and why in err and "Traceback" not in err, err


def test_plot_tracking_without_a_score_says_n_a(tmp_path):
    from ride_vo.eval.report import plot_tracking

    res = {"sift:mnn": {"mean_error": None, "per_point": [float("nan")] * 3}}
    plot_tracking(res, tmp_path / "p.png")
    assert (tmp_path / "p.png").is_file()


def test_eval_traj_names_the_empty_file_by_its_role(stereo_seq, tmp_path, capsys):
    empty = tmp_path / "EMPTY.txt"
    empty.write_text("")
    gt = str(stereo_seq / "groundtruth.txt")
    for argv, why in (
        ([str(empty), gt], f"estimate {empty}: no poses"),
        ([gt, str(empty)], f"ground truth {empty}: no poses"),
        ([str(tmp_path / "nope.txt"), gt], "estimate "),
    ):
        rc = _run(["traj", *argv, "-o", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2 and why in err and "Traceback" not in err, err


@pytest.mark.parametrize(
    "argv, why",
    [
        (["rotation", "--frames", "3-1"], "--frames 3-1: range 3-1 is reversed"),
        (["pose", "--frames", "1,4-2"], "--frames 1,4-2: range 4-2 is reversed"),
        (
            ["pose", "--pairs", "keyframe"],
            "no keyframe pairs in frames all: keyframe pairs need per-frame depth and poses: "
            "0 of 5 frames have depth",
        ),
        (
            ["pose", "--pairs", "temporal", "--gaps", "9"],
            "no temporal pairs in frames all: 5 of 5 frames have a ground-truth pose; a pair "
            "needs two posed frames --gaps 9 apart",
        ),
    ],
)
def test_eval_frames_and_pairs_say_what_is_wrong(stereo_seq, tmp_path, capsys, argv, why):
    action, *rest = argv
    rc = _run([action, str(stereo_seq), *rest, "--features", "sift", "-o", str(tmp_path), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and why in err and "Traceback" not in err, err


@pytest.mark.parametrize("action", ["pose", "rotation"])
@pytest.mark.parametrize("stop, rc", [("KeyboardInterrupt", 130), ("Terminated", 143)])
def test_eval_stopped_keeps_the_finished_methods(
    stereo_seq, tmp_path, monkeypatch, capsys, action, stop, rc
):
    """Ctrl-C (KeyboardInterrupt) or SIGTERM (the CLI raises Terminated in the main thread)
    in the middle of the second method: exit 130 / 143, and results.json / results.md keep
    the first method complete, the second over the pairs it finished (marked partial) and
    name the third as not run."""
    from ride_vo import cli
    from ride_vo.eval.methods import Method

    calls = {"sift": 0}
    extract = Method.extract

    def stopping(self, image):
        if self.name == "sift":
            calls["sift"] += 1
            if calls["sift"] == 3:  # the second pair of sift: its first is done
                raise getattr(cli, stop, KeyboardInterrupt)()
        return extract(self, image)

    monkeypatch.setattr(Method, "extract", stopping)
    out = tmp_path / "o"
    extra = ["--angle-step", "90"] if action == "rotation" else []
    rc_got = _run([action, str(stereo_seq), *extra, "--features", "orb", "sift", "akaze",
                   "-o", str(out), "-q"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc_got == rc and "Traceback" not in err, err
    r = json.loads((out / "results.json").read_text())
    assert r["status"] == "interrupted"
    assert r["stopped_by"] == ("SIGTERM" if rc == 143 else "Ctrl-C (SIGINT)")
    assert r["finished"] == ["orb:mnn"] and r["partial"] == {"sift:mnn": 1}
    assert r["not_run"] == ["akaze:mnn"]
    full = 5 if action == "pose" else 5 * 4  # 5 frames (x 4 angles)
    assert r["results"]["orb:mnn"]["complete"] and len(r["results"]["orb:mnn"]["pairs"]) == full
    assert not r["results"]["sift:mnn"]["complete"]
    assert len(r["results"]["sift:mnn"]["pairs"]) == 1
    md = (out / "results.md").read_text()
    assert "**status: interrupted**" in md and "| sift:mnn (partial) |" in md
    assert "not run: akaze:mnn" in md


def test_eval_sigterm_mid_run_keeps_what_was_done(tmp_path):
    """A real SIGTERM (`timeout`, batch schedulers) once the first pairs are done: exit 143,
    no traceback, results.json status interrupted with the pairs measured so far."""
    import os
    import re
    import signal
    import subprocess
    import sys
    import threading
    import time

    img = tmp_path / "big.png"
    cv2.imwrite(str(img), cv2.resize(_texture(3), (480, 360)))
    out = tmp_path / "o"
    argv = ["eval", "rotation", str(img), "--angle-step", "1", "--features", "orb", "sift",
            "-o", str(out)]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "RIDE_VO_MODEL_DIR"}
    proc = subprocess.Popen([sys.executable, "-m", "ride_vo", *argv], env=env, cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    err = bytearray()

    def read() -> None:
        while chunk := os.read(proc.stderr.fileno(), 4096):
            err.extend(chunk)

    reader = threading.Thread(target=read)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not re.search(rb"\| *[1-9]\d*/\d+ ", bytes(err)):  # the bar: some pairs done
            assert proc.poll() is None, bytes(err).decode()
            assert time.monotonic() < deadline, "no pair done within 120 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    finally:
        proc.kill()
        reader.join()
    text = bytes(err).decode()
    assert proc.returncode == 143 and "Traceback" not in text, text
    assert text.strip().splitlines()[-1] == "ride-vo eval: terminated (SIGTERM)", text
    r = json.loads((out / "results.json").read_text())
    assert r["status"] == "interrupted" and r["stopped_by"] == "SIGTERM"
    assert sum(len(v["pairs"]) for v in r["results"].values()) >= 1
    assert (out / "results.md").is_file()


def _break_frame(seq: Path, tmp: Path, frames=(3,)) -> Path:
    """A copy of ``seq`` with the left image of each of ``frames`` truncated to 200 bytes."""
    import shutil

    d = tmp / "broken"
    shutil.copytree(seq, d)
    for n in frames:
        p = d / "left" / f"frame_{n:05d}.png"
        p.write_bytes(p.read_bytes()[:200])
    return d


@pytest.mark.parametrize(
    "argv, pairs, lost",
    [
        (["pose"], 4, ["stereo-3"]),
        (["pose", "--pairs", "temporal", "--gaps", "1", "2"], 3, ["gap1-2-3", "gap1-3-4",
                                                                  "gap2-1-3", "gap2-3-5"]),
        (["rotation", "--angle-step", "90"], 4 * 4, None),
    ],
)  # fmt: skip
def test_eval_a_corrupt_frame_is_skipped_and_recorded(
    stereo_seq, tmp_path, capsys, argv, pairs, lost
):
    """One truncated left image: the pairs that need it are left out and listed, the rest
    is evaluated (exit 0); the README's promise for a single unreadable frame."""
    seq = _break_frame(stereo_seq, tmp_path)
    out = tmp_path / "o"
    rc = _run([argv[0], str(seq), *argv[1:], "--features", "orb", "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 0, err
    r = json.loads((out / "results.json").read_text())
    assert r["status"] == "complete"
    assert [s["frame"] for s in r["skipped_frames"]] == [3]
    assert "frame_00003.png" in r["skipped_frames"][0]["reason"]
    assert len(r["results"]["orb:mnn"]["pairs"]) == pairs
    if lost is not None:
        assert r["skipped_pairs"] == lost
    assert "unreadable frames skipped: 1" in (out / "results.md").read_text()


@pytest.mark.parametrize("action", ["pose", "rotation"])
def test_eval_nothing_readable_is_one_line_error(stereo_seq, tmp_path, capsys, action):
    """Every frame asked for is unreadable: exit 2 and one line naming the first one."""
    seq = _break_frame(stereo_seq, tmp_path, frames=(2, 3))
    argv = [action, str(seq), "--frames", "2-3", "--features", "orb", "-o", str(tmp_path / "o")]
    rc = _run([*argv, "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("ride-vo eval: error: ") and "frame_00002.png" in last, err
    assert ("all 2 frames unreadable" if action == "pose" else "none of the 2 frames") in last


@pytest.mark.parametrize(
    "case, words",
    [
        ("disjoint", ["only 0 poses share timestamps", "100.000..100.800 s", "0.000..0.800 s"]),
        ("rpe-delta", ["--rpe-delta", "only 5 poses", "4 or less"]),
        ("run folder", ["estimate", "without trajectory.txt"]),
        ("other folder", ["estimate", "no trajectory.txt in it"]),
    ],
)
def test_eval_traj_says_why_it_cannot_score(stereo_seq, tmp_path, capsys, case, words):
    """No common timestamps (both time ranges named), an RPE step longer than the
    trajectory, a run folder without trajectory.txt: exit 2, one line each."""
    from ride_vo.datasets.ground_truth import read_ground_truth

    gt_file = stereo_seq / "groundtruth.txt"
    gt = read_ground_truth(gt_file)
    late = tmp_path / "late.txt"
    write_tum(late, gt.timestamps + 100.0, gt.T_wc, unit_mm=True)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "summary.json").write_text("{}\n")
    argv = {
        "disjoint": [late, gt_file],
        "rpe-delta": [gt_file, gt_file, "--rpe-delta", "5"],
        "run folder": [run_dir, gt_file],
        "other folder": [tmp_path, gt_file],
    }[case]
    rc = _run(["traj", *map(str, argv), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, err
    assert err.startswith("ride-vo eval: error: ") and err.count("\n") == 1, err
    for w in words:
        assert w in err, err
