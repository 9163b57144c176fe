"""tools/gpu_speed.py: without CUDA it refuses to write a table; its dry run (CPU, tiny
sizes) goes through every step and writes one."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("gpu_speed", ROOT / "tools" / "gpu_speed.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gpu_speed"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_without_cuda_nothing_is_written(tmp_path, monkeypatch, capsys):
    mod = _load()
    monkeypatch.setattr(mod, "cuda_available", lambda: False)
    out = tmp_path / "gpu.md"
    assert mod.main(["-o", str(out)]) == 3
    assert not out.exists() and "CUDAExecutionProvider" in capsys.readouterr().err


def test_dry_run_writes_the_table(tmp_path):
    pytest.importorskip("onnxconverter_common")
    mod = _load()
    out, js = tmp_path / "gpu.md", tmp_path / "gpu.json"
    assert mod.main(["--dry-run", "--models", "ride-t", "-o", str(out), "--json", str(js)]) == 0
    text = out.read_text()
    for row in ("| ride-t | trained | fp32 | CPUExecutionProvider |",
                "| ride-t | trained | fp16 |", "| orb | native | 4/4 |"):  # fmt: skip
        assert row in text, text
    import json

    res = json.loads(js.read_text())
    assert all(r.get("fps", 0) > 0 for r in res["extraction"]), res["extraction"]
    assert {r["features"] for r in res["tracker"]} == {"orb", "ride-t"}
    assert all(r["posed"] == 4 for r in res["tracker"])


def test_torch_backend_times_the_exported_module(tmp_path, monkeypatch, capsys):
    """--backend torch (the device machines' fallback: PyTorch with CUDA, onnxruntime
    without): the network's rows come from PyTorch; without CUDA in PyTorch it refuses."""
    pytest.importorskip("torch")
    pytest.importorskip("e2cnn")
    mod = _load()
    monkeypatch.setattr(mod, "torch_cuda_available", lambda: False)
    assert mod.main(["--backend", "torch", "-o", str(tmp_path / "no.md")]) == 3
    assert "PyTorch has no CUDA" in capsys.readouterr().err and not (tmp_path / "no.md").exists()
    out, js = tmp_path / "gpu.md", tmp_path / "gpu.json"
    argv = ["--dry-run", "--backend", "torch", "--models", "ride-t", "-o", str(out), "--json", str(js)]  # fmt: skip
    assert mod.main(argv) == 0
    text = out.read_text()
    assert "Extraction timed in PyTorch" in text
    assert "| ride-t | trained | fp32 | torch cpu |" in text and "| ride-t | trained | fp16 | torch cpu |" in text  # fmt: skip
    import json

    res = json.loads(js.read_text())
    assert [r["precision"] for r in res["extraction"]] == ["fp32", "fp16"]
    assert all(r["fps"] > 0 and r["network_ms"] > 0 for r in res["extraction"])
    assert {r["features"] for r in res["tracker"]} == {"orb", "ride-t"}
