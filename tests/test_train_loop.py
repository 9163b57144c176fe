"""Training loop: losses go down on a fixed batch, exact resume, CLI, DDP with gloo."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.network import build_model, is_rebuildable  # noqa: E402
from ride_vo.ride.train.data import ImageSource  # noqa: E402
from ride_vo.ride.train.trainer import (  # noqa: E402
    PairSampler,
    TrainConfig,
    Trainer,
    batch_losses,
    collate,
    load_eval_state_dict,
)

CROP = 52


def texture(seed: int, size: int = 160) -> np.ndarray:
    """A smooth random texture with blobs (uint8), so that pairs are matchable."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 2.0)
    for _ in range(40):
        c = tuple(int(v) for v in rng.integers(0, size, 2))
        cv2.circle(img, c, int(rng.integers(2, 8)), float(rng.random()), -1)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    return img.astype(np.uint8)


def sources() -> list[ImageSource]:
    return [ImageSource("tex", [texture(s) for s in range(3)], ["a", "b", "c"])]


def tiny_config(**kw) -> TrainConfig:
    # float32 unless a test asks otherwise: "auto" would depend on the machine's CPU
    base = dict(model="ride-tiny", crop=CROP, batch=1, val_pairs=0, progress=False, block=128,
                precision="fp32")  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)


def test_a_few_iterations_reduce_every_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = build_model("ride-tiny").train()
    tc = tiny_config()
    sampler = PairSampler(sources(), CROP, model.config.border, 8, seed=3)
    batch = collate(sampler.pairs(0, 2))
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    no_amp = lambda: torch.autocast("cpu", enabled=False)  # noqa: E731
    first = None
    for _ in range(12):
        t = batch_losses(model, batch, tc, no_amp)
        if first is None:
            first = {k: float(v) for k, v in t.items()}
        opt.zero_grad()
        t["loss"].backward()
        opt.step()
    last = {k: float(v) for k, v in batch_losses(model, batch, tc, no_amp).items()}
    for k in ("orientation", "description", "keypoint", "loss"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_resume_gives_the_same_next_loss(tmp_path: Path):
    src = sources()
    a = Trainer(tiny_config(), src, [], tmp_path / "a")
    for _ in range(3):
        a.step()
    a.save("last.pt")
    expected = [a.step() for _ in range(2)]
    b = Trainer(tiny_config(seed=0), src, [], tmp_path / "b")
    b.load(tmp_path / "a" / "last.pt")
    assert b.iteration == 3
    got = [b.step() for _ in range(2)]
    for e, g in zip(expected, got):
        for k in ("loss", "orientation", "description", "keypoint"):
            assert g[k] == pytest.approx(e[k], rel=1e-6, abs=1e-7), k


def test_resume_with_other_data_restarts_the_best(tmp_path: Path):
    src = sources()
    tc = tiny_config(val_every=2, val_pairs=1, val_topk=50)
    a = Trainer(tc, src, src, tmp_path, data_description=["old"])
    a.fit(2)
    assert a.best is not None
    a.save("last.pt")
    same = Trainer(tc, src, src, tmp_path, data_description=["old"])
    same.load(tmp_path / "last.pt")
    assert same.best == a.best and same.data_history == []
    b = Trainer(tc, src, src, tmp_path, data_description=["old", "renders"])
    b.load(tmp_path / "last.pt")
    assert b.iteration == 2 and b.best is None
    assert b.data_history == [{"until_iteration": 2, "data": ["old"]}]
    b.save("last.pt")
    ck = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ck["data_history"] == b.data_history and ck["data"] == ["old", "renders"]


def test_interrupt_saves_the_last_checkpoint(tmp_path: Path):
    t = Trainer(tiny_config(), sources(), [], tmp_path)
    real_step, calls = t.step, []

    def step():
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_step()

    t.step = step
    with pytest.raises(KeyboardInterrupt):
        t.fit(10)
    ck = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ck["iteration"] == 2


def test_fit_writes_logs_validation_and_checkpoints(tmp_path: Path):
    src = sources()
    tc = tiny_config(val_every=2, val_pairs=1, log_every=1, val_topk=50)
    t = Trainer(tc, src, src, tmp_path)
    t.fit(4)
    for name in ("last.pt", "best.pt", "train.csv", "val.csv", "config.json", "curves.png"):
        assert (tmp_path / name).exists(), name
    rows = (tmp_path / "val.csv").read_text().splitlines()
    assert len(rows) == 3 and "mma3_rot" in rows[0]
    ck = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ck["iteration"] == 4 and ck["config"]["name"] == "ride-tiny"
    # a checkpoint holds no rebuildable entries, and loads into a fresh eval-mode model
    # (filters rebuilt from the parameters) with the same outputs
    assert not [k for k in ck["model"] if is_rebuildable(k)]
    m = build_model(ck["config"]).eval()
    load_eval_state_dict(m, ck["model"])
    t.model.eval()
    x = torch.rand(1, 1, 40, 40)
    with torch.no_grad():
        assert torch.allclose(m(x)[1], t.model(x)[1], atol=1e-5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DDP_SCRIPT = r"""
import os, sys, torch
sys.path.insert(0, {repo!r})
from tests.test_train_loop import sources, tiny_config
from ride_vo.ride.train.trainer import Trainer
torch.set_num_threads(1)
t = Trainer(tiny_config(), sources(), [], {out!r}, device="cpu")
for _ in range(2):
    t.step()
w = torch.cat([p.detach().flatten() for p in t.model.parameters()])
torch.save(w, os.path.join({out!r}, "w%s.pt" % os.environ["RANK"]))
torch.distributed.destroy_process_group()
"""


def test_ddp_two_cpu_processes_with_gloo(tmp_path: Path):
    repo = str(Path(__file__).resolve().parents[1])
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT.format(repo=repo, out=str(tmp_path)))
    port = _free_port()
    procs = []
    for rank in range(2):
        env = dict(os.environ, WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank),
                   MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1")  # fmt: skip
        procs.append(subprocess.Popen([sys.executable, str(script)], env=env))
    for p in procs:
        assert p.wait(timeout=240) == 0
    w0, w1 = torch.load(tmp_path / "w0.pt"), torch.load(tmp_path / "w1.pt")
    # the ranks drew different pairs but gradients were averaged: same weights
    assert torch.allclose(w0, w1, atol=1e-6)
    init = torch.cat([p.detach().flatten() for p in build_model("ride-tiny").parameters()])
    assert not torch.allclose(w0, init)


def test_cli_train_and_resume(tmp_path: Path):
    from ride_vo.cli import main

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"f{i}.png"), texture(i))
    out = tmp_path / "run"
    common = ["train", "--config", "ride-tiny", "--data", str(folder), "--out", str(out),
              "--crop-size", str(CROP), "--batch", "1", "--val-every", "0", "--no-progress",
              "--holdout-every", "0", "--block", "128", "--log-every", "1"]  # fmt: skip
    assert main(common + ["--iterations", "2"]) == 0
    assert main(common + ["--iterations", "2"]) == 2  # refuses to overwrite without --resume
    # counts out of range are one line before anything starts (batch 0 was a traceback)
    for bad in (["--batch", "0"], ["--checkpoint-every", "0"], ["--iterations", "-1"],
                ["--batch", "1000000"], ["--threads", "100000"]):  # fmt: skip
        assert main([*common, "--iterations", "2", *bad, "--out", str(tmp_path / "x")]) == 2
        assert not (tmp_path / "x").exists()
    assert main(common + ["--iterations", "3", "--resume"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["iteration"] == 3
    rows = (out / "train.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_from_a_committed_state_is_bit_identical(tmp_path: Path, precision: str):
    """A run stopped, its stripped state copied elsewhere (as committed under
    model/training/) and resumed in a fresh Trainer gives exactly the losses and weights of
    the uninterrupted run, in float32 and under bf16 autocast."""
    import shutil

    src = sources()
    tc = tiny_config(log_every=1, precision=precision)
    whole = Trainer(tc, src, [], tmp_path / "whole")
    assert whole.precision == precision
    whole.fit(6)
    part = Trainer(tc, src, [], tmp_path / "part")
    part.fit(3)
    part.save("last.pt")
    committed = tmp_path / "committed"
    shutil.copytree(tmp_path / "part", committed)
    ck = torch.load(committed / "last.pt", weights_only=False)
    assert not [k for k in ck["model"] if is_rebuildable(k)]
    assert {"optimizer", "scaler", "torch_rng", "iteration", "best"} <= set(ck)
    assert ck["train_config"]["precision"] == precision
    resumed = Trainer(tc, src, [], committed)
    resumed.load(committed / "last.pt")
    assert resumed.iteration == 3
    resumed.fit(6)

    def losses(folder: Path) -> list[list[str]]:
        rows = (folder / "train.csv").read_text().splitlines()
        head = rows[0].split(",")
        keep = [head.index(k) for k in ("iteration", "loss", "orientation", "description")]
        return [[r.split(",")[i] for i in keep] for r in rows[1:]]

    assert losses(committed) == losses(tmp_path / "whole")
    for a, b in zip(whole.model.parameters(), resumed.model.parameters()):
        assert torch.equal(a, b)
    for sa, sb in zip(whole.opt.state.values(), resumed.opt.state.values()):
        assert torch.equal(sa["exp_avg"], sb["exp_avg"])


def test_learning_rate_schedules():
    from ride_vo.ride.train.trainer import learning_rate

    const = tiny_config(lr=1e-4)
    assert learning_rate(const, 0) == learning_rate(const, 5000) == 1e-4
    cos = tiny_config(lr=1e-3, lr_schedule="cosine", warmup=100, schedule_start=4000,
                      schedule_end=10100, lr_min=1e-5)  # fmt: skip
    assert learning_rate(cos, 4000) == pytest.approx(1e-5)  # first warm-up step: lr / 100
    assert learning_rate(cos, 4099) == pytest.approx(1e-3)
    assert learning_rate(cos, 4100) == pytest.approx(1e-3)
    assert learning_rate(cos, 4100 + 3000) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert learning_rate(cos, 10100) == pytest.approx(1e-5)
    assert learning_rate(cos, 20000) == pytest.approx(1e-5)
    cyc = tiny_config(lr=1e-3, lr_schedule="cosine", warmup=100, schedule_start=8150,
                      schedule_cycle=1050, lr_min=1e-5)  # fmt: skip
    one = tiny_config(lr=1e-3, lr_schedule="cosine", warmup=100, schedule_start=8150,
                      schedule_end=9200, lr_min=1e-5)  # fmt: skip
    for it in (8150, 8249, 8250, 8700, 9199):  # the first cycle is the single decay
        assert learning_rate(cyc, it) == learning_rate(one, it)
        assert learning_rate(cyc, it + 1050) == learning_rate(one, it)  # and so is the next
        assert learning_rate(cyc, it + 5 * 1050) == learning_rate(one, it)
    assert learning_rate(cyc, 9200) == pytest.approx(1e-5)  # a restart: warm-up step 1
    assert learning_rate(cyc, 9199) < 2e-5
    lin = tiny_config(lr=3e-4, lr_schedule="linear", schedule_start=0, schedule_end=100)
    assert learning_rate(lin, 50) == pytest.approx(1.5e-4)
    with pytest.raises(ValueError):
        learning_rate(tiny_config(lr_schedule="step"), 0)


def test_scheduled_run_resumes_bit_identically(tmp_path: Path):
    src = sources()
    kw = dict(log_every=1, lr=3e-3, lr_schedule="cosine", warmup=2, schedule_end=6)
    whole = Trainer(tiny_config(**kw), src, [], tmp_path / "whole")
    whole.fit(6)
    part = Trainer(tiny_config(**kw), src, [], tmp_path / "part")
    part.fit(3)
    resumed = Trainer(tiny_config(**kw), src, [], tmp_path / "part")
    resumed.load(tmp_path / "part" / "last.pt")
    resumed.fit(6)
    assert (tmp_path / "part" / "train.csv").read_text().splitlines()[1:] != []
    for a, b in zip(whole.model.parameters(), resumed.model.parameters()):
        assert torch.equal(a, b)
    rows = [r.split(",") for r in (tmp_path / "whole" / "train.csv").read_text().splitlines()]
    lrs = [float(r[rows[0].index("lr")]) for r in rows[1:]]
    assert (
        lrs[0] == pytest.approx(1.5e-3)
        and lrs[1] == pytest.approx(3e-3)
        and lrs[-1] == pytest.approx(0.5 * 3e-3 * (1 + math.cos(0.75 * math.pi)), rel=1e-5)
    )


def test_precision_auto_follows_the_cpu(monkeypatch):
    import ride_vo.ride.train.trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "cpu_has_native_bf16", lambda: True)
    assert trainer_mod.resolve_precision("auto", "cpu") == "bf16"
    assert trainer_mod.resolve_precision("auto", "cpu", amp=False) == "fp32"
    assert trainer_mod.resolve_precision("auto", "cuda") == "fp16"
    assert trainer_mod.resolve_precision("fp32", "cpu") == "fp32"
    monkeypatch.setattr(trainer_mod, "cpu_has_native_bf16", lambda: False)
    assert trainer_mod.resolve_precision("auto", "cpu") == "fp32"  # the fallback
    assert trainer_mod.resolve_precision("bf16", "cpu") == "bf16"  # asked for: emulated
    with pytest.raises(ValueError, match="CUDA"):
        trainer_mod.resolve_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="precision"):
        trainer_mod.resolve_precision("int8", "cpu")
    t = Trainer(tiny_config(precision="auto"), sources(), [], "unused")
    assert t.precision == "fp32" and t.tc.precision == "fp32"  # recorded as resolved


def test_bf16_runs_the_convolutions_in_bf16_and_keeps_float32_state(tmp_path: Path):
    """Under bf16 autocast the network's outputs are bf16 while e2cnn's expanded filters,
    the weights, Adam's moments and the losses stay float32; the first loss (the same
    pairs, the same initial weights) is the float32 one up to bf16 rounding."""
    from e2cnn.nn import R2Conv

    src = sources()
    a = Trainer(tiny_config(precision="fp32"), src, [], tmp_path / "a")
    b = Trainer(tiny_config(precision="bf16"), src, [], tmp_path / "b")
    x = torch.rand(2, 1, CROP, CROP)
    with b._autocast():
        logits, raw = b.model(x)
        conv = next(m for m in b.model.modules() if isinstance(m, R2Conv))
        assert conv.expand_parameters()[0].dtype == torch.float32
    assert logits.dtype == raw.dtype == torch.bfloat16
    with a._autocast():
        assert a.model(x)[0].dtype == torch.float32
    la, lb = a.step(), b.step()
    for k in ("loss", "orientation", "description", "keypoint"):
        assert np.isfinite(lb[k]) and lb[k] == pytest.approx(la[k], rel=0.05), k
    assert lb["loss"] != la["loss"]  # bf16 did run
    assert all(p.dtype == torch.float32 for p in b.model.parameters())
    assert all(s["exp_avg"].dtype == torch.float32 for s in b.opt.state.values())
    pa = torch.cat([p.detach().flatten() for p in a.model.parameters()])
    pb = torch.cat([p.detach().flatten() for p in b.model.parameters()])
    assert not torch.equal(pa, pb) and torch.allclose(pa, pb, atol=1e-3)


def test_a_log_from_an_older_trainer_is_widened_not_misaligned(tmp_path: Path):
    from ride_vo.ride.train.trainer import TRAIN_FIELDS, _csv_append

    log = tmp_path / "train.csv"
    log.write_text("iteration,elapsed_s,loss\n10,1.0,5.0\n")
    _csv_append(
        log, TRAIN_FIELDS, {"iteration": 20, "elapsed_s": "2.0", "loss": "4.0", "lr": "1e-4"}
    )
    import csv

    rows = list(csv.DictReader(log.open()))
    assert rows[0]["loss"] == "5.0" and rows[0]["lr"] == ""
    assert rows[1]["loss"] == "4.0" and rows[1]["lr"] == "1e-4"


def test_bench_train_step_finds_the_same_losses_in_the_same_tree(tmp_path: Path):
    """tools/bench_train_step.py: both arms load the state and take the same steps; the
    repository as its own baseline must give the same losses, bit for bit."""
    from ride_vo.cli import main

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"f{i}.png"), texture(i))
    out = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--config",
                "ride-tiny",
                "--data",
                str(folder),
                "--out",
                str(out),
                "--crop-size",
                str(CROP),
                "--batch",
                "1",
                "--val-every",
                "0",
                "--no-progress",
                "--holdout-every",
                "0",
                "--block",
                "128",
                "--iterations",
                "2",
            ]
        )  # fmt: skip
        == 0
    )
    root = Path(__file__).resolve().parents[1]
    report = tmp_path / "bench.json"
    r = subprocess.run(
        [
            sys.executable,
            str(root / "tools" / "bench_train_step.py"),
            str(out / "last.pt"),
            "--baseline",
            str(root),
            "--steps",
            "2",
            "--rounds",
            "1",
            "--data",
            str(folder),
            "--work",
            str(tmp_path / "work"),
            "--json",
            str(report),
        ],  # fmt: skip
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "bit for bit: yes" in r.stdout
    res = json.loads(report.read_text())
    assert res["same_losses"] is True
    assert len(res["losses"]["current"]) == 2 and all(
        math.isfinite(v) for v in res["losses"]["current"]
    )
    assert {row["tree"] for row in res["rows"]} == {"current", "baseline"}


def test_bench_train_step_refuses_an_unknown_setting(tmp_path: Path):
    root = Path(__file__).resolve().parents[1]
    state = tmp_path / "last.pt"
    state.write_bytes(b"not read: the settings are checked first")
    r = subprocess.run(
        [sys.executable, str(root / "tools" / "bench_train_step.py"), str(state), "--set", "nope=1"],
        cwd=root, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode != 0
    assert "--set 'nope=1'" in r.stderr and "Traceback" not in r.stderr


# ---- bad input to ``ride-vo train``: one line, exit 2 (3: not available), nothing written


@pytest.fixture
def train_cli(tmp_path: Path):
    """(common arguments of a tiny run, its --out folder)."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"f{i + 1}.png"), texture(i))
    out = tmp_path / "run"
    common = ["train", "--config", "ride-tiny", "--data", str(folder), "--out", str(out),
              "--crop-size", str(CROP), "--batch", "1", "--val-every", "0", "--no-progress",
              "--holdout-every", "0", "--block", "128", "--iterations", "1"]  # fmt: skip
    return common, out


def main_cli(argv: list[str]) -> int:
    from ride_vo.cli import main

    return main(argv)


def _train_error(capsys, *words) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err, err
    assert err.startswith("ride-vo train: error: "), err
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, err
    return err


@pytest.mark.parametrize(
    "bad, flag",
    [
        (["--rotation", "-10"], "--rotation"),
        (["--rotation", "181"], "--rotation"),
        (["--rotation", "nan"], "--rotation"),
        (["--seed", "-1"], "--seed"),
        (["--block", "0"], "--block"),
        (["--log-every", "0"], "--log-every"),
        (["--lambda-o", "nan"], "--lambda-o"),
        (["--lambda-o", "-1"], "--lambda-o"),
        (["--lr", "0"], "--lr"),
        (["--lr", "inf"], "--lr"),
        (["--warmup", "-5"], "--warmup"),
        (["--lr-min", "1"], "--lr-min"),
        (["--lr-min=-0.00001"], "--lr-min"),
        (["--schedule-start", "5", "--schedule-end", "2"], "--schedule-end"),
        (["--schedule-start", "-1"], "--schedule-start"),
        (["--schedule-end", "-1"], "--schedule-end"),
        (["--schedule-cycle", "-3"], "--schedule-cycle"),
        (["--time-limit", "-1"], "--time-limit"),
        (["--time-limit", "inf"], "--time-limit"),
        (["--snapshot-every", "-1"], "--snapshot-every"),
        (["--checkpoint-minutes", "nan"], "--checkpoint-minutes"),
        (["--distill-weight", "nan"], "--distill-weight"),
        (["--max-side", "-3"], "--max-side"),
        (["--video-step", "0"], "--video-step"),
        # the views would be mostly padding (and 100,000 px crops exhaust memory)
        (["--crop-size", "100000"], "--crop-size"),
        (["--device", "foo"], "--device"),
        (["--device", "meta"], "--device"),
    ],
)
def test_cli_train_refuses_a_bad_option(train_cli, capsys, bad, flag):
    common, out = train_cli
    assert main_cli([*common, *bad]) == 2
    _train_error(capsys, flag)
    assert not out.exists()


@pytest.mark.parametrize("spec", ["{d}:0-2", "{d}:-0", "{d}:0-"])
def test_cli_train_data_frame_ranges_are_1_based(train_cli, capsys, spec):
    common, out = train_cli
    folder = common[common.index("--data") + 1]
    assert main_cli([*common, "--data", spec.format(d=folder)]) == 2
    _train_error(capsys, "--data", "1-based")
    assert not out.exists()


def test_cli_train_cuda_where_there_is_none_is_not_available(train_cli, capsys, monkeypatch):
    common, out = train_cli
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device in ("cuda", "cuda:1"):
        assert main_cli([*common, "--device", device]) == 3
        _train_error(capsys, f"--device {device}", "CUDA is not available")
    assert not out.exists()


def test_cli_train_refuses_a_teacher_of_another_layout(train_cli, capsys):
    """ride-t cannot teach ride-tiny (other descriptor fields): refused before the data
    loads, not at the first step."""
    common, out = train_cli
    teacher = Path(__file__).resolve().parents[1] / "model" / "ride-t.pt"
    assert main_cli([*common, "--teacher", str(teacher)]) == 2
    _train_error(capsys, "--teacher", "cannot teach ride-tiny")
    assert not out.exists()


def _bad_checkpoints(folder: Path) -> dict[str, Path]:
    folder.mkdir(exist_ok=True)
    paths = {}
    paths["garbage"] = folder / "garbage.pt"
    paths["garbage"].write_text("not a checkpoint\n")
    paths["no-config"] = folder / "no_config.pt"
    torch.save({"model": {}, "iteration": 3}, paths["no-config"])
    model = build_model("ride-tiny").state_dict()
    paths["no-fields"] = folder / "no_fields.pt"
    torch.save({"config": {"name": "nope"}, "model": model}, paths["no-fields"])
    paths["group-order-0"] = folder / "g0.pt"
    cfg = build_model("ride-tiny").config.to_dict()
    torch.save({"config": {**cfg, "group_order": 0}, "model": model}, paths["group-order-0"])
    return paths


@pytest.mark.parametrize("kind", ["garbage", "no-config", "no-fields", "group-order-0"])
def test_cli_train_refuses_a_bad_init_from_or_resume_checkpoint(
    train_cli, capsys, tmp_path: Path, kind
):
    common, out = train_cli
    bad = _bad_checkpoints(tmp_path / "bad")[kind]
    assert main_cli([*common, "--init-from", str(bad)]) == 2
    _train_error(capsys, "--init-from", str(bad))
    assert not out.exists()
    out.mkdir()
    (out / "last.pt").write_bytes(bad.read_bytes())
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main_cli([*common, "--resume"]) == 2
    _train_error(capsys, "--resume", str(out / "last.pt"))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_cli_train_without_validation_frames_says_so(train_cli, capsys):
    common, out = train_cli
    assert main_cli([*common, "--val-every", "1", "--log-every", "1"]) == 0
    log = capsys.readouterr().out
    assert "val @1: no validation pairs" in log and "(best)" not in log
    assert (out / "last.pt").is_file()
