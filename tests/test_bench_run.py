"""``ride-vo bench run``: checks before the first run, and files that keep every finished
row when a later run fails or the bench is interrupted (tiny generated sequence)."""

from __future__ import annotations

import json

import pytest
from tracker_scene import make_sequence

from ride_vo.benchmarks import run as bench_run
from ride_vo.cli import Terminated, main
from ride_vo.errors import InputError


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root, _ = make_sequence(tmp_path_factory.mktemp("bench") / "seq", n_frames=3)
    return root


def _no_run(*args, **kwargs):
    pytest.fail("a run started before the checks refused the arguments")


def _err(capsys, rc: int, code: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err and "internal error" not in err, err
    for n in needles:
        assert n in err, err
    return err


def test_bench_run_checks_every_feature_and_setting_before_the_first_run(
    seq, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(bench_run, "bench_one", _no_run)
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))  # no learned model there
    out = tmp_path / "b.json"
    argv = ["bench", "run", str(seq), "--frames", "3", "-o", str(out)]
    rc = main([*argv, "--features", "orb", "ride"])  # orb first: ride still checked first
    err = _err(capsys, rc, 3, "bench run: --features ride: ride: model file", "is missing")
    assert "NotAvailableError" not in err
    rc = main([*argv, "--features", "orb", "--against", "features=bogus"])
    _err(capsys, rc, 2, 'bench run: --features orb --against features="bogus": unknown extractor')
    rc = main([*argv, "--features", "orb", "--preset", "nope"])
    _err(capsys, rc, 2, "unknown tracker preset 'nope'")
    assert not out.exists()


def test_bench_run_frames_and_repeat_are_checked_as_run_checks_them(seq, monkeypatch, capsys):
    monkeypatch.setattr(bench_run, "bench_one", _no_run)
    argv = ["bench", "run", str(seq), "--features", "orb"]
    rc = main([*argv, "--frames", "500:600"])  # `ride-vo run --frames 500:600` says the same
    _err(capsys, rc, 2, "--frames '500:600': empty range for a sequence of 3 frames")
    _err(capsys, main([*argv, "--frames", "2:5"]), 2, "--frames 2:3: need at least 2 frames")
    for n in ("0", "-1"):
        with pytest.raises(SystemExit) as exc:  # argparse: usage + one line
            main([*argv, "--repeat", n])
        assert exc.value.code == 2
        assert f"{n}: must be at least 1" in capsys.readouterr().err


@pytest.fixture(scope="module")
def one_row(seq):
    from ride_vo.datasets import open_sequence

    return bench_run.bench_one(open_sequence(seq), "orb", None, (0, 3), "default")


@pytest.mark.parametrize(
    "second, rc, status",
    [
        (None, 0, "complete"),
        (KeyboardInterrupt(), 130, "interrupted"),
        (Terminated(), 143, "interrupted"),
        (InputError("bench run: sift (current): the run failed"), 2, "failed"),
    ],
)
def test_bench_run_writes_its_files_after_every_row(
    second, rc, status, seq, one_row, tmp_path, monkeypatch, capsys
):
    calls = []

    def fake(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2 and second is not None:
            assert json.loads(out.read_text())["status"] == "incomplete"  # row 1 written
            raise second
        return dict(one_row)

    monkeypatch.setattr(bench_run, "bench_one", fake)
    out, md = tmp_path / "b.json", tmp_path / "b.md"
    argv = ["bench", "run", str(seq), "--features", "orb", "sift", "--frames", "3",
            "-o", str(out), "--markdown", str(md)]  # fmt: skip
    assert main(argv) == rc
    assert calls == ["orb", "sift"]
    res = json.loads(out.read_text())
    assert res["status"] == status and res["runs_planned"] == 2
    assert len(res["rows"]) == (2 if second is None else 1)
    text = md.read_text()
    assert "| current | orb | native |" in text
    if second is None:
        assert "Status" not in text and "error" not in res
    else:
        assert f"Status {status}: 1 of 2 runs." in text
    if status == "failed":
        assert res["error"] == "bench run: sift (current): the run failed"
    assert not list(tmp_path.glob("*.partial"))


def test_bench_run_a_failed_run_is_its_own_error_and_exit_code(seq, tmp_path, monkeypatch, capsys):
    # a run that fails after the checks (here skipped): its one line, not its class name
    monkeypatch.setattr(bench_run, "check_rows", lambda *a: None, raising=False)
    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    out = tmp_path / "b.json"
    rc = main(["bench", "run", str(seq), "--features", "ride", "--frames", "3", "-o", str(out)])
    err = _err(capsys, rc, 3, "bench run: ride (current): ride: model file", "is missing")
    assert "NotAvailableError" not in err and "ride_vo.errors" not in err
    res = json.loads(out.read_text())
    assert res["status"] == "failed" and res["rows"] == []
