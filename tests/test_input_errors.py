"""Bad inputs a user can give: each is one line naming the file or setting and a non-zero
exit, never a traceback (the last-resort handler's 'internal error' included)."""

from __future__ import annotations

import json
import logging

import pytest
from tracker_scene import make_sequence

from ride_vo.cli import main
from ride_vo.datasets import open_sequence
from ride_vo.datasets.conventions import read_tum
from ride_vo.datasets.scared import read_frame_data
from ride_vo.datasets.stereo_folder import read_folder_fps, read_times
from ride_vo.errors import InputError, read_text
from ride_vo.tracking.config import TrackerConfig, load_config

PNG_BYTES = b"\x89PNG\r\n\x1a\n" + bytes(range(256))


def _one_line_error(capsys, rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and "internal error" not in err, err
    for n in needles:
        assert n in err, err
    return err


def test_read_text_names_a_binary_file(tmp_path):
    p = tmp_path / "x.txt"
    p.write_bytes(PNG_BYTES)
    with pytest.raises(InputError, match=r"x.txt: not a text TUM file \(byte 0x89 at offset 0"):
        read_text(p, "TUM file")
    p.write_text("plain é\n", encoding="utf-8")
    assert read_text(p) == "plain é\n"


def test_config_files_binary_or_with_a_bad_preset(tmp_path):
    p = tmp_path / "c.json"
    p.write_bytes(PNG_BYTES)
    with pytest.raises(InputError, match="not a text config file"):
        load_config(p)
    p.write_text('{"preset": [1]}')
    with pytest.raises(InputError, match="unknown tracker preset"):
        load_config(p)


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"max_depth_mm": float("nan")}, "max_depth_mm nan must be a finite number"),
        ({"ratio": float("inf")}, "ratio inf must be a finite number"),
        ({"max_keypoints": 99_999_999_999}, "max_keypoints 99999999999 is too large"),
        ({"sgbm_scale": 0.001}, "sgbm_scale 0.001 must be in [0.125, 1]"),
        ({"sgbm_scale": 0.0}, "sgbm_scale 0.0 must be in [0.125, 1]"),
    ],
)
def test_tracker_settings_out_of_range(settings, message):
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")):
        TrackerConfig.from_dict(settings)
    assert TrackerConfig.from_dict({"sgbm_scale": 0.5}).sgbm_scale == 0.5


def test_tum_files_that_are_binary_not_finite_or_without_rotation(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_bytes(PNG_BYTES)
    with pytest.raises(InputError, match="not a text TUM trajectory"):
        read_tum(p)
    p.write_text("0 0 0 0 nan 0 0 1\n")
    with pytest.raises(InputError, match=r"gt.txt:1: a value that is not finite"):
        read_tum(p)
    p.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"gt.txt:2: the quaternion \(qx qy qz qw\) has zero"):
        read_tum(p)


def test_times_and_fps_files(tmp_path):
    p = tmp_path / "times.txt"
    p.write_bytes(PNG_BYTES)
    with pytest.raises(InputError, match="not a text times file"):
        read_times(p, 2)
    p.write_text("0.0\nnan\n")
    with pytest.raises(InputError, match=r"times.txt:2: not a finite timestamp"):
        read_times(p, 2)
    (tmp_path / "fps.txt").write_text("-5\n")
    with pytest.raises(InputError, match="fps.txt: frame rate -5.0 must be a positive number"):
        read_folder_fps(tmp_path)


def test_calibration_with_a_stereo_entry_that_is_not_a_mapping(tmp_path):
    from ride_vo.datasets.calibration import calibration_from_dict

    K = [[500, 0, 160], [0, 500, 128], [0, 0, 1]]
    with pytest.raises(InputError, match="'stereo' must be a mapping with 'R' and 'T'"):
        calibration_from_dict({"left": {"K": K}, "right": {"K": K}, "stereo": "x"})


def test_scared_frame_data_that_is_a_list():
    with pytest.raises(InputError, match="not a SCARED frame_data file"):
        read_frame_data([1], name="frame_data000000.json")


def test_right_images_that_do_not_pair_by_name_are_warned_about(tmp_path, caplog):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    with caplog.at_level(logging.WARNING, logger="ride_vo"):
        open_sequence(root)
    assert "frame numbers disagree" not in caplog.text
    right = sorted((root / "right").iterdir())
    right[1].rename(right[1].with_name("zzz" + right[1].suffix))
    with caplog.at_level(logging.WARNING, logger="ride_vo"):
        open_sequence(root)
    assert "pair by order, but their frame numbers disagree from pair 1 on" in caplog.text


def test_bench_run_refuses_an_unknown_setting_without_against(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    rc = main(["bench", "run", str(root), "--frames", "0:3", "--features", "orb",
               "--set", "foo=1", "-o", str(tmp_path / "b.json")])  # fmt: skip
    _one_line_error(capsys, rc, "unknown key(s) foo")
    assert not (tmp_path / "b.json").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--sizes", "abc"], "size 'abc': expected WxH"),
        (["--sizes", "0x0"], "width and height must be >= 16 px"),
        (["--reps", "0"], "0: must be at least 1"),
        (["--mma-frames", "abc"], "expected a comma list of ints"),
        (["--mma-angles", "nan"], "expected finite floats"),
    ],
)
def test_bench_extract_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse: usage + one line
        main(["bench", "extract", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_synth_refuses_a_negative_seed(tmp_path, capsys):
    rc = main(["synth", str(tmp_path / "s"), "--seed", "-1", "--frames", "2", "-q"])
    _one_line_error(capsys, rc, "--seed -1: must be at least 0")
    assert not (tmp_path / "s").exists()


def test_run_with_a_binary_ground_truth_file(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    gt = tmp_path / "gt.txt"
    gt.write_bytes(PNG_BYTES)
    rc = main(["run", str(root), "--features", "orb", "--frames", "0:3", "--no-record", "-q",
               "--ground-truth", str(gt), "-o", str(tmp_path / "out")])  # fmt: skip
    _one_line_error(capsys, rc, "not a text TUM trajectory")


def test_synth_never_mixes_a_new_sequence_with_old_files(tmp_path, capsys):
    out = tmp_path / "s"
    args = ["synth", str(out), "--frames", "2", "--size", "48x40", "-q"]
    assert main([*args, "--jpeg"]) == 0
    assert sorted(p.suffix for p in (out / "left").iterdir()) == [".jpg", ".jpg"]
    _one_line_error(capsys, main(args), "the folder is not empty", "add --overwrite")
    assert main([*args, "--overwrite"]) == 0  # the earlier sequence replaced, not mixed
    assert sorted(p.suffix for p in (out / "left").iterdir()) == [".png", ".png"]
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    _one_line_error(capsys, main(["synth", str(other), "--frames", "2", "-q"]), "not empty")
    rc = main(["synth", str(other), "--frames", "2", "-q", "--overwrite"])
    _one_line_error(capsys, rc, "holds notes.txt: not removing it")
    assert (other / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("flag", ["-o", "--markdown"])
def test_bench_run_checks_its_outputs_before_running(flag, tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rc = main(["bench", "run", str(root), "--frames", "0:3", "--features", "orb",
               flag, str(blocker / "b.json")])  # fmt: skip
    _one_line_error(capsys, rc, f"bench run: {flag} {blocker / 'b.json'}: cannot write there")
    rc = main(
        ["bench", "run", str(root), "--frames", "0:3", "--features", "orb", flag, str(tmp_path)]
    )
    _one_line_error(capsys, rc, "cannot write there (is a folder)")


@pytest.mark.parametrize("spec", ["-3:", "0:-1", "-5:-2"])
def test_negative_frame_numbers_are_refused_not_clamped(spec):
    from ride_vo.tracking.config import parse_frames

    with pytest.raises(
        InputError, match=r"0-based frame numbers \(not negative; this sequence has frames 0..9\)"
    ):
        parse_frames(spec, 10)
    assert parse_frames("3:", 10) == range(3, 10)


def test_images_too_small_for_stereo_depth_stop_with_the_reason(tmp_path, capsys):
    from ride_vo.stereo_depth import StereoConfig, size_problem

    assert size_problem((256, 200), 220.0, 4.0, StereoConfig()) is None
    why = size_problem((40, 30), 220.0, 4.0, StereoConfig(min_depth_mm=20.0))
    assert why.startswith("40x30 images are too small for stereo depth: SGBM searches 48")
    assert "(20x15 at sgbm_scale 0.5)" in size_problem(
        (40, 30), 220.0, 4.0, StereoConfig(scale=0.5)
    )
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    rc = main(["run", str(root), "--features", "orb", "--frames", "0:3", "--no-record", "-q",
               "--set", "min_depth_mm=2", "-o", str(tmp_path / "out")])  # fmt: skip
    _one_line_error(capsys, rc, "are too small for stereo depth", "needs more than")


def test_run_outputs_never_go_into_the_input_folder(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    for out in (root, root / "left", root / "left" / "x"):
        rc = main(["run", str(root), "--features", "orb", "--frames", "0:3", "--no-record",
                   "-q", "-o", str(out)])  # fmt: skip
        _one_line_error(capsys, rc, "that is the input sequence's own folder")
    assert not (root / "trajectory.txt").exists()


def test_a_run_without_recording_removes_an_earlier_recording(tmp_path):
    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.rrd").write_bytes(b"an earlier run's recording")
    assert main(["run", str(root), "--features", "orb", "--frames", "0:4", "--no-record",
                 "-q", "-o", str(out)]) == 0  # fmt: skip
    assert (out / "trajectory.txt").is_file() and not (out / "run.rrd").exists()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"border": "x"}, "'border' must be an integer >= 0, not 'x'"),
        ({"border": -5}, "'border' must be an integer >= 0"),
        ({"group_order": 0}, "'group_order' must be an integer >= 1"),
        ({"group_order": 3}, "'descriptor_dim' must be a positive multiple of group_order 3"),
        ({"outputs": ["a", "b"]}, "'outputs' must be a list of names that includes 'score'"),
        ({"input": "x"}, "'input' must be an object"),
        ({"input": {"scale": "a"}}, "input 'scale' must be a finite number, not 'a'"),
        ({"input": {"std": 0}}, "input 'std' must be positive"),
        ({"equivariant": "false"}, "'equivariant' must be true or false, not 'false'"),
        ({"name": 3}, "'name' must be a non-empty string, not 3"),
        ({"name": ""}, "'name' must be a non-empty string"),
    ],
)
def test_a_damaged_model_sidecar_is_named_with_its_bad_value(change, message, tmp_path):
    _damaged_sidecar_is_refused("ride-t", change, message, tmp_path)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"head_model": None}, "'head_model' must name the head's ONNX file beside the trunk"),
        ({"head_model": ""}, "'head_model' must name the head's ONNX file"),
        ({"head_model": "../x/ride-t.head.onnx"}, "'head_model' must name the head's ONNX file"),
        ({"head_kernel": 4}, "'head_kernel' must be an odd integer >= 1, not 4"),
        ({"head_kernel": "5"}, "'head_kernel' must be an odd integer >= 1, not '5'"),
    ],
)
def test_a_damaged_trunk_sidecar_is_named_with_its_bad_value(change, message, tmp_path):
    """The trunk/head split's own keys: the head's file and the descriptor window."""
    _damaged_sidecar_is_refused("ride-t.trunk", change, message, tmp_path)


def _damaged_sidecar_is_refused(stem: str, change: dict, message: str, tmp_path) -> None:
    import json
    import re

    from ride_vo.features import packaged_model_dir
    from ride_vo.features.ride import read_sidecar

    meta = json.loads((packaged_model_dir() / f"{stem}.json").read_text())
    assert read_sidecar(packaged_model_dir() / f"{stem}.onnx")["name"]
    (tmp_path / f"{stem}.json").write_text(json.dumps({**meta, **change}))
    with pytest.raises(InputError, match=re.escape(message) + r".*re-run ride-vo export"):
        read_sidecar(tmp_path / f"{stem}.onnx")


def test_a_pnp_subset_too_small_for_ransac_is_refused():
    with pytest.raises(InputError, match=r"pnp_max_points 5 must be 0 \(all\) or at least 6"):
        TrackerConfig.from_dict({"pnp_max_points": 5})
    with pytest.raises(InputError, match=r"pnp_max_points -1 must be at least 0"):
        TrackerConfig.from_dict({"pnp_max_points": -1})
    assert TrackerConfig.from_dict({"pnp_max_points": 6}).pnp_max_points == 6


def test_an_empty_features_name_and_sub_pixel_guided_cells_are_refused(tmp_path, capsys):
    with pytest.raises(
        InputError, match=r"guided_cell_px 1e-300 must be 0 \(off\) or at least 1 px"
    ):
        TrackerConfig.from_dict({"guided_cell_px": 1e-300})
    assert TrackerConfig.from_dict({"guided_cell_px": 32}).guided_cell_px == 32.0
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    rc = main(
        ["run", str(root), "--features", "", "--frames", "0:3", "-q", "-o", str(tmp_path / "o")]
    )
    _one_line_error(capsys, rc, "--features '': name an extractor")


def test_bench_run_that_posed_no_frame_exits_4_after_writing_its_results(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3, black=(0, 1, 2))
    out = tmp_path / "b.json"
    rc = main(["bench", "run", str(root), "--frames", "0:3", "--features", "orb", "-o", str(out)])
    assert rc == 4
    err = capsys.readouterr().err
    assert "1 of 1 runs posed no frame (orb @ native)" in err and "Traceback" not in err
    rows = json.loads(out.read_text())["rows"]  # the measurement is kept
    assert [r["posed"] for r in rows] == [0]


def _tree(root) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_synth_overwrite_never_removes_a_user_stereo_folder(tmp_path, capsys):
    """A user's stereo folder has synth's file names (left/, right/, the calibration): only
    synth.json, which synth writes first, tells an earlier synth sequence from it."""
    user = tmp_path / "user"
    for side in ("left", "right"):
        (user / side).mkdir(parents=True)
        for k in range(2):  # the real data's names, and synth's own
            (user / side / f"frame_{k + 1:05d}.jpg").write_bytes(PNG_BYTES)
            (user / side / f"frame_{k:06d}.png").write_bytes(PNG_BYTES)
    (user / "endoscope_calibration.yaml").write_text("%YAML:1.0\n")
    before = _tree(user)
    args = ["synth", str(user), "--frames", "2", "--size", "48x40", "-q"]
    err = _one_line_error(capsys, main(args), "the folder is not empty; choose a new folder")
    assert "--overwrite" not in err
    _one_line_error(capsys, main([*args, "--overwrite"]), "has no synth.json", "not removing it")
    assert _tree(user) == before
    # synth's own sequence with a user's file added to it is not synth's alone any more
    seq = tmp_path / "seq"
    assert main(["synth", str(seq), "--frames", "2", "--size", "48x40", "-q"]) == 0
    (seq / "left" / "mine.png").write_bytes(PNG_BYTES)
    rc = main(["synth", str(seq), "--frames", "2", "--size", "48x40", "-q", "--overwrite"])
    _one_line_error(capsys, rc, "holds left/mine.png: not removing it")
    assert (seq / "left" / "mine.png").read_bytes() == PNG_BYTES


def test_synth_overwrite_replaces_its_own_scared_keyframe(tmp_path, capsys):
    out = tmp_path / "k"
    args = ["synth", str(out), "--format", "scared", "--frames", "2", "--size", "48x40", "-q"]
    assert main(args) == 0
    assert json.loads((out / "synth.json").read_text())["frames"] == 2  # the marker
    _one_line_error(capsys, main(args), "add --overwrite")
    assert main([*args, "--overwrite"]) == 0


@pytest.mark.parametrize(
    "option, message",
    [
        (["--size", "4097x16"], "--size '4097x16': at most 4096x4096"),
        (["--size", "100000x100000"], "--size '100000x100000': at most 4096x4096"),
        (["--jpeg", "--jpeg-quality", "500"], "--jpeg-quality 500: must be 0-100"),
        (["--jpeg-quality", "-1"], "--jpeg-quality -1: must be 0-100"),
    ],
)
def test_synth_refuses_a_huge_size_or_jpeg_quality_before_anything(
    option, message, tmp_path, capsys
):
    out = tmp_path / "s"
    args = ["synth", str(out), "--frames", "1", "--size", "32x32", "-q"]
    assert main(args) == 0
    before = _tree(out)
    _one_line_error(capsys, main([*args, "--overwrite", *option]), message)
    assert _tree(out) == before  # the earlier sequence is not removed for a bad option
    _one_line_error(capsys, main(["synth", str(tmp_path / "new"), *option]), message)
    assert not (tmp_path / "new").exists()


def test_eval_tracking_synthetic_never_writes_over_a_user_folder(tmp_path, capsys):
    user = tmp_path / "X"
    (user / "rgb").mkdir(parents=True)
    (user / "labels.pkl").write_text("USER")
    (user / "rgb" / "000010-left.png").write_text("USER")
    base = ["eval", "tracking", "--synthetic-frames", "21", "--synthetic-size", "64x48",
            "--features", "orb", "-q", "-o", str(tmp_path / "e")]  # fmt: skip
    rc = main([*base, "--synthetic", str(user)])
    _one_line_error(capsys, rc, f"--synthetic {user}: the folder is not empty", "no synth.json")
    assert (user / "labels.pkl").read_text() == "USER"
    assert (user / "rgb" / "000010-left.png").read_text() == "USER"
    assert not (tmp_path / "e").exists()  # refused before anything was written
    rc = main([*base, "--synthetic", str(tmp_path / "s"), "--synthetic-size", "4097x48"])
    _one_line_error(capsys, rc, "--synthetic-size 4097x48: must be at most 4096x4096")
    assert not (tmp_path / "e").exists() and not (tmp_path / "s").exists()
