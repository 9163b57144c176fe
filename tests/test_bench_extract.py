"""``ride-vo bench extract`` on a tiny network and generated frames (seconds, not timing)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ride_vo.cli import main as cli_main


def _frames(folder, ids, size=(96, 96)):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in ids:
        img = cv2.GaussianBlur(rng.integers(0, 256, size[::-1], dtype=np.uint8), (0, 0), 2.0)
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
        cv2.imwrite(str(folder / f"frame_{i:05d}.jpg"), img)
    return folder


def test_bench_extract_tiny_end_to_end(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    pytest.importorskip("onnx")
    frames = _frames(tmp_path / "left", [1, 100, 101, 120])
    (tmp_path / "none").mkdir()  # a --model-dir without trained models: random weights
    out = tmp_path / "b.json"
    argv = [
        "bench",
        "extract",
        "--configs",
        "ride-tiny",
        "--sizes",
        "96x96,64x64",
        "--reps",
        "1",
        "--frames",
        str(frames),
        "--calib-frames",
        "2",
        "--calib-size",
        "96x96",
        "--mma-frames",
        "120",
        "--mma-angles",
        "90,180",
        "--mma-size",
        "96x96",
        "--extras-configs",
        "all",
        "--model-dir",
        str(tmp_path / "none"),
        "-o",
        str(out),
        "--markdown",
        str(tmp_path / "b.md"),
    ]
    assert cli_main(argv) == 0
    res = json.loads(out.read_text())
    backends = {(r["config"], r["size"], r["backend"]) for r in res["rows"]}
    for b in (
        "torch eager fp32",
        "onnxruntime fp32",
        "onnxruntime fp32 dense",
        "onnxruntime int8",
        "extract total fp32",
    ):
        assert ("ride-tiny", "96x96", b) in backends and ("ride-tiny", "64x64", b) in backends
    assert {"sift", "orb"} <= {r["config"] for r in res["rows"]}
    assert res["peak_gflops"]["peak"] > 0
    assert all(r["median_ms"] > 0 for r in res["rows"])
    mm = res["int8_mma"]["ride-tiny"]
    # exact 90/180-degree equivariance: even random weights match rotated copies well
    assert mm["fp32"]["mma"] > 0.8 and mm["fp32"]["pairs"] == 2
    assert "ride-tiny 96x96" in res["targets"]
    assert {lt["size"] for lt in res["layout_tail"]} == {"96x96", "64x64"}
    assert all(lt["dense_tail_ms"] > 0 and lt["raw_sparse_ms"] > 0 for lt in res["layout_tail"])
    assert "| ride-tiny | 96x96 | onnxruntime int8 |" in (tmp_path / "b.md").read_text()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["-o", "{tmp}"], "bench extract: -o {tmp}: cannot write there (is a folder)"),
        (["--markdown", "{tmp}"], "bench extract: --markdown {tmp}: cannot write there"),
        (["--model-dir", "{tmp}/nonexist"], "--model-dir {tmp}/nonexist: not a folder"),
        (["--extras-configs", "bogus"], "--extras-configs 'bogus': bogus not among --configs"),
        (["--extras-configs", "ride"], "ride not among --configs (ride-tiny)"),
    ],
)
def test_bench_extract_refuses_bad_arguments_before_measuring(
    argv, message, tmp_path, monkeypatch, capsys
):
    from ride_vo.benchmarks import extract

    def no_measurement(*args, **kwargs):
        pytest.fail("a measurement started before the checks refused the arguments")

    monkeypatch.setattr(extract, "matmul_peak_gflops", no_measurement)
    frames = _frames(tmp_path / "left", [1, 101])
    argv = [a.format(tmp=tmp_path) for a in argv]
    out = ["-o", str(tmp_path / "b.json")] if "-o" not in argv else []
    rc = cli_main(
        ["bench", "extract", "--configs", "ride-tiny", "--frames", str(frames), *out, *argv]
    )
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message.format(tmp=tmp_path) in err and "Traceback" not in err
    assert not (tmp_path / "b.json").exists()


def test_bench_without_action_lists_actions(capsys):
    assert cli_main(["bench"]) == 2
    assert "extract" in capsys.readouterr().out


def test_bench_actions_are_discovered_without_torch():
    import subprocess
    import sys

    code = "import sys; from ride_vo.benchmarks import actions; print(sorted(actions()), 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "'extract'" in out.stdout and out.stdout.strip().endswith("False")


def test_bench_run_reports_fps_per_method_and_size(tmp_path, capsys):
    import json

    from tracker_scene import make_sequence

    from ride_vo.cli import main

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out, md = tmp_path / "run.json", tmp_path / "run.md"
    argv = ["bench", "run", str(root), "--features", "orb", "--sizes", "native,160",
            "--frames", "3", "-o", str(out), "--markdown", str(md)]  # fmt: skip
    assert main(argv) == 0
    res = json.loads(out.read_text())
    rows = res["rows"]
    assert [(r["features"], r["input_size"]) for r in rows] == [("orb", None), ("orb", 160)]
    for r in rows:
        assert r["frames"] == 3 and r["posed"] >= 2 and r["fps"] > 0
        assert r["ms_per_frame"]["features"] > 0 and 0 < r["non_feature_share"] < 1
    assert "| orb | 160 px | " in md.read_text()
    with pytest.raises(SystemExit) as exc:  # argparse: usage + one-line error
        main(["bench", "run", str(root), "--sizes", "32"])
    assert exc.value.code == 2
    assert "too small" in capsys.readouterr().err


def test_bench_run_against_runs_each_row_with_and_without_the_settings(tmp_path, capsys):
    import json

    from tracker_scene import make_sequence

    from ride_vo.cli import main

    root, _ = make_sequence(tmp_path / "seq", n_frames=4)
    out, md = tmp_path / "run.json", tmp_path / "run.md"
    argv = ["bench", "run", str(root), "--features", "orb", "--frames", "3", "--set",
            "record_every=2", "--against", "sgbm_scale=0.5", "-o", str(out),
            "--markdown", str(md)]  # fmt: skip
    assert main(argv) == 0
    res = json.loads(out.read_text())
    assert res["against"] == {"sgbm_scale": 0.5} and res["settings"] == {"record_every": 2}
    assert [r["against"] for r in res["rows"]] == [{}, {"sgbm_scale": 0.5}]
    assert all(r["posed"] >= 2 for r in res["rows"])
    text = md.read_text()
    assert "| current | orb |" in text and "| current, sgbm_scale=0.5 | orb |" in text
    # a bad --against setting is one line and exit 2 before any run
    capsys.readouterr()
    assert main([*argv[:-6], "--against", "sgbm_scale=3", "-o", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "sgbm_scale 3.0 must be in [0.125, 1]" in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()
