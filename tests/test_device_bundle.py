"""tools/device_bundle.py packs the GPU run's data into bins that travel beside the tree;
tools/device_gpu.sh checks them on the device, lays them out as one data folder and trains."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MIB = 1 << 20


def _load():
    spec = importlib.util.spec_from_file_location("device_bundle", ROOT / "tools" / "device_bundle.py")  # fmt: skip
    mod = importlib.util.module_from_spec(spec)
    sys.modules["device_bundle"] = mod
    spec.loader.exec_module(mod)
    return mod


def _fake_data(root: Path, frame_bytes: int = 1000) -> Path:
    """The training sources' layout with small files; SCARED with all 191 frames."""
    d = root / "data"
    lap = d / "laparoscopy_cholecystectomy"
    (lap / "frames_320x240").mkdir(parents=True)
    (lap / "endo.mp4").write_bytes(b"v" * 5000)
    (lap / "frames_320x240" / "f0.png").write_bytes(b"p" * 300)
    sc = d / "scared_d9_640"
    for side in ("left", "right"):
        (sc / side).mkdir(parents=True)
        for i in range(1, 192):
            (sc / side / f"frame_{i:05d}.jpg").write_bytes(b"j" * frame_bytes)
    (sc / "calibration.json").write_text("{}")
    (sc / "endoscope_calibration.yaml").write_text("%YAML:1.0\n")
    (sc / "pseudo_gt_frames_001-100_tum_mm.txt").write_text("# not training data\n")
    (d / "train_extra" / "src_a").mkdir(parents=True)
    (d / "train_extra" / "src_a" / "x.jpg").write_bytes(b"x" * 2000)
    (d / "train_extra" / "README.md").write_text("extra\n")
    return d


def test_plan_bins_places_every_file_once_within_the_budget():
    mod = _load()
    files = [(f"f{i}", s) for i, s in enumerate([700, 600, 500, 400, 300, 200, 100, 100])]
    bins = mod.plan_bins(files, 1000)
    names = [n for b in bins for n in b]
    assert sorted(names) == sorted(n for n, _ in files)
    size = dict(files)
    assert all(sum(size[n] for n in b) <= 1000 for b in bins)
    assert len(bins) == 3  # 2,900 bytes: three bins of 1,000 are the fewest possible
    assert mod.plan_bins(files, 1000) == bins  # deterministic
    with pytest.raises(ValueError, match="larger than a bin"):
        mod.plan_bins([("big", 1001)], 1000)


def test_training_files_take_scared_training_frames_only(tmp_path):
    mod = _load()
    data = _fake_data(tmp_path)
    files = dict(mod.training_files(data, None))
    scared = [n for n in files if n.startswith("data/scared_d9_640/")]
    frames = [n for n in scared if n.endswith(".jpg")]
    assert len(frames) == 200  # frames 1-100, left and right; 101-191 are evaluation data
    assert "data/scared_d9_640/left/frame_00100.jpg" in files
    assert "data/scared_d9_640/left/frame_00101.jpg" not in files
    assert not any("pseudo_gt" in n for n in files)
    assert "data/train_extra/src_a/x.jpg" in files and "data/laparoscopy_cholecystectomy/endo.mp4" in files  # fmt: skip
    (data / "scared_d9_640" / "right" / "frame_00050.jpg").unlink()
    with pytest.raises(FileNotFoundError, match="frame_00050"):
        mod.training_files(data, None)


def test_bundle_writes_bins_links_and_the_plan(tmp_path, monkeypatch, capsys):
    mod = _load()
    data = _fake_data(tmp_path, frame_bytes=20_000)  # 4 MB of frames
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    (wheels / "e2cnn-0.2.3-py3-none-any.whl").write_bytes(b"w" * 1000)
    out = tmp_path / ".device"
    monkeypatch.setattr(mod, "tree_bytes", lambda root: 0)
    (out / "b9").mkdir(parents=True)  # an earlier bundle's bin: removed, never carried along
    (out / "b9" / "BIN.json").write_text("{}")
    argv = ["--data", str(data), "--no-synth", "--wheels", str(wheels), "--out", str(out),
            "--limit-mib", "2.5", "--margin-mib", "1"]  # fmt: skip
    assert mod.main(argv) == 0
    plan = json.loads((out / "plan.json").read_text())
    n = len(plan["bins"])
    assert n == 3 and all(b["mib"] <= 1.5 for b in plan["bins"])
    assert not (out / "b9").exists()
    assert [c["command"].split()[2] for c in plan["calls"]] == ["stage"] * (n - 1) + ["train"]
    assert plan["calls"][-1]["carry"] == [f".device/b{n}"]
    placed = {}
    for k in range(1, n + 1):
        meta = json.loads((out / f"b{k}" / "BIN.json").read_text())
        assert (meta["bin"], meta["of"]) == (k, n)
        for name in meta["files"]:
            placed[name] = out / f"b{k}" / name
    assert len(placed) == 200 + 6 + 1  # frames, the other sources' files, the wheel
    last = json.loads((out / f"b{n}" / "BIN.json").read_text())["files"]
    assert "wheels/e2cnn-0.2.3-py3-none-any.whl" in last  # with the training call
    src = data / "scared_d9_640" / "left" / "frame_00001.jpg"
    assert os.path.samefile(placed["data/scared_d9_640/left/frame_00001.jpg"], src)  # a link
    assert "call 3/3" in capsys.readouterr().out
    # a tree too large for any data: a clear refusal, nothing written
    monkeypatch.setattr(mod, "tree_bytes", lambda root: int(63.5 * MIB))
    assert mod.main(argv[:-4] + ["--out", str(tmp_path / "none")]) == 2
    assert "no room left" in capsys.readouterr().err and not (tmp_path / "none").exists()
    assert mod.main(["--data", str(tmp_path / "nothing"), "--check"]) == 2


def _wheel(path: Path) -> None:
    """A minimal wheel of a package `ride_device_probe`."""
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("ride_device_probe/__init__.py", "OK = True\n")
        di = "ride_device_probe-0.1.dist-info"
        z.writestr(f"{di}/METADATA", "Metadata-Version: 2.1\nName: ride-device-probe\nVersion: 0.1\n")  # fmt: skip
        z.writestr(f"{di}/WHEEL", "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n")  # fmt: skip
        z.writestr(f"{di}/RECORD", "")


def _device(args, bins, work, out=None, extra_env=None, timeout=60):
    env = dict(os.environ, DEVICE_BINS=str(bins), DEVICE_WORK=str(work), PYTHON=sys.executable)
    env.pop("OUT", None)
    if out is not None:
        env["OUT"] = str(out)
    env.update(extra_env or {})
    return subprocess.run(["bash", str(ROOT / "tools" / "device_gpu.sh"), *args],
                          capture_output=True, text=True, timeout=timeout, env=env)  # fmt: skip


def test_device_gpu_refuses_missing_bins(tmp_path):
    bins = tmp_path / "bins"
    r = _device(["stage"], bins, tmp_path / "w")
    assert r.returncode == 0 and "no bins" in r.stdout
    (bins / "b1").mkdir(parents=True)
    (bins / "b1" / "BIN.json").write_text(json.dumps({"bin": 1, "of": 2, "files": []}))
    r = _device(["stage"], bins, tmp_path / "w")
    assert "bin 1 of 2: here" in r.stdout and "bin 2 of 2: MISSING" in r.stdout
    r = _device(["train", "ride-tiny"], bins, tmp_path / "w")
    assert r.returncode == 2 and "bins missing" in r.stderr
    assert _device(["bogus"], bins, tmp_path / "w").returncode == 2
    h = _device(["--help"], bins, tmp_path / "w")
    assert h.returncode == 0 and "usage:" in h.stdout


def test_device_gpu_trains_from_the_bins_and_returns_the_run(tmp_path):
    """Two bins (one with a wheel, one with data) -> the wheel installed on PYTHONPATH, the
    data laid out as one folder, a short CPU run, and its files in $OUT."""
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    import cv2

    from tests.test_train_loop import texture

    bins, work, out = tmp_path / "bins", tmp_path / "work", tmp_path / "out"
    (bins / "b1" / "wheels").mkdir(parents=True)
    _wheel(bins / "b1" / "wheels" / "ride_device_probe-0.1-py3-none-any.whl")
    imgs = bins / "b2" / "data" / "imgs"
    imgs.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(imgs / f"f{i}.png"), texture(i))
    for k in (1, 2):
        (bins / f"b{k}" / "BIN.json").write_text(json.dumps({"bin": k, "of": 2, "files": []}))
    out.mkdir()
    args = ["train", "ride-tiny", "--minutes", "0.2", "--device", "cpu", "--crop-size", "52",
            "--block", "128", "--val-every", "0", "--holdout-every", "0", "--threads", "1"]  # fmt: skip
    # the sources: the bins' data folder as the device lays it out
    r = _device(args, bins, work, out, {"TRAIN_SOURCES": str(work / "data" / "imgs")}, timeout=300)  # fmt: skip
    assert r.returncode == 0, (r.stdout[-1500:], r.stderr[-1500:])
    assert (work / "site" / "ride_device_probe" / "__init__.py").is_file()
    assert (work / "data" / "imgs" / "f0.png").is_symlink()
    for f in ("last.pt", "train.csv", "config.json", "train_gpu.txt", "train.log"):
        assert (out / f).is_file(), f
    assert "device: cpu" in (out / "train_gpu.txt").read_text()
    assert "time limit of 10 s reached" in (out / "train.log").read_text()
    assert len(list(out.iterdir())) <= 8  # what a device call brings back


def test_device_gpu_speed_writes_the_table_into_out(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    bins, out = tmp_path / "bins", tmp_path / "out"
    (bins / "b1" / "wheels").mkdir(parents=True)
    _wheel(bins / "b1" / "wheels" / "ride_device_probe-0.1-py3-none-any.whl")
    args = ["speed", "--dry-run", "--backend", "torch", "--models", "ride-t"]
    r = _device(args, bins, tmp_path / "work", out, timeout=300)
    assert r.returncode == 0, (r.stdout[-1500:], r.stderr[-1500:])
    assert (tmp_path / "work" / "site" / "ride_device_probe").is_dir()
    assert "| ride-t | trained | fp32 | torch cpu |" in (out / "gpu.md").read_text()
    assert (out / "gpu_speed.json").is_file()


def test_the_tree_leaves_room_for_the_training_data():
    """A device call carries 64 MiB with the working tree: at 45 MiB of tree the ~50 MiB of
    real training data still travel in three calls (tools/device_bundle.py). Finished
    experiments' states belong at the tag training-states-archive, not in the tree."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    tree = _load().tree_bytes(ROOT)
    assert tree < 45 * MIB, f"the working tree is {tree / MIB:.1f} MiB"
