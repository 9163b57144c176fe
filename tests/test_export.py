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


# ---- bad input to ``ride-vo export``: one line, exit 2, nothing written ------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    ex.save_checkpoint(_trained_like(), path)
    return path


def _files(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(capsys, *words) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err, err
    assert err.startswith("ride-vo export: error: "), err
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, err
    return err


@pytest.mark.parametrize(
    "config, words",
    [
        ({"name": "nope"}, ["missing 'fields'"]),
        ({"fields": "abc"}, ["'fields'"]),
        ({"group_order": 0}, ["'group_order'"]),
        ({"fields": [1, 1, 2]}, ["'fields'"]),
        ({"head_fields": -2}, ["'head_fields'"]),
    ],
)
def test_cli_export_refuses_a_checkpoint_with_a_bad_network_config(tmp_path, capsys, config, words):
    base = build_model("ride-tiny").config.to_dict()
    ck = tmp_path / "bad.pt"
    cfg = config if "name" in config else {**base, **config}
    torch.save({"config": cfg, "model": build_model("ride-tiny").state_dict()}, ck)
    out = tmp_path / "out"
    out.mkdir()
    assert cli_main(["export", str(ck), "-o", str(out / "x.onnx")]) == 2
    _one_line_error(capsys, str(ck), "configuration", *words)
    assert not list(out.iterdir())


def test_cli_export_refuses_an_opset_the_exporter_does_not_support(tmp_path, capsys):
    from ride_vo.commands.export import max_opset

    high = max_opset()
    assert high is not None and high >= 17
    for opset in (high + 1, 999):
        args = ["export", "--random", "ride-tiny", "-o", str(tmp_path / "x.onnx")]
        assert cli_main([*args, "--opset", str(opset)]) == 2
        _one_line_error(capsys, f"--opset {opset}", f"17-{high}")
    assert cli_main(["export", "--random", "ride-tiny", "--opset", "13"]) == 2
    _one_line_error(capsys, "--opset 13")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "flag, value", [("--std", "0"), ("--std", "-1"), ("--std", "nan"), ("--mean", "inf")]
)
def test_cli_export_refuses_a_meaningless_input_normalisation(tmp_path, capsys, flag, value):
    args = ["export", "--random", "ride-tiny", "-o", str(tmp_path / "x.onnx"), flag, value]
    assert cli_main(args) == 2
    _one_line_error(capsys, flag)
    assert not list(tmp_path.iterdir())


def test_cli_export_an_onnx_input_is_split_beside_itself_and_refuses_o(tmp_path, capsys):
    src = ex.export_random("ride-tiny", tmp_path / "m.onnx", sparse_head=False)
    before = _files(tmp_path)
    # -o without --int8 wrote nothing and said nothing (exit 0): now one line naming -o
    assert cli_main(["export", str(src), "-o", str(tmp_path / "y.onnx")]) == 2
    _one_line_error(capsys, "-o", "m.trunk.onnx", "--int8")
    assert _files(tmp_path) == before
    # without -o it is split as is, beside itself (as the help and docs say)
    assert cli_main(["export", str(src)]) == 0
    assert (tmp_path / "m.trunk.onnx").is_file() and (tmp_path / "m.head.onnx").is_file()


@pytest.fixture
def calibration_folder(tmp_path):
    import cv2

    folder = tmp_path / "calib"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(1, 4):
        img = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.uint8), (5, 5), 1.5)
        cv2.imwrite(str(folder / f"frame_{k:05d}.png"), img)
    return folder


@pytest.mark.parametrize(
    "bad, words",
    [
        (["--int8", "{missing}"], ["--int8", "not a folder"]),
        (["--int8", "{empty}"], ["--int8", "no images"]),
        (["--int8", "{unreadable}", "--calibration-frames", "1-1"], ["--int8", "cannot read"]),
        (["--int8", "{calib}", "--calibration-frames", "abc"], ["--calibration-frames"]),
        (["--int8", "{calib}", "--calibration-frames", "3-1"], ["--calibration-frames"]),
        (["--int8", "{calib}", "--calibration-frames", "0-2"], ["--calibration-frames"]),
        (["--int8", "{calib}", "--calibration-frames", "1-9"], ["--calibration-frames", "1-3"]),
        (
            ["--int8", "{calib}", "--calibration-frames", "1-3", "--calibration-count", "0"],
            ["--calibration-count"],
        ),
        (
            ["--int8", "{calib}", "--calibration-frames", "1-3", "--calibration-size", "-1"],
            ["--calibration-size"],
        ),
        (
            ["--int8", "{calib}", "--calibration-frames", "1-3", "--calibration-size", "20"],
            ["--calibration-size", "small"],
        ),
    ],
)
@pytest.mark.parametrize("with_o", [True, False])
def test_cli_export_a_bad_int8_argument_leaves_the_outputs_untouched(
    tmp_path, capsys, monkeypatch, tiny_checkpoint, calibration_folder, bad, words, with_o
):
    """Every --int8 argument is checked before the fp32 model is written: a bad one used
    to overwrite the existing <config>.onnx (without -o the package's own) first."""
    models = tmp_path / "models"
    models.mkdir()
    # without -o the model goes to $RIDE_VO_MODEL_DIR: never the package's ride_vo/models/
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(models))
    for name in ("ride-tiny.onnx", "ride-tiny.json", "ride-tiny.int8.onnx", "ride-tiny.int8.json"):
        (models / name).write_text(f"existing {name}\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "unreadable").mkdir()
    (tmp_path / "unreadable" / "frame_00001.png").write_text("not a png")
    where = {
        "missing": tmp_path / "missing",
        "empty": tmp_path / "empty",
        "unreadable": tmp_path / "unreadable",
        "calib": calibration_folder,
    }
    bad = [a.format(**where) for a in bad]
    before = _files(models)
    args = ["export", str(tiny_checkpoint), *bad]
    if with_o:
        args += ["-o", str(models / "ride-tiny.onnx")]
    assert cli_main(args) == 2
    _one_line_error(capsys, *words)
    assert _files(models) == before


def test_cli_export_int8_of_an_onnx_input_refuses_to_overwrite_it(
    tmp_path, capsys, calibration_folder
):
    src = ex.export_random("ride-tiny", tmp_path / "m.onnx", sparse_head=False)
    before = _files(tmp_path)
    args = ["export", str(src), "--int8", str(calibration_folder), "--calibration-frames", "1-3"]
    assert cli_main([*args, "-o", str(src)]) == 2
    _one_line_error(capsys, "-o", "input model itself")
    assert _files(tmp_path) == before


def test_cli_export_checkpoint_with_int8_writes_both(tmp_path, tiny_checkpoint, calibration_folder):
    out = tmp_path / "out" / "x.onnx"
    args = ["export", str(tiny_checkpoint), "-o", str(out), "--int8", str(calibration_folder),
            "--calibration-frames", "1-3", "--calibration-count", "2"]  # fmt: skip
    assert cli_main(args) == 0
    meta = json.loads((tmp_path / "out" / "x.int8.json").read_text())
    assert meta["precision"] == "int8"
    files = meta["quantization"]["calibration_frames"]["files"]
    assert files == ["frame_00001.png", "frame_00003.png"]
    assert out.is_file() and (tmp_path / "out" / "x.int8.onnx").is_file()


def test_cli_export_refuses_to_calibrate_on_evaluation_frames(tmp_path, capsys, monkeypatch):
    """Frames 101-191 of scared_d9_640 are evaluation data (the training loader refuses
    them): --int8 calibration on them is refused before anything is written; frames
    1-100 of the same folder are fine."""
    import cv2

    from ride_vo.commands.export import calibration_images

    left = tmp_path / "scared_d9_640" / "left"
    left.mkdir(parents=True)
    img = np.full((48, 64), 128, np.uint8)
    for k in range(1, 106):
        cv2.imwrite(str(left / f"frame_{k:05d}.png"), img)
    models = tmp_path / "models"
    models.mkdir()
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(models))
    data = str(tmp_path / "scared_d9_640")
    for frames in ("95-105", "101-105"):
        args = ["export", "--random", "ride-tiny", "--int8", data, "--calibration-frames", frames]
        assert cli_main(args) == 2
        _one_line_error(capsys, f"--calibration-frames {frames}", "101-105", "evaluation data",
                        "1-100")  # fmt: skip
        assert not any(models.iterdir())
    assert len(calibration_images(tmp_path / "scared_d9_640", "1-100", 8)) == 8


def test_cli_export_refuses_an_output_that_is_not_an_onnx_name(tmp_path, capsys):
    """``-o net.bin`` beside net.onnx used to write net.json (net.onnx's sidecar) and delete
    net.onnx's split: an extractor then loaded one graph with another's metadata."""
    d = tmp_path / "ex3"
    assert cli_main(["export", "--random", "ride-tiny", "-o", str(d / "net.onnx")]) == 0
    capsys.readouterr()
    before = _files(d)
    assert cli_main(["export", "--random", "silk-tiny", "-o", str(d / "net.bin")]) == 2
    _one_line_error(capsys, "net.bin", "must end in .onnx")
    for name in ("net.trunk.onnx", "net.head.onnx"):  # another model's split file
        assert cli_main(["export", "--random", "silk-tiny", "-o", str(d / name)]) == 2
        _one_line_error(capsys, name, "split file", "net.onnx")
    (tmp_path / "f.onnx").mkdir()
    assert cli_main(["export", "--random", "silk-tiny", "-o", str(tmp_path / "f.onnx")]) == 2
    _one_line_error(capsys, "f.onnx", "is a folder")
    assert _files(d) == before
    with pytest.raises(InputError, match="must end in .onnx"):
        ex.export_random("silk-tiny", d / "net.bin")
    assert _files(d) == before


def test_cli_export_replaces_an_existing_model_only_with_overwrite_and_says_so(
    tmp_path, capsys, monkeypatch
):
    """Without -o the export goes to the model folder (by default the shipped models):
    replacing a model there, and removing its int8 copy, needs --overwrite, and the files
    replaced or removed are named."""
    models = tmp_path / "models"
    models.mkdir()
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(models))
    names = ["ride-tiny.onnx", "ride-tiny.json", "ride-tiny.int8.onnx", "ride-tiny.int8.json"]
    for name in names + ["other.onnx", "other.json"]:
        (models / name).write_text(f"existing {name}\n")
    before = _files(models)
    assert cli_main(["export", "--random", "ride-tiny"]) == 2
    _one_line_error(capsys, *names, "--overwrite")
    assert _files(models) == before
    assert cli_main(["export", "--random", "ride-tiny", "--overwrite"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == (
        f"replaced ride-tiny.onnx, ride-tiny.json in {models}; "
        f"removed ride-tiny.int8.onnx, ride-tiny.int8.json in {models}"
    )
    assert (models / "ride-tiny.trunk.onnx").is_file()
    assert not (models / "ride-tiny.int8.onnx").exists()
    assert _files(models)["other.onnx"] == before["other.onnx"]
    # an export into a fresh place needs no --overwrite and reports nothing replaced
    assert cli_main(["export", "--random", "ride-tiny", "-o", str(tmp_path / "new.onnx")]) == 0
    assert "replaced" not in capsys.readouterr().out


def test_cli_export_int8_of_an_onnx_input_replaces_an_int8_copy_only_with_overwrite(
    tmp_path, capsys, calibration_folder
):
    src = ex.export_random("ride-tiny", tmp_path / "m.onnx")
    args = ["export", str(src), "--int8", str(calibration_folder), "--calibration-frames", "1-3"]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert "replaced m.trunk.onnx, m.trunk.json, m.head.onnx" in out  # its own split, redone
    assert "calibrated on 3 frames" in out  # the default 8, of the 3 there are
    before = _files(tmp_path)
    assert cli_main(args) == 2
    _one_line_error(capsys, "m.int8.onnx", "m.int8.trunk.onnx", "--overwrite")
    assert _files(tmp_path) == before
    # -o onto another model is refused alike
    other = ex.export_random("silk-tiny", tmp_path / "o" / "other.onnx")
    before = _files(tmp_path)
    assert cli_main([*args, "-o", str(other)]) == 2
    _one_line_error(capsys, "other.onnx", "other.json", "--overwrite")
    assert _files(tmp_path) == before
    assert cli_main([*args, "--overwrite"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    split, int8 = "m.trunk.onnx, m.trunk.json, m.head.onnx", "m.int8.onnx, m.int8.json"
    assert last == f"replaced {split}, {int8}, m.int8.trunk.onnx, m.int8.trunk.json in {tmp_path}"


def test_cli_export_says_a_checkpoint_that_is_a_folder_is_a_folder(tmp_path, capsys):
    (tmp_path / "ex").mkdir()
    assert cli_main(["export", str(tmp_path / "ex"), "-o", str(tmp_path / "x.onnx")]) == 2
    _one_line_error(capsys, "is a folder", "checkpoint", ".pt")
    (tmp_path / "d.onnx").mkdir()
    assert cli_main(["export", str(tmp_path / "d.onnx")]) == 2
    _one_line_error(capsys, "d.onnx", "is a folder")
    assert not (tmp_path / "x.onnx").exists()


@pytest.mark.parametrize(
    "source, extra, words",
    [
        ("random", ["--calibration-count", "3"], ["--calibration-count", "--int8 only"]),
        ("random", ["--calibration-frames", "1-3"], ["--calibration-frames", "--int8 only"]),
        ("tiny", ["--calibration-size", "0"], ["--calibration-size", "--int8 only"]),
        ("random", ["--calibration-method", "entropy"], ["--calibration-method", "--int8 only"]),
        ("random", ["--int8", "{calib}", "--calibration-count", "1000"], ["1000", "1-100"]),
        ("tiny", ["--seed", "3"], ["--seed", "--random only"]),
        ("onnx", ["--opset", "18"], ["--opset", "no effect on an .onnx input"]),
        ("onnx", ["--layout", "dense"], ["--layout", "no effect on an .onnx input"]),
        ("onnx", ["--std", "2"], ["--std", "no effect on an .onnx input"]),
    ],
)
def test_cli_export_refuses_options_that_would_have_no_effect(
    tmp_path, capsys, tiny_checkpoint, calibration_folder, source, extra, words
):
    """An option that the export would ignore (a calibration option without --int8, a seed
    without --random, a graph option with an .onnx input), or a --calibration-count above
    the frames of --calibration-frames, is refused before anything is written."""
    src = ex.export_random("ride-tiny", tmp_path / "m.onnx", sparse_head=False)
    extra = [a.format(calib=calibration_folder) for a in extra]
    args = {
        "random": ["--random", "ride-tiny", "-o", str(tmp_path / "out.onnx")],
        "tiny": [str(tiny_checkpoint), "-o", str(tmp_path / "out.onnx")],
        "onnx": [str(src)],
    }[source]
    before = _files(tmp_path)
    assert cli_main(["export", *args, *extra]) == 2
    _one_line_error(capsys, *words)
    assert _files(tmp_path) == before
