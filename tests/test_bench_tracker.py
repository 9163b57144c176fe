"""tools/bench_tracker.py: the pooled RIDE / SIFT ATE ratio that issue 6's target is stated in."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_tracker.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_tracker", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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
