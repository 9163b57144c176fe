import subprocess
import sys

from ride_vo import __version__
from ride_vo.cli import COMMANDS, main


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as e:
        assert e.code == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_every_subcommand():
    out = subprocess.run(
        [sys.executable, "-m", "ride_vo", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for name in ["run", "eval", "train", "export", "synth", "bench"]:
        assert name in out
    assert set(COMMANDS) == {"run", "eval", "train", "export", "synth", "bench"}


def test_help_does_not_import_torch():
    code = "import sys; from ride_vo.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_an_unwritable_output_path_is_one_line_not_a_traceback(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    rc = main(["synth", str(blocker / "seq"), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"ride-vo synth: error: {blocker / 'seq'}" in err and "Traceback" not in err


def test_bench_extract_names_an_unknown_network(tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    rc = main(["bench", "extract", "--frames", str(tmp_path / "frames"), "--configs", "nosuch"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown network configuration(s) nosuch; choose from" in err


def test_other_libraries_info_lines_stay_out_of_the_console():
    """ride-vo's own INFO messages show (DEBUG with --verbose); other libraries' only from
    WARNING up, so that their INFO lines do not land in the progress bar."""
    code = (
        "import logging; from ride_vo.cli import main; main(%r); "
        "print(logging.getLogger('numexpr.utils').isEnabledFor(logging.INFO), "
        "logging.getLogger('ride_vo.tracking').isEnabledFor(logging.INFO), "
        "logging.getLogger('ride_vo.tracking').isEnabledFor(logging.DEBUG))"
    )
    for argv, expected in (([], "False True False"), (["-v"], "True True True")):
        out = subprocess.run(
            [sys.executable, "-c", code % (argv,)], capture_output=True, text=True, check=True
        )
        assert out.stdout.strip().splitlines()[-1] == expected, out.stdout


def test_an_unforeseen_exception_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    """The last resort: an exception no check foresaw is a one-line internal error (exit 1),
    its traceback only with -v."""
    import ride_vo.commands.synth as synth

    def broken(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(synth, "main", broken)
    assert main(["synth", str(tmp_path / "s")]) == 1
    err = capsys.readouterr().err
    assert "ride-vo synth: internal error: RuntimeError: boom" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["-v", "synth", str(tmp_path / "s")]) == 1
    assert "Traceback" in capsys.readouterr().err
