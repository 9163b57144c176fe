"""Checkpoints, ONNX export files, JSON sidecar and the ``ride-vo export`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")
pytest.importorskip("onnx")

from ride_vo.cli import main as cli_main  # noqa: E402
from ride_vo.errors import InputError  # noqa: E402
from ride_vo.ride import export as ex  # noqa: E402
from ride_vo.ride.network import build_model, dense_outputs  # noqa: E402


def _trained_like(name="ride-tiny"):
    torch.manual_seed(1)
    m = build_model(name).train()
    with torch.no_grad():
        m(torch.rand(2, 1, 50, 50))  # moves BatchNorm running statistics off their defaults
    return m


def test_checkpoint_round_trip_train_and_eval_mode_dicts(tmp_path):
    m = _trained_like()
    path = ex.save_checkpoint(m, tmp_path / "a.pt", info={"step": 7})
    assert m.training  # save_checkpoint restores the mode
    # a state dict taken in train mode (no R2Conv 'filter' buffers) loads as well
    torch.save({"config": m.config.to_dict(), "model": m.state_dict()}, tmp_path / "b.pt")
    m.eval()
    x = torch.rand(1, 1, 45, 53)
    with torch.no_grad():
        ref = m(x)
        for p in (path, tmp_path / "b.pt"):
            loaded = ex.load_checkpoint(p)
            assert not loaded.training
            out = loaded(x)
            assert torch.equal(out[0], ref[0]) and torch.equal(out[1], ref[1])
    assert ex.load_checkpoint(path).checkpoint_info == {"step": 7}


def test_checkpoint_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        ex.load_checkpoint(tmp_path / "missing.pt")
    torch.save({"something": 1}, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="not a ride-vo checkpoint"):
        ex.load_checkpoint(tmp_path / "bad.pt")
    m = build_model("ride-tiny").eval()
    ckpt = {"config": build_model("silk-tiny").config.to_dict(), "model": m.state_dict()}
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not match"):
        ex.load_checkpoint(tmp_path / "mismatch.pt")


def test_sidecar_contents(tmp_path):
    out = ex.export_random("ride-tiny", tmp_path / "t.onnx", training={"note": "x"})
    side = json.loads((tmp_path / "t.json").read_text())
    assert out.is_file() and side["name"] == "ride-tiny"
    assert side["border"] == 18 and side["group_order"] == 8
    assert side["descriptor_dim"] == 16 and side["outputs"] == ["score", "desc_raw"]
    assert side["input"]["scale"] == pytest.approx(1 / 255) and side["input"]["std"] == 1.0
    assert side["training"] == {"weights": "random", "seed": 0, "note": "x"}
    assert side["opset"] >= 17
    silk = ex.export_random("silk-tiny", tmp_path / "s.onnx", layout="dense")
    side = json.loads(silk.with_suffix(".json").read_text())
    assert side["border"] == 9 and side["group_order"] == 1 and not side["equivariant"]
    assert side["outputs"] == ["score", "orientation", "descriptors"]


def test_onnx_graph_has_dynamic_height_width(tmp_path):
    import onnx

    out = ex.export_random("ride-tiny", tmp_path / "t.onnx")
    g = onnx.load(str(out)).graph
    assert len(g.initializer) > 0  # weights inside the one file (no external data)
    dims = [d.dim_param or d.dim_value for d in g.input[0].type.tensor_type.shape.dim]
    assert dims[1] == 1 and isinstance(dims[2], str) and isinstance(dims[3], str)
    assert [o.name for o in g.output] == ["score", "desc_raw"]
    assert not list(tmp_path.glob("*.data"))


def test_export_from_checkpoint_path_keeps_info(tmp_path):
    m = _trained_like()
    ex.save_checkpoint(m, tmp_path / "c.pt", info={"step": 3})
    out = ex.export_onnx(tmp_path / "c.pt", tmp_path / "c.onnx")
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["training"] == {"step": 3}


def test_cli_export_random_and_checkpoint(tmp_path, capsys):
    assert cli_main(["export", "--random", "ride-tiny", "-o", str(tmp_path / "r.onnx")]) == 0
    assert (tmp_path / "r.onnx").is_file() and (tmp_path / "r.json").is_file()
    m = _trained_like()
    ex.save_checkpoint(m, tmp_path / "c.pt")
    assert cli_main(["export", str(tmp_path / "c.pt"), "-o", str(tmp_path / "c.onnx")]) == 0
    side = json.loads((tmp_path / "c.json").read_text())
    assert side["training"]["checkpoint"].endswith("c.pt")
    # the exported file reproduces the checkpoint's network
    import onnxruntime as ort

    x = np.random.default_rng(0).random((1, 1, 41, 47), dtype=np.float32)
    score, raw = ort.InferenceSession(str(tmp_path / "c.onnx")).run(None, {"image": x})
    with torch.no_grad():
        s, _, _ = dense_outputs(m.eval(), torch.from_numpy(x))
    assert np.abs(score - s.numpy()).max() < 1e-5
    capsys.readouterr()
    assert cli_main(["export"]) == 2
    assert "either a CHECKPOINT or --random" in capsys.readouterr().err
    assert cli_main(["export", str(tmp_path / "nope.pt")]) == 2
    assert cli_main(["export", "--random", "nonsense"]) == 2
    assert cli_main(["export", "--random", "ride-tiny", "--opset", "13"]) == 2


def test_cli_info_lists_configurations(capsys, monkeypatch):
    from ride_vo.ride import network

    # every configuration would take e2cnn ~40 s to build on a 2-core machine: two here
    subset = ("ride-t", "silk-tiny")
    original = network.describe_configs
    monkeypatch.setattr(network, "describe_configs", lambda names=None: original(list(subset)))
    assert cli_main(["export", "--info"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("config ")
    for name in subset:
        assert f"\n{name} " in out


def test_checkpoint_of_the_trainer_layout_loads_with_its_info(tmp_path):
    """The training loop's checkpoints carry top-level keys instead of 'info'."""
    m = _trained_like()
    ex.save_checkpoint(m, tmp_path / "x.pt")
    ck = torch.load(tmp_path / "x.pt", weights_only=False)
    del ck["info"]
    ck.update(
        {
            "iteration": 50,
            "best": [0.5, 10],
            "torch_rng": torch.get_rng_state(),
            "optimizer": {"state": {}},
        }
    )
    torch.save(ck, tmp_path / "t.pt")
    loaded = ex.load_checkpoint(tmp_path / "t.pt")
    assert loaded.checkpoint_info == {"iteration": 50, "best": [0.5, 10]}
