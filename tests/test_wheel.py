"""A wheel built from the repository carries the shipped models: installed into a fresh
environment, ``ride-vo run`` tracks with ride-p (on the CPU) by default.

Nothing is downloaded: the wheel is built with this environment's setuptools
(``--no-build-isolation --no-index``), the fresh venv (``--without-pip``) reaches the
dependencies through a ``.pth`` line naming this environment's site-packages (a folder
added by a ``.pth`` line has its own ``.pth`` files ignored, so the editable install's
finder is not active there), and the wheel goes in with ``--no-deps``. Everything runs
from a temporary folder, so the source tree is not importable.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from tracker_scene import make_sequence

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 120):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} -> {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory) -> dict[str, Path]:
    for mod in ("setuptools", "pip", "venv"):
        if importlib.util.find_spec(mod) is None:
            pytest.skip(f"{mod} is not installed in {sys.prefix}: cannot build a wheel offline")
    st = importlib.metadata.version("setuptools")  # not imported here: it patches distutils
    version = tuple(int(v) for v in st.split(".")[:2] if v.isdigit())
    if version < (70, 1) and importlib.util.find_spec("wheel") is None:  # no bdist_wheel
        pytest.skip(
            f"setuptools {st} in {sys.prefix} cannot build wheels without the wheel "
            "package (pip install -e '.[test]' installs setuptools>=77)"
        )
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy, so the build leaves no build/ or egg-info in the repository
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "ride_vo", src / "ride_vo", ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", dist, src],
        cwd=tmp,
    )
    (whl,) = dist.glob("ride_vo-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    py = venv / "bin" / "python"
    site = Path(
        _run(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp
        ).stdout.strip()
    )
    deps = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site / "_ride_vo_test_deps.pth").write_text("".join(f"{d}\n" for d in deps))
    _run([*pip, "--python", py, "install", "--no-deps", "--no-index", "-q", whl], cwd=tmp)
    env = {k: v for k, v in os.environ.items() if k not in ("RIDE_VO_MODEL_DIR", "PYTHONPATH")}
    return {"tmp": tmp, "wheel": whl, "venv": venv, "py": py, "site": site, "env": env}


def test_wheel_carries_the_shipped_models(wheel_env) -> None:
    names = set(zipfile.ZipFile(wheel_env["wheel"]).namelist())
    for name in ("ride-t", "ride-p", "silk-t"):
        assert f"ride_vo/models/{name}.onnx" in names
        assert f"ride_vo/models/{name}.json" in names
    assert not any(n.endswith(".pt") for n in names)  # torch checkpoints stay in model/
    (lic,) = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
    assert "MIT License" in zipfile.ZipFile(wheel_env["wheel"]).read(lic).decode()


def test_installed_package_finds_its_models(wheel_env) -> None:
    code = (
        "import json, ride_vo.features as f; "
        "print(json.dumps([f.__file__, str(f.packaged_model_dir()), str(f.default_model_path('ride-t')),"
        " {i.name: i.available for i in f.available_extractors()}]))"
    )
    py, tmp, env = wheel_env["py"], wheel_env["tmp"], wheel_env["env"]
    mod, packaged, default, avail = json.loads(_run([py, "-c", code], cwd=tmp, env=env).stdout)
    site = wheel_env["site"]
    assert Path(mod).is_relative_to(site), f"ride_vo imported from {mod}, not the wheel"
    assert Path(packaged) == site / "ride_vo" / "models"
    assert Path(default) == site / "ride_vo" / "models" / "ride-t.onnx"
    assert avail["ride-t"] and avail["silk-t"]
    # RIDE_VO_MODEL_DIR still overrides the packaged folder
    other = tmp / "other_models"
    other.mkdir(exist_ok=True)
    out = _run([py, "-c", code], cwd=tmp, env={**env, "RIDE_VO_MODEL_DIR": str(other)}).stdout
    _, _, default, avail = json.loads(out)
    assert Path(default) == other / "ride-t.onnx" and not avail["ride-t"]


def test_installed_ride_vo_run_uses_ride_p_by_default(wheel_env) -> None:
    tmp, env = wheel_env["tmp"], wheel_env["env"]
    seq, _ = make_sequence(tmp / "seq", n_frames=3)
    out = tmp / "run"
    exe = wheel_env["venv"] / "bin" / "ride-vo"
    r = _run([exe, "run", seq, "-o", out, "--no-record", "-q"], cwd=tmp, env=env, timeout=300)
    assert "Traceback" not in r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "finished"
    # auto on the CPU: the lighter ride-p at 320 px, with its int8 copy and peak alignment
    assert s["features"]["requested"] == "auto" and s["features"]["name"] == "ride-p"
    models = wheel_env["site"] / "ride_vo" / "models"
    assert str(models / "ride-p.onnx") in s["features"]["note"]
    assert s["features"]["alignment"] == "peak"
    assert s["frames_posed"] == 3
