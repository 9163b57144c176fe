"""Scripts in tools/: bench_tracker's pooled RIDE / SIFT ATE ratio (issue 6's target is
stated in it), figures.py's merge of several `eval rotation` runs and its drawing of a run.rrd, and every entry point's
--help."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from ride_vo.errors import InputError

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench():
    return _load("bench_tracker")


def _row(seq, feat, sim3, se3):
    return {"sequence": seq, "features": feat, "ate_sim3_mm": sim3, "ate_se3_mm": se3}


def test_ratios_vs_sift_known_answer(bench):
    rows = [
        _row("a", "sift", 0.2, 0.4),
        _row("a", "ride-t", 0.1, 0.4),
        _row("b", "sift", 0.2, 0.4),
        _row("b", "ride-t", 0.4, None),  # a run without SE(3) ATE: left out of that mean
        _row("c", "ride-t", 0.3, 0.3),  # no SIFT run on c: no ratio
    ]
    r = bench.ratios_vs_sift(rows)
    assert list(r) == ["ride-t"]
    d = r["ride-t"]
    assert d["sequences"] == ["a", "b"]
    assert d["sim3"] == pytest.approx([0.5, 2.0])
    assert d["sim3_geomean"] == pytest.approx(1.0)
    assert d["se3"] == [pytest.approx(1.0), None]
    assert d["se3_geomean"] == pytest.approx(1.0)
    text = bench.ratio_table(r)
    assert "| ride-t | geometric mean of 2 | 1.00 | 1.00 |" in text


def test_ratios_vs_sift_without_sift(bench):
    assert bench.ratios_vs_sift([_row("a", "orb", 0.1, 0.2)]) == {}


def test_bench_tracker_refuses_a_bad_setting_before_any_run(bench, tmp_path, capsys):
    argv = ["--features", "orb", "--synth", "gentle", "--scared", "", "--work", str(tmp_path)]
    assert bench.main([*argv, "--set", "record_every=0"]) == 2
    assert "record_every 0 must be at least 1" in capsys.readouterr().err
    assert bench.main([*argv, "--set", 'matcher="foo"']) == 2
    argv[1] = "bogus"  # an unknown feature type, or a render seed numpy refuses
    assert bench.main(argv) == 2
    assert "--features 'bogus': unknown; choose from auto," in capsys.readouterr().err
    argv[1] = "orb"
    assert bench.main([*argv, "--synth-seeds", "-1"]) == 2
    assert "--synth-seeds -1: must be at least 0" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # no sequence written, nothing run


def _rotation_json(path: Path, results: dict) -> Path:
    path.write_text(json.dumps({"experiment": "rotation", "results": results}))
    return path


def _method(mma_by_angle: dict) -> dict:
    return {
        "per_angle": {str(float(a)): {"3.0": v} for a, v in mma_by_angle.items()},
        "mma": {"3.0": sum(mma_by_angle.values()) / len(mma_by_angle)},
    }


def test_figures_rotation_merges_runs(tmp_path):
    tool = _load("figures")
    a = _rotation_json(
        tmp_path / "a.json", {"x": _method({0: 1.0, 90: 0.5}), "sift": _method({0: 1.0, 90: 0.9})}
    )
    b = _rotation_json(
        tmp_path / "b.json", {"y": _method({0: 1.0, 90: 0.2}), "sift": _method({0: 1.0, 90: 0.8})}
    )
    merged, notes = tool.merge([(p, tool.load_rotation_results(p)) for p in (a, b)])
    assert list(merged) == ["x", "sift", "y"]
    assert merged["sift"]["per_angle"][90.0][3.0] == 0.9  # the first run wins
    assert len(notes) == 1 and "DIFFERS" in notes[0]
    out = tmp_path / "curve.png"
    assert tool.main(["rotation", str(a), str(b), "-o", str(out)]) == 0
    assert out.stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"experiment": "pose", "results": {}}))
    with pytest.raises(InputError, match="not a results.json"):
        tool.load_rotation_results(bad)


def test_figures_rotation_and_runs_refuse_bad_input_with_exit_2(tmp_path, capsys):
    tool = _load("figures")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"experiment": "pose", "results": {}}))
    assert tool.main(["rotation", str(bad), "-o", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"figures rotation: {bad}: not a results.json of `ride-vo eval rotation`")
    assert err.count("\n") == 1
    missing = tmp_path / "missing"
    assert tool.main(["runs", f"x={missing}", "-o", str(tmp_path / "r.png")]) == 2
    assert capsys.readouterr().err == f"figures runs: {missing}/train.csv does not exist\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_figures_rrd_draws_a_run_recording_without_the_overlap_credit(tmp_path, monkeypatch):
    import cv2
    from tracker_scene import make_sequence

    from ride_vo.datasets import open_sequence
    from ride_vo.tracker import track
    from ride_vo.tracking.config import TrackerConfig

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    track(open_sequence(root), TrackerConfig(features="orb", record=True), tmp_path / "run")
    tool = _load("figures")
    rows = tool.load(tmp_path / "run" / "run.rrd")
    assert any(e.endswith("/overlap") for e in rows)  # prefetching logs the credit ...
    import matplotlib.axes
    import matplotlib.figure

    labels: list[str] = []
    real_plot = matplotlib.axes.Axes.plot

    def spy(self, *a, **k):
        labels.append(k.get("label", ""))
        return real_plot(self, *a, **k)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    titles: list[str] = []
    real_suptitle = matplotlib.figure.Figure.suptitle

    def suptitle(self, t, **k):
        titles.append(t)
        return real_suptitle(self, t, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "suptitle", suptitle)
    out = tool.render(tmp_path / "run" / "run.rrd", tmp_path / "fig.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000
    assert "features" in labels and "pose" in labels
    assert "overlap" not in labels  # ... which is not a stage, so it is not drawn as one
    # the title names the recording (not the estimated positions)
    assert titles == [f"{tmp_path / 'run' / 'run.rrd'} (rendered from the .rrd with matplotlib)"]


def test_figures_refuses_a_file_that_is_no_recording_and_a_figure_name_it_cannot_write(
    tmp_path, capsys
):
    tool = _load("figures")
    summary = tmp_path / "summary.json"
    summary.write_text('{\n  "status": "ok"\n}\n')
    assert tool.main(["rrd", str(summary), "-o", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith(f"figures rrd: {summary}: not a Rerun recording (") and err.count("\n") == 1
    )
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"")
    for argv in (["rrd", str(rrd)], ["rotation", str(summary)], ["runs", f"a={tmp_path}"]):
        assert tool.main([*argv, "-o", str(tmp_path / "fig.txt")]) == 2
        err = capsys.readouterr().err
        assert "-o " in err and "matplotlib cannot write .txt files; name a .png" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd", "summary.json"]


def test_figures_runs_joins_folders_in_iteration_order(tmp_path):
    tool = _load("figures")
    head = "iteration,elapsed_s,loss,orientation,description\n"
    for name, rows in (("a", [(10, 5.0), (20, 4.0)]), ("b", [(20, 9.0), (30, 3.0)])):
        d = tmp_path / name
        d.mkdir()
        (d / "train.csv").write_text(head + "".join(f"{i},0,{v},0.25,{v}\n" for i, v in rows))
        (d / "val.csv").write_text(head + "".join(f"{i},0,{v},0.24,{v}\n" for i, v in rows))
    label, tr, va = tool._run_logs(f"run={tmp_path / 'a'}+{tmp_path / 'b'}")
    assert label == "run"
    assert tr["iteration"] == [10, 20, 30] and tr["loss"] == [5.0, 4.0, 3.0]  # b's 20 dropped
    assert va["iteration"] == [10, 20, 30]
    out = tmp_path / "runs.png"
    assert (
        tool.main(
            ["runs", f"run={tmp_path / 'a'}+{tmp_path / 'b'}", "-o", str(out), "--mark", "20"]
        )
        == 0
    )
    assert out.stat().st_size > 1000
    with pytest.raises(InputError, match="does not exist"):
        tool._run_logs(f"x={tmp_path / 'missing'}")


def _full_row(seq, feat, sim3, se3):
    keys = ("posed", "frames", "keyframes", "segments", "lost_frames", "inliers_mean")
    r = dict(_row(seq, feat, sim3, se3), **{k: 1 for k in keys})
    r.update(ate_se3_pct_path=0.1, rpe_trans_pct=1.0, rpe_rot_deg=0.1, fps=1.0)
    r.update(ms_per_frame={"features": 1.0}, non_feature_share=0.5)
    return r


def _bench_json(path: Path, rows: list[dict], settings: dict) -> str:
    path.write_text(json.dumps({"rows": rows, "settings": settings, "model_dir": None}))
    return str(path)


def test_pool_merges_earlier_runs_and_refuses_duplicates(bench, tmp_path, capsys):
    sift = _bench_json(
        tmp_path / "sift.json",
        [_full_row("s1", "sift", 0.2, 0.4), _full_row("s2", "sift", 0.1, 0.2)],
        {},
    )
    ride = _bench_json(
        tmp_path / "ride.json",
        [_full_row("s1", "ride-t", 0.1, 0.4), _full_row("s2", "ride-t", 0.2, 0.2)],
        {"input_size": 0},
    )
    out = tmp_path / "pooled.json"
    assert bench.main(["--pool", sift, ride, "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["pooled_from"] == [sift, ride]
    assert d["ratios_vs_sift"]["ride-t"]["sim3"] == pytest.approx([0.5, 2.0])
    assert d["ratios_vs_sift"]["ride-t"]["sim3_geomean"] == pytest.approx(1.0)
    assert [r["settings"] for r in d["rows"]] == [{}, {}, {"input_size": 0}, {"input_size": 0}]
    assert "| ride-t | geometric mean of 2 | 1.00 | 1.00 |" in capsys.readouterr().out
    # the same run found in two files is ambiguous, unless one file's rows are filtered out
    assert bench.main(["--pool", sift, ride, ride, "--json", str(out)]) == 2
    assert capsys.readouterr().err == f"bench_tracker: ride-t on s1 is in both {ride} and {ride}\n"
    assert bench.main(["--pool", f"{sift}:sift", ride, f"{ride}:orb", "--json", str(out)]) == 0
    assert len(json.loads(out.read_text())["rows"]) == 4
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    capsys.readouterr()
    assert bench.main(["--pool", str(bad), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"bench_tracker: {bad}: not a benchmark JSON (") and err.count("\n") == 1
    bad.write_text('{"rows": [{"sequence": "s1"}]}')  # a row without its features
    assert bench.main(["--pool", str(bad), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"bench_tracker: {bad}: not a benchmark JSON (rows without features / sequence)\n"


@pytest.mark.parametrize(
    "name, argv",
    [
        ("bench_tracker", ["--help"]),
        ("bench_extractor", ["--help"]),
        ("build_graphs", ["--help"]),
        ("profile_pose", ["--help"]),
        ("profile_gil", ["--help"]),
        ("swap_detector", ["--help"]),
        ("synth_matches", ["--help"]),
        ("eval_diag", ["--help"]),
        ("val_checkpoints", ["--help"]),
        ("figures", ["--help"]),
        ("figures", ["rotation", "--help"]),
        ("figures", ["rrd", "--help"]),
        ("figures", ["synthetic-vs-real", "--help"]),
        ("figures", ["runs", "--help"]),
    ],
)
def test_python_entry_points_have_help(name, argv, capsys):
    with pytest.raises(SystemExit) as e:
        _load(name).main(argv)
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_bench_extractor_refuses_bad_frames_and_models_in_one_line(tmp_path, capsys):
    mod = _load("bench_extractor")
    (tmp_path / "bad.png").write_text("not an image")
    cases = [
        (["--frames", str(tmp_path / "nope")], "no such folder"),
        (["--frames", str(tmp_path / "nope"), "--model", "x.onnx"], "--model x.onnx: no such"),
        (["--frames", str(tmp_path)], "bad.png: cannot read the image"),
        (["--rounds", "0"], "--rounds 0: must be at least 1"),
    ]
    for argv, message in cases:
        assert mod.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("bench_extractor: ") and message in err and err.count("\n") == 1
    (tmp_path / "bad.png").unlink()
    assert mod.main(["--frames", str(tmp_path)]) == 2
    assert "no .jpg or .png images" in capsys.readouterr().err


def test_compare_runs_says_which_folder_is_missing(tmp_path, capsys):
    mod = _load("compare_runs")
    head = "iteration,s_per_it,loss,orientation,description,keypoint\n"
    for name, it in (("a", 10), ("b", 20)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "train.csv").write_text(head + f"{it},1,1,1,1,1\n")
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    cases = [
        (
            [str(tmp_path / "nope1"), str(tmp_path / "nope2")],
            f"{tmp_path / 'nope1'}: no such folder",
        ),
        ([a, str(tmp_path / "nope2")], f"{tmp_path / 'nope2'}: no such folder"),
        ([a, str(tmp_path)], f"{tmp_path}: no train.csv (not a `ride-vo train --out` folder)"),
        ([a, b], "no iteration logged by both runs"),
    ]
    for argv, message in cases:
        assert mod.main(argv) == 2
        assert capsys.readouterr().err == f"compare_runs: {message}\n"
    assert mod.main([a, a, "--window", "1"]) == 0
    assert "iterations 10-10: 1 rows logged by both" in capsys.readouterr().out


def test_check_viewer_checks_the_recording_before_the_browser(tmp_path, capsys):
    mod = _load("check_viewer")
    argv = [str(tmp_path / "nope.rrd"), "--chromium", "no-such-browser-here"]
    assert mod.main(argv) == 2
    assert capsys.readouterr().err == f"check_viewer: no such recording: {tmp_path / 'nope.rrd'}\n"
    (tmp_path / "run.rrd").write_bytes(b"")
    argv[0] = str(tmp_path / "run.rrd")
    assert mod.main([*argv, "--size", "big"]) == 2
    assert "--size 'big': expected WxH" in capsys.readouterr().err
    assert mod.main(argv) == 2
    assert "no-such-browser-here not found" in capsys.readouterr().err


def test_build_graphs_help_writes_nothing(tmp_path):
    """--help prints the usage and leaves the graphs alone; the script runs from a copy of
    tools/, so that it could only ever write into the copy's ride_vo/graphs."""
    import shutil
    import subprocess
    import sys

    from ride_vo import hamming

    tools = tmp_path / "repo" / "tools"
    tools.mkdir(parents=True)
    shutil.copy(TOOLS / "build_graphs.py", tools)
    cmd = [sys.executable, str(tools / "build_graphs.py")]
    r = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("usage:")
    assert not (tmp_path / "repo" / "ride_vo").exists()
    r = subprocess.run([*cmd, "--out", str(tmp_path / "g")], capture_output=True, timeout=60)
    assert r.returncode == 0
    assert (tmp_path / "g" / hamming.GRAPH_FILE).read_bytes() == hamming.build_graph()


def test_profile_pose_times_every_pose_call_and_restores_the_estimators(tmp_path, capsys):
    from tracker_scene import make_sequence

    from ride_vo import geometry

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out = tmp_path / "pose.json"
    real = geometry.essential_pose, geometry.pnp_pose
    assert (
        _load("profile_pose").main(
            [str(root), "--frames", "0:4", "--features", "orb", "--json", str(out)]
        )
        == 0
    )
    (row,) = json.loads(out.read_text())["rows"]
    assert row["features"] == "orb" and row["calls"] == 3  # every frame after the first
    assert row["essential_cpu_ms_median"] > 0 and row["pnp_cpu_ms_median"] > 0
    assert (geometry.essential_pose, geometry.pnp_pose) == real
    assert "| orb | 3 |" in capsys.readouterr().out
    assert _load("profile_pose").main([str(tmp_path / "nothing")]) == 2


def test_profile_pose_replays_the_runs_pnp_problems_with_other_local_optimisations(
    tmp_path, capsys
):
    from tracker_scene import make_sequence

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out = tmp_path / "pose.json"
    argv = [str(root), "--frames", "0:4", "--features", "orb", "--json", str(out)]
    lo = ["sigma:10", "inner:3", "sigma:0", "sigma:10:100000", "sigma:10:50"]
    assert _load("profile_pose").main([*argv, "--lo", *lo]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["pnp_problems"] == 3
    same, inner, none, all_points, subset = row["lo_replay"]
    assert [x["lo"] for x in row["lo_replay"]] == lo
    # the tracker's own setting, replayed with its seed, lands on the run's poses exactly,
    # and so does a RANSAC subset at least as large as every problem
    for x in (same, all_points):
        assert x["rotation_diff_deg_max"] < 1e-4 and x["translation_diff_mm_mean"] < 1e-9
    assert all(x["cpu_ms_median"] > 0 for x in (same, inner, none, subset))
    assert subset["rotation_diff_deg_mean"] is not None
    assert "3 PnP problems replayed" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        _load("profile_pose").main([*argv, "--lo", "newton:3"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        _load("profile_pose").main([*argv, "--lo", "sigma:3:x"])
    assert e.value.code == 2


def test_profile_gil_replays_every_stage_and_restores_the_functions(tmp_path, capsys):
    import gtsam
    from tracker_scene import make_sequence

    from ride_vo import geometry, graph, matching, stereo_depth

    root, _ = make_sequence(tmp_path / "seq", n_frames=12, step_mm=3.0)
    out = tmp_path / "gil.json"

    def patched():  # the functions profile_gil wraps while it records
        return (
            matching.match,
            geometry.essential_pose,
            geometry.pnp_pose,
            stereo_depth.keypoint_depth_sgbm,
            graph.refine_window,
            gtsam.LevenbergMarquardtOptimizer,
        )

    real = patched()
    argv = [str(root), "--frames", "0:12", "--calls", "2", "--rounds", "1", "--json", str(out)]
    assert _load("profile_gil").main(argv) == 0
    rows = {r["stage"]: r for r in json.loads(out.read_text())["rows"]}
    assert list(rows) == [
        "extraction",
        "matching",
        "essential",
        "pnp",
        "depth",
        "refine",
        "refine: LM optimize",
    ]
    # every stage ran in these frames (keyframes need depth and refinement) and was
    # replayed: two calls kept, each timed alone and beside the main loop
    for r in rows.values():
        assert r["calls"] == 2, r
        assert r["serial_ms_per_call"] > 0 and r["threaded_ms_per_call"] > 0
        assert r["main_pace"] >= 0
    assert patched() == real
    assert "| refine: LM optimize | 2 |" in capsys.readouterr().out
    assert _load("profile_gil").main([str(tmp_path / "nothing")]) == 2
    assert _load("profile_gil").main([str(root), "--calls", "0"]) == 2


@pytest.mark.parametrize("script", ["eval.sh", "train.sh", "train_gpu.sh", "ship.sh"])
def test_shell_entry_points_have_help(script):
    import subprocess

    r = subprocess.run(
        ["bash", str(TOOLS / script), "--help"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0 and "usage:" in r.stdout.lower()


@pytest.mark.parametrize("script", ["install.sh", "quickstart.sh", "test.sh"])
def test_install_scripts_print_help_without_installing(tmp_path, script):
    """--help (or -h, anywhere) prints the usage and installs nothing: the scripts run from a
    copy of tools/ whose repository has no .venv, with a Python and a pip that would fail."""
    import shutil
    import subprocess

    tools = tmp_path / "repo" / "tools"
    tools.mkdir(parents=True)
    for name in ("install.sh", "quickstart.sh", "test.sh"):
        shutil.copy(TOOLS / name, tools / name)
    env = dict(os.environ, PYTHON="false", PIP_NO_INDEX="1", PIP_INDEX_URL="http://127.0.0.1:9")
    for argv in (["--help"], ["-h"]) + (() if script == "install.sh" else (["-x", "--help"],)):
        r = subprocess.run(["bash", str(tools / script), *argv], capture_output=True,
                           text=True, timeout=30, env=env)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith(f"usage: bash tools/{script}") and not r.stderr
    assert not (tmp_path / "repo" / ".venv").exists()
    if script == "install.sh":  # it takes no arguments
        r = subprocess.run(["bash", str(tools / script), "--bogus"], capture_output=True,
                           text=True, timeout=30, env=env)  # fmt: skip
        assert r.returncode == 2 and "unknown argument '--bogus'" in r.stderr
        assert not (tmp_path / "repo" / ".venv").exists()


def test_train_gpu_runs_on_the_cpu_within_its_limit_and_resumes(tmp_path: Path):
    """tools/train_gpu.sh with a tiny limit on the CPU: it stops by itself, leaves a
    resumable state, the logs, an ONNX export and its report; a second call continues the
    run from that state."""
    import subprocess

    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    import cv2

    from tests.test_train_loop import texture

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in range(3):
        cv2.imwrite(str(imgs / f"f{i}.png"), texture(i))
    dest = tmp_path / "dest"
    cmd = ["bash", str(TOOLS / "train_gpu.sh"), "ride-tiny", "--minutes", "0.2", "--dest",
           str(dest), "--device", "cpu", "--crop-size", "52", "--block", "128",
           "--val-every", "0", "--holdout-every", "0", "--threads", "1"]  # fmt: skip
    env = dict(os.environ, TRAIN_SOURCES=str(imgs))
    env.pop("OUT", None)
    iterations = []
    for _ in range(2):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        assert "time limit of 10 s reached" in r.stderr
        report = (dest / "train_gpu.txt").read_text()
        assert "device: cpu" in report and "iterations per trainer second" in report
        for f in ("ride-tiny/last.pt", "ride-tiny/train.csv", "ride-tiny.onnx", "ride-tiny.json"):
            assert (dest / f).is_file(), f
        iterations.append(report.split("iterations: ")[1].split("\n")[0])
    first_end = int(iterations[0].split(" -> ")[1].split()[0])
    assert first_end > 0 and iterations[1].startswith(f"{first_end} -> ")
    # --init-from: a new run from a checkpoint's weights and iteration, in a fresh DEST only
    state = dest / "ride-tiny" / "last.pt"
    end = int(iterations[1].split(" -> ")[1].split()[0])
    r = subprocess.run(cmd + ["--init-from", str(state)], capture_output=True, text=True,
                       timeout=300, env=env)  # fmt: skip
    assert r.returncode == 2 and "starts a new run" in r.stderr
    fresh = cmd[: cmd.index("--dest") + 1] + [str(tmp_path / "fresh")] + cmd[cmd.index("--dest") + 2 :]  # fmt: skip
    r = subprocess.run(fresh + ["--init-from", str(state)], capture_output=True, text=True,
                       timeout=300, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    report = (tmp_path / "fresh" / "train_gpu.txt").read_text()
    assert f"iterations: {end} -> " in report and "optimiser state restored" not in r.stderr
    assert float(report.split("trainer seconds (steps and validation): ")[1].split()[0]) < 60


def test_swap_detector_crossed_rows_equal_own_rows_for_one_model(tmp_path, capsys):
    """The same weights under two names: every (keypoints, descriptors) crossing is the
    model's own features, so all four rows agree; bad model arguments are one-line errors."""
    from ride_vo.features import packaged_model_dir

    mod = _load("swap_detector")
    model = packaged_model_dir() / "ride-t.onnx"
    sample = Path(__file__).resolve().parents[1] / "sequences" / "synth_gentle" / "left"
    out = tmp_path / "swap.json"
    argv = [f"a={model}", f"b={model}", "--images", str(sample), "--frames", "1-4",
            "--steps", "1", "--json", str(out)]  # fmt: skip
    assert mod.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 4 and all(r["pairs"] == 3 for r in rows)
    keys = ("matches", "inliers_1px", "inliers_2px", "inliers_4px")
    assert rows[0]["matches"] > 50 and rows[0]["inliers_2px"] > 0.5 * rows[0]["matches"]
    assert all(tuple(r[k] for k in keys) == tuple(rows[0][k] for k in keys) for r in rows)
    bad = tmp_path / "bad"  # three images, the second truncated
    bad.mkdir()
    for i, src in enumerate(sorted(sample.iterdir())[:3]):
        data = src.read_bytes()
        (bad / src.name).write_bytes(data[:200] if i == 1 else data)
    cases = [
        (["just-a-path.onnx"], "model 'just-a-path.onnx': expected NAME=PATH.onnx"),
        ([f"a={model}", "--images", str(tmp_path)], f"{tmp_path}: fewer than 2 images in frames"),
        ([f"a={model}", "--frames", "1to4"], "--frames '1to4': expected FIRST-LAST"),
        (
            [f"a={tmp_path / 'no.onnx'}", "--images", str(sample), "--frames", "1-2"],
            f"model {tmp_path / 'no.onnx'}: no such file",
        ),
        ([f"a={model}", "--frames", "0-4"], "--frames '0-4': expected 1 <= FIRST <= LAST"),
        ([f"a={model}", "--images", str(bad), "--frames", "1-3"], f"{bad}: 1 images do not"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            mod.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.startswith(f"swap_detector: {message}"), err
        assert err.count("\n") == 1


def test_synth_matches_transfer_errors_known_answer():
    """A point seen at depth z projects into the second view where the poses put it; a
    keypoint 3 px off that is 3 px off."""
    mod = _load("synth_matches")
    K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    X_w = np.array([[10.0, -5.0, 60.0], [-8.0, 4.0, 75.0]])
    T0 = np.eye(4)
    T1 = np.eye(4)  # second camera 2 mm right, rotated 3 degrees about y
    a = np.radians(3.0)
    T1[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T1[:3, 3] = [2.0, 0, 0]

    def project(T_wc, X):
        Xc = (X - T_wc[:3, 3]) @ T_wc[:3, :3]  # R^T (X - t), row-wise
        q = Xc @ K.T
        return q[:, :2] / q[:, 2:3], Xc[:, 2]

    p0, z0 = project(T0, X_w)
    p1, _ = project(T1, X_w)
    err = mod.transfer_errors(K, p0, z0, T0, T1, p1)
    assert np.allclose(err, 0, atol=1e-9)
    err = mod.transfer_errors(K, p0, z0, T0, T1, p1 + [[3.0, 0.0], [0.0, -3.0]])
    assert np.allclose(err, 3.0, atol=1e-9)
    img = np.arange(12.0).reshape(3, 4)
    assert np.allclose(mod.bilinear(img, np.array([[1.5, 0.5], [9.0, 1.0]]))[:1], [3.5])
    assert np.isnan(mod.bilinear(img, np.array([[9.0, 1.0]]))[0])


def test_synth_matches_scores_sift_as_subpixel_on_the_exact_geometry(tmp_path, capsys):
    """SIFT on a small rendered sequence: nearly every match lies within 3 px of the exact
    transfer, well under a pixel at the median, with stereo depth within a few per cent;
    a non-rigid kind and a bad size are one-line refusals."""
    mod = _load("synth_matches")
    out = tmp_path / "sm.json"
    argv = ["--features", "sift", "--kinds", "gentle", "--frames", "5", "--size", "320x256",
            "--steps", "1", "--json", str(out)]  # fmt: skip
    assert mod.main(argv) == 0
    res = json.loads(out.read_text())["results"]["sift"]
    (seq,) = res["sequences"]
    s1 = seq["step_1"]
    assert s1["pairs"] == 2 and s1["matches_per_pair"] > 100  # pairs start at 0, 2 (4 + 1 > 4)
    assert s1["within_3px_per_pair"] >= 0.9 * s1["matches_per_pair"]
    assert s1["within_0.5px_per_pair"] <= s1["within_1px_per_pair"] <= s1["within_3px_per_pair"]
    assert s1["median_error_within_3px"] < 0.6
    d = seq["depth"]
    assert d["share_with_depth"] > 0.5 and d["median_relative_error"] < 0.03
    assert "| sift |" in capsys.readouterr().out
    assert mod.main(["--kinds", "breathing"]) == 2
    assert mod.main(["--size", "big"]) == 2
    assert "synth_matches: --size" in capsys.readouterr().err


def test_synth_matches_refuses_a_negative_seed_before_rendering(capsys):
    argv = ["--seeds", "-1", "--features", "orb", "--kinds", "gentle"]
    assert _load("synth_matches").main(argv) == 2
    assert capsys.readouterr().err == "synth_matches: --seeds -1: must be at least 0\n"


def test_bench_tracker_names_render_seeds_apart_and_keeps_seed_0s_names(bench):
    """Render seed 0 keeps the names earlier JSONs pool under; other seeds get their own
    rows and folders, so a ratio table never pairs two different scenes."""
    assert bench.synth_name("roll", 0) == ("synth roll", "")
    assert bench.synth_name("roll", 3) == ("synth roll s3", "_s3")
    rows = [
        _row("synth roll", "sift", 0.2, 0.2),
        _row("synth roll s3", "sift", 0.4, 0.4),
        _row("synth roll", "ride-p", 0.1, 0.1),
        _row("synth roll s3", "ride-p", 0.4, 0.4),
    ]
    r = bench.ratios_vs_sift(rows)["ride-p"]
    assert r["sim3"] == [0.5, 1.0]


def test_synth_matches_scores_a_model_folder_as_the_shipped_weights_it_holds(tmp_path):
    """NAME@DIR loads DIR/NAME.onnx (and its int8 and split files): the shipped folder under
    that spelling gives the shipped weights' figures exactly; @DIR on a classical feature
    and a missing folder are one-line refusals."""
    from ride_vo.features import packaged_model_dir

    mod = _load("synth_matches")
    out = tmp_path / "sm.json"
    spec = f"ride-p@{packaged_model_dir()}"
    argv = ["--features", "ride-p", spec, "--kinds", "roll", "--frames", "4", "--size",
            "320x256", "--steps", "1", "--json", str(out)]  # fmt: skip
    assert mod.main(argv) == 0
    res = json.loads(out.read_text())["results"]
    assert res["ride-p"]["sequences"][0]["step_1"]["matches_per_pair"] > 20
    assert res[spec]["sequences"] == res["ride-p"]["sequences"]
    assert mod.main(["--features", f"sift@{tmp_path}"]) == 2
    assert mod.main(["--features", f"ride-p@{tmp_path / 'none'}"]) == 2


def _exits(main, argv, capsys) -> tuple[int, str]:
    """The exit code and stderr of a tool's main that stops with SystemExit."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code, capsys.readouterr().err


def test_profile_extractor_refuses_bad_arguments_with_exit_2_and_no_onnx_with_3(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "onnx", None)  # as if onnx were not installed
    code, err = _exits(_load("profile_extractor").main, [], capsys)
    assert code == 3 and err.startswith("profile_extractor: onnx is not installed (")
    monkeypatch.undo()
    pytest.importorskip("onnx")
    mod = _load("profile_extractor")
    missing = tmp_path / "no.onnx"
    for argv, message in (
        (["--model", str(missing)], f"{missing}: no such file"),
        (["--size", "big"], "--size 'big': expected W x H, e.g. 320x256"),
        (["--runs", "0"], "--runs 0: must be at least 1"),
    ):
        assert _exits(mod.main, argv, capsys) == (2, f"profile_extractor: {message}\n")


def test_bench_train_step_refuses_bad_arguments_with_exit_2(tmp_path, capsys):
    pytest.importorskip("torch")  # the tool and the training settings it checks need it
    pytest.importorskip("e2cnn")
    mod = _load("bench_train_step")
    state = tmp_path / "last.pt"
    assert _exits(mod.main, [str(state)], capsys) == (
        2,
        f"bench_train_step: {state} does not exist\n",
    )
    state.write_bytes(b"")  # checked before any worker loads it
    cases = [
        (
            ["--set", "bogus=1"],
            "--set 'bogus=1': expected KEY=VALUE with a training setting as KEY",
        ),
        (["--baseline", str(tmp_path)], f"{tmp_path} holds no ride_vo/ package"),
        (["--data", str(tmp_path / "nope")], f"--data {tmp_path / 'nope'}: no such file or folder"),
    ]
    for argv, message in cases:
        assert _exits(mod.main, [str(state), *argv], capsys) == (
            2,
            f"bench_train_step: {message}\n",
        )
    assert not (tmp_path / "work").exists()


def test_bench_matching_refuses_bad_arguments_with_exit_2(tmp_path, capsys):
    mod = _load("bench_matching")
    cases = [
        (["--images", str(tmp_path / "nope")], f"--images {tmp_path / 'nope'} is not a folder"),
        (["--images", str(tmp_path), "--baseline", str(tmp_path)],
         f"--baseline {tmp_path} holds no ride_vo/ package"),
        (["--images", str(tmp_path), "--reps", "0"], "--reps 0: must be at least 1"),
        (["--images", str(tmp_path), "--first", "-1"], "--first -1: must be at least 0"),
        (["--images", str(tmp_path), "--first", "0", "--pairs", "3"],
         f"--images {tmp_path} holds 0 images: --first 0 --pairs 3 needs 4"),
    ]  # fmt: skip
    for argv, message in cases:
        assert _exits(mod.main, argv, capsys) == (2, f"bench_matching: {message}\n")
