"""``ride-vo run`` through the CLI: outputs, report, quiet mode and clear input errors."""

from __future__ import annotations

import json

from tracker_scene import make_sequence

from ride_vo.cli import main
from ride_vo.tracking.config import TrackerConfig


def test_run_cli_tracks_and_reports(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=6)
    out = tmp_path / "out"
    rc = main(
        ["run", str(root), "-o", str(out), "--features", "orb", "--frames", "1:5", "--no-record"]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "ride-vo run: seq" in text and "ATE" in text and "keyframes" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["frames_processed"] == 4 and s["frames_posed"] == 4
    assert "ate_se3_rmse_mm" in s["accuracy"] and "rpe_trans_pct" in s["accuracy"]
    assert not (out / "run.rrd").exists()


def test_run_cli_quiet_and_config(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "seq", n_frames=3)
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"preset": "fast", "features": "orb", "record": False}))
    rc = main(["run", str(root), "-o", str(tmp_path / "o"), "--config", str(cfg), "-q"])
    assert rc == 0
    assert capsys.readouterr().out == ""
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["config"]["refine"] is False and s["features"]["name"] == "orb"
    # --set over the config file (VALUE as JSON, else a string); the config's other
    # settings and the preset it names stay
    argv = ["run", str(root), "-o", str(tmp_path / "o2"), "--config", str(cfg), "-q"]
    rc = main([*argv, "--set", "matcher=ratio", "ba_iterations=3", "write_every=2"])
    assert rc == 0
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())["config"]
    assert (s["matcher"], s["ba_iterations"], s["write_every"]) == ("ratio", 3, 2)
    assert s["refine"] is False and s["record"] is False
    for bad, why in [
        ("ba_iterations", "--set 'ba_iterations': expected KEY=VALUE"),
        ("record_every=0", "record_every 0 must be at least 1"),
        ("no_such=1", "unknown key(s) no_such"),
        # refused with ORB as well, though only learned features use them
        ("alignment=bogus", "alignment 'bogus': choose from auto, argmax, continuous, peak"),
        ("precision=fp16", "precision 'fp16': choose from auto, fp32, int8"),
        ("device=tpu", "device 'tpu': choose from auto, cpu, cuda"),
        # near INT_MAX OpenCV's detectors fail with std::bad_alloc on every frame
        ("max_keypoints=2147483647", "max_keypoints 2147483647 is more than 1,000,000"),
    ]:
        assert main([*argv, "--set", bad]) == 2
        err = capsys.readouterr().err
        assert why in err and "Traceback" not in err, err


def test_run_cli_bad_input_is_one_line_error(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "missing"), "-o", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "ride-vo run: error:" in err and "missing" in err and "Traceback" not in err
    (tmp_path / "seq").mkdir()
    rc = main(["run", str(tmp_path / "seq"), "--frames", "x"])
    assert rc == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    root, _ = make_sequence(tmp_path / "s2", n_frames=2)
    rc = main(["run", str(root), "--config", str(bad), "-o", str(tmp_path / "o2")])
    assert rc == 2 and "cannot parse config" in capsys.readouterr().err
    # a setting of the wrong type: one line naming it, exit 2, nothing tracked or written
    bad.write_text('{"max_keypoints": "lots"}')
    rc = main(["run", str(root), "--config", str(bad), "-o", str(tmp_path / "o3")])
    err = capsys.readouterr().err
    assert rc == 2 and "max_keypoints must be int, not 'lots'" in err and "Traceback" not in err
    assert not (tmp_path / "o3").exists()
    # YAML reads `1: 2` as an int key; a folder given as the config
    yml = tmp_path / "bad.yaml"
    yml.write_text("1: 2\n")
    for config, why in [
        (yml, "setting names must be text, not 1"),
        (tmp_path, "a folder, not a config file"),
    ]:
        rc = main(["run", str(root), "--config", str(config), "-o", str(tmp_path / "o4")])
        err = capsys.readouterr().err
        assert rc == 2 and why in err and "Traceback" not in err, err
    # the choices accept any case, as the extractors resolve them
    assert TrackerConfig.from_dict({"alignment": "PEAK", "device": "CPU"}).alignment == "PEAK"


def test_config_choices_mirror_the_modules_that_resolve_them():
    from ride_vo.features.ride import ALIGNMENTS
    from ride_vo.geometry import LO_METHODS
    from ride_vo.tracking.config import CHOICES
    from ride_vo.tracking.extraction import DEVICES, PRECISIONS

    assert set(CHOICES["pnp_lo_method"]) == set(LO_METHODS)
    assert CHOICES["alignment"] == ("auto", *ALIGNMENTS)
    assert set(CHOICES["precision"]) == set(PRECISIONS)
    assert CHOICES["device"] == DEVICES


def test_set_values_are_json_then_numbers_then_text():
    from ride_vo.tracking.config import parse_settings

    got = parse_settings(["ratio=.5", "ba_iterations=+3", "x=5.", "m=ratio", "r=false", "n=nan"])
    assert got == {"ratio": 0.5, "ba_iterations": 3, "x": 5.0, "m": "ratio", "r": False, "n": "nan"}
    assert TrackerConfig.from_dict({"ratio": got["ratio"]}).ratio == 0.5


def test_ground_truth_that_is_a_folder_says_so(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "s", n_frames=2)
    rc = main(["run", str(root), "--ground-truth", str(tmp_path), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "a folder, not a TUM trajectory file" in err and "Traceback" not in err


def test_accuracy_without_shared_timestamps_is_a_plain_message():
    import numpy as np

    from ride_vo.tracking.report import trajectory_accuracy

    T = np.stack([np.eye(4)] * 3)
    acc = trajectory_accuracy(np.arange(3.0), T, np.arange(3.0) + 10.0, T)
    assert acc is not None and "only 0 poses share timestamps" in acc["error"]
    assert "Error" not in acc["error"] and "Exception" not in acc["error"]  # no class names


def test_a_run_stopped_by_bad_input_says_failed_in_its_summary(tmp_path, capsys):
    """Frames too small for the network stop the run at its first frame: exit 2, and the
    summary says failed and why (not finished with 0 frames)."""
    import pytest

    from ride_vo.features import default_model_path

    if not default_model_path("ride-p").is_file():
        pytest.skip("no shipped ride-p")
    root, _ = make_sequence(tmp_path / "s", n_frames=2)
    out = tmp_path / "o"
    argv = ["run", str(root), "--features", "ride-p", "--set", "input_size=40", "-o", str(out)]
    assert main([*argv, "-q", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "too small for ride-p" in err and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "too small for ride-p" in s["error"]


def test_an_empty_preset_is_refused_not_taken_for_the_default(tmp_path, capsys):
    root, _ = make_sequence(tmp_path / "s", n_frames=2)
    assert main(["run", str(root), "--preset", "", "-o", str(tmp_path / "o"), "-q"]) == 2
    assert "unknown tracker preset ''" in capsys.readouterr().err
