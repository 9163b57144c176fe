"""Field pruning (ride_vo.ride.prune) and distillation from a teacher (the trainer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.export import load_checkpoint, save_checkpoint  # noqa: E402
from ride_vo.ride.network import build_model, get_config, random_model  # noqa: E402
from ride_vo.ride.prune import (  # noqa: E402
    check_prunable,
    field_importance,
    group_sizes,
    keep_fields,
    load_pruned,
    prune_state,
    pruned_model,
)
from ride_vo.ride.train import losses  # noqa: E402
from ride_vo.ride.train.trainer import (  # noqa: E402
    TrainConfig,
    Trainer,
    eval_state_dict,
)

BIG = {"name": "prune-big", "fields": [1, 1, 3, 3], "head_fields": 3, "desc_fields": 2}
SMALL = {"name": "prune-small", "fields": [1, 1, 2, 2], "head_fields": 2, "desc_fields": 2}


def images(n: int = 2, size: int = 56, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, size // 4, size // 4, generator=g)
    return torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear")


def trained_like(cfg) -> torch.nn.Module:
    """A random network with non-trivial BatchNorm statistics (as after training)."""
    return random_model(cfg, seed=1, size=64).eval()


def test_pruning_to_the_same_configuration_changes_nothing():
    big = trained_like(BIG)
    x = images()
    keep = keep_fields(field_importance(big, x), get_config(BIG))
    state = prune_state(eval_state_dict(big), BIG, BIG, keep)
    copy = build_model(BIG)
    load_pruned(copy, state)
    copy.eval()
    with torch.no_grad():
        (a, da), (b, db) = big(x), copy(x)
    assert torch.equal(a, b) and torch.equal(da, db)


def test_kept_filters_are_the_trained_ones_and_the_pruned_network_stays_equivariant():
    big = trained_like(BIG)
    x = images()
    small, keep = pruned_model(big, SMALL, x)
    sizes = group_sizes(get_config(SMALL))
    assert all(len(keep[g]) == sizes[g] for g in keep)
    # a kept filter block is exactly the big network's block for the same field pair
    G = 8
    bm, sm = dict(big.named_modules()), dict(small.named_modules())
    fb, fs = bm["backbone.6"].filter, sm["backbone.6"].filter  # b2 <- b1, 1 field each: all
    assert torch.equal(fb, fs)
    fb, fs = bm["backbone.15"].filter, sm["backbone.15"].filter  # b5 <- b4
    o, i = keep["b5"], keep["b4"]
    rows = np.concatenate([np.arange(G) + G * k for k in o])
    cols = np.concatenate([np.arange(G) + G * k for k in i])
    assert torch.allclose(fb[rows][:, cols], fs, atol=1e-6)
    # exact equivariance under a quarter turn: scores rotate, descriptors rotate and shift
    # their group axis by G / 4
    with torch.no_grad():
        s0, d0 = small(x)
        s1, d1 = small(torch.rot90(x, 1, (2, 3)))
    assert torch.allclose(torch.rot90(s0, 1, (2, 3)), s1, atol=1e-4)
    d0r = torch.rot90(d0, 1, (3, 4))
    assert torch.allclose(torch.roll(d0r, G // 4, dims=2), d1, atol=1e-4) or torch.allclose(
        torch.roll(d0r, -G // 4, dims=2), d1, atol=1e-4
    )


def test_pruning_refuses_configurations_that_are_not_a_subset():
    with pytest.raises(ValueError, match="more fields"):
        check_prunable(get_config(SMALL), get_config(BIG))
    other = dict(SMALL, name="other", desc_fields=1)
    with pytest.raises(ValueError, match="descriptor"):
        check_prunable(get_config(BIG), get_config(other))
    with pytest.raises(ValueError, match="equivariant"):
        check_prunable(get_config("silk-tiny"), get_config("silk-tiny"))


def test_the_most_important_fields_are_kept():
    big = trained_like(BIG)
    # silence field 0 of the last backbone block: its activation energy becomes zero
    inner = getattr(dict(big.named_modules())["backbone.22"], "batch_norm_[8]")
    with torch.no_grad():
        inner.weight[0] = 0.0
        inner.bias[0] = -10.0
    imp = field_importance(big, images())
    assert imp["b7"][0] == 0.0
    assert 0 not in keep_fields(imp, get_config(SMALL))["b7"]


def test_distillation_terms():
    g = torch.Generator().manual_seed(0)
    logits, raw = torch.randn(2, 1, 5, 5, generator=g), torch.randn(2, 3, 8, 5, 5, generator=g)
    same = losses.distill_losses(logits, raw, logits, raw)
    assert float(same["distill_score"]) == pytest.approx(0.0, abs=1e-7)
    assert float(same["distill_desc"]) == pytest.approx(0.0, abs=1e-6)
    # the descriptor term ignores the scale, the score term does not
    scaled = losses.distill_losses(2 * logits, 3 * raw, logits, raw)
    assert float(scaled["distill_desc"]) == pytest.approx(0.0, abs=1e-6)
    assert float(scaled["distill_score"]) == pytest.approx(1.0, rel=1e-5)
    flipped = losses.distill_losses(logits, -raw, logits, raw)
    assert float(flipped["distill_desc"]) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="do not match"):
        losses.distill_losses(logits[:, :, :4], raw, logits, raw)


def test_trainer_starts_pruned_from_a_bigger_checkpoint_and_learns_from_its_teacher(
    tmp_path: Path,
):
    import cv2

    rng = np.random.default_rng(0)
    texs = []
    for _ in range(3):
        img = cv2.GaussianBlur(rng.random((120, 120)).astype(np.float32), (0, 0), 2.0)
        texs.append(cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8))
    from ride_vo.ride.train.data import ImageSource

    src = [ImageSource("tex", texs, ["a", "b", "c"])]
    ck = tmp_path / "big.pt"
    save_checkpoint(trained_like(BIG), ck, info={"iteration": 7})
    tc = TrainConfig(model=SMALL, crop=52, batch=1, val_pairs=0, progress=False, block=128,
                     precision="fp32", teacher=str(ck), distill_weight=10.0)  # fmt: skip
    t = Trainer(tc, src, [], tmp_path / "run")
    t.init_from(ck)
    assert t.iteration == 7
    assert t.init_source["pruned_from"] == "prune-big"
    assert set(t.init_source["kept_fields"]) >= {"b4", "b7", "kh", "dh"}
    first = t.step()
    assert {"distill_score", "distill_desc"} <= set(first)
    expected = (tc.lambda_o * first["orientation"] + first["description"] + first["keypoint"]
                + 10.0 * (first["distill_score"] + first["distill_desc"]))  # fmt: skip
    assert first["loss"] == pytest.approx(expected, rel=1e-5)
    assert first["distill_score"] > 0 and first["distill_desc"] > 0
    t.save("last.pt")
    assert load_checkpoint(ck).config.name == "prune-big"
    # a teacher whose maps do not align is refused
    odd = dict(BIG, name="odd", kernel_size=3)
    ck2 = tmp_path / "odd.pt"
    save_checkpoint(build_model(odd).eval(), ck2)
    with pytest.raises(ValueError, match="border"):
        Trainer(TrainConfig(**{**tc.__dict__, "teacher": str(ck2)}), src, [], tmp_path / "r2")
    # a checkpoint of another family is not pruned from
    t2 = Trainer(TrainConfig(**{**tc.__dict__, "teacher": ""}), src, [], tmp_path / "r3")
    with pytest.raises(ValueError, match="not one to prune from"):
        t2.init_from(ck2)


def test_cli_distills_from_a_pruned_start_and_refuses_a_missing_teacher(tmp_path: Path, capsys):
    import cv2

    from ride_vo.cli import main

    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for i in range(3):
        img = cv2.GaussianBlur(rng.random((120, 120)).astype(np.float32), (0, 0), 2.0)
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        cv2.imwrite(str(folder / f"f{i}.png"), img)
    big = tmp_path / "tiny.pt"
    save_checkpoint(trained_like("ride-tiny"), big, info={"iteration": 4})
    # the same configuration as the teacher: no pruning, the distillation terms are logged
    common = ["train", "--config", "ride-tiny", "--data", str(folder), "--crop-size", "52",
              "--batch", "1", "--val-every", "0", "--no-progress", "--holdout-every", "0",
              "--block", "128", "--log-every", "1"]  # fmt: skip
    assert main(common + ["--out", str(tmp_path / "a"), "--teacher", str(tmp_path / "no.pt")]) == 2
    assert "--teacher" in capsys.readouterr().err
    out = tmp_path / "b"
    rc = main(common + ["--out", str(out), "--iterations", "6", "--init-from", str(big),
                        "--teacher", str(big)])  # fmt: skip
    assert rc == 0
    header = (out / "train.csv").read_text().splitlines()[0].split(",")
    assert {"distill_score", "distill_desc"} <= set(header)
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["iteration"] == 6 and ck["train_config"]["teacher"] == str(big)
