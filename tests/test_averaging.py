"""Weight averaging (``ride_vo.ride.train.averaging``) and ``tools/average_checkpoints.py``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("e2cnn")

from ride_vo.ride.export import load_checkpoint, save_checkpoint  # noqa: E402
from ride_vo.ride.network import random_model  # noqa: E402
from ride_vo.ride.train.averaging import average_state_dicts, recalibrate_batchnorm  # noqa: E402
from ride_vo.ride.train.trainer import eval_state_dict  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def test_average_is_the_elementwise_mean_and_keeps_integer_entries():
    a = {
        "w": torch.tensor([1.0, 2.0]),
        "idx": torch.tensor([0, 3]),
        "bn.num_batches_tracked": torch.tensor(5),
    }
    b = {
        "w": torch.tensor([3.0, 6.0]),
        "idx": torch.tensor([0, 3]),
        "bn.num_batches_tracked": torch.tensor(9),
    }
    out = average_state_dicts([a, b])
    assert torch.equal(out["w"], torch.tensor([2.0, 4.0]))
    assert torch.equal(out["idx"], a["idx"])
    assert int(out["bn.num_batches_tracked"]) == 5  # a counter, taken from the first
    assert out["w"].dtype == torch.float32
    one = average_state_dicts([a])
    assert torch.equal(one["w"], a["w"])


def test_average_refuses_states_that_do_not_fit():
    a = {"w": torch.zeros(2), "idx": torch.tensor([0, 1])}
    with pytest.raises(ValueError, match="other entries"):
        average_state_dicts([a, {"w": torch.zeros(2)}])
    with pytest.raises(ValueError, match="shapes differ"):
        average_state_dicts([a, {"w": torch.zeros(3), "idx": torch.tensor([0, 1])}])
    with pytest.raises(ValueError, match="integer entries differ"):
        average_state_dicts([a, {"w": torch.zeros(2), "idx": torch.tensor([1, 0])}])
    with pytest.raises(ValueError, match="nothing"):
        average_state_dicts([])


def test_recalibrated_batchnorm_holds_the_statistics_of_the_batches():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.BatchNorm1d(3))
    net[0].running_mean.fill_(7.0)
    xs = [torch.randn(16, 3) * 2 + 1 for _ in range(4)]
    assert recalibrate_batchnorm(net, iter(xs)) == 4
    want = torch.stack([x.mean(0) for x in xs]).mean(0)
    assert torch.allclose(net[0].running_mean, want, atol=1e-6)
    assert net[0].momentum == 0.1  # restored
    assert not net.training
    with pytest.raises(ValueError, match="no batches"):
        recalibrate_batchnorm(net, iter([]))


def test_averaged_network_stays_exactly_equivariant_at_quarter_turns():
    nets = [random_model("ride-tiny", seed=s) for s in (0, 1)]
    sd = average_state_dicts([eval_state_dict(n) for n in nets])
    avg = random_model("ride-tiny", seed=2)
    from ride_vo.ride.train.trainer import load_eval_state_dict

    load_eval_state_dict(avg, sd)
    avg.eval()
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((1, 1, 71, 71)).astype(np.float32))
    with torch.no_grad():
        l0, _ = avg(x)
        l1, _ = avg(torch.rot90(x, 1, dims=(2, 3)))
        la, _ = nets[0](x)
    assert not torch.allclose(l0, la)  # really a different network
    assert torch.allclose(torch.rot90(l0, 1, dims=(2, 3)), l1, atol=1e-4 * float(l0.abs().max()))


def test_tool_writes_a_checkpoint_of_the_mean_and_refuses_bad_input(tmp_path):
    paths = []
    for s in (0, 1):
        p = tmp_path / f"n{s}.pt"
        save_checkpoint(random_model("ride-tiny", seed=s), p, info={"iteration": 100 * (s + 1)})
        paths.append(p)
    out = tmp_path / "avg.pt"
    tool = [sys.executable, str(REPO / "tools" / "average_checkpoints.py")]
    r = subprocess.run([*tool, str(out), *map(str, paths)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = load_checkpoint(out)
    assert m.checkpoint_info["iteration"] == 200
    assert [s["iteration"] for s in m.checkpoint_info["averaged_from"]] == [100, 200]
    states = [torch.load(p, weights_only=False)["model"] for p in paths]
    got = torch.load(out, weights_only=False)["model"]
    k = next(k for k in got if k.endswith(".weights"))
    assert torch.allclose(got[k], (states[0][k] + states[1][k]) / 2, atol=1e-7)
    r = subprocess.run([*tool, str(tmp_path / "x.pt"), str(paths[0]), str(tmp_path / "no.pt")],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.pt").exists()
