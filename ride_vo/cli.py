"""The ``ride-vo`` command line: a thin layer over the library.

Each sub-command lives in ``ride_vo/commands/<name>.py`` and defines ``HELP`` (one line),
``add_arguments(parser)`` and ``main(args) -> int``. Those modules keep heavy imports
(torch, gtsam, rerun) inside ``main`` so that ``ride-vo --help`` stays fast and torch-free.
A sub-command whose module does not exist yet says so and exits non-zero.

Exit codes: 0 success; 2 bad input (one line on stderr, no traceback); 3 a feature or
optional dependency not available; 4 ``ride-vo run`` posed no frame (summary written);
130 interrupted by Ctrl-C (SIGINT); 143 terminated by SIGTERM (``timeout``, batch
schedulers, ``docker stop``), which takes the same path as Ctrl-C: a command stops where
it is and keeps what it has written (``ride-vo run``: summary status ``interrupted``, a
complete ``run.rrd``).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import signal
import sys
import threading
import traceback

from ride_vo import __version__
from ride_vo.errors import RideVOError

# name -> (one-line help used while the command is not built, issue that builds it)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("track a stereo sequence into a metric trajectory", "issue 6"),
    "eval": ("the paper's experiments, trajectory accuracy", "issue 7"),
    "train": ("self-supervised training of RIDE", "issue 5"),
    "export": ("export a RIDE checkpoint to ONNX", "issue 4"),
    "synth": ("render a synthetic endoscopic stereo sequence", "issue 3"),
    "bench": ("runtime benchmarks", "issue 4 / issue 7"),
}


def _command_module(name: str):
    modname = f"ride_vo.commands.{name}"
    if importlib.util.find_spec(modname) is None:
        return None
    return importlib.import_module(modname)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ride-vo",
        description="Visual odometry for endoscopic stereo video on RIDE keypoints.",
        epilog="exit codes: 0 done; 1 internal error (a bug: -v prints its traceback); "
        "2 bad input; 3 not available; 4 a run (or one of bench run's runs) posed no frame; "
        "130 interrupted (Ctrl-C); 143 terminated (SIGTERM); both stop like Ctrl-C and keep "
        "the outputs written so far",
    )
    parser.add_argument("--version", action="version", version=f"ride-vo {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (fallback_help, issue) in COMMANDS.items():
        module = _command_module(name)
        if module is None:
            p = sub.add_parser(name, help=f"{fallback_help} (not available yet)")
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            p.set_defaults(_main=_not_available(name, issue))
        else:
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_main=module.main)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it takes the path of Ctrl-C."""


EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a process stopped by Ctrl-C
EXIT_TERMINATED = 143  # 128 + SIGTERM
EXIT_INTERNAL = 1  # an exception no check foresaw: a bug to report


def _on_sigterm(signum, frame) -> None:
    # A second SIGTERM (or Ctrl-C) must not cut short the final writes of the first.
    _ignore_signals()
    raise Terminated()


def _on_sigint(signum, frame) -> None:
    # Ctrl-C pressed again while the first one's outputs are written (summary.json, run.rrd)
    # would leave them half done: from the first one on, further signals are ignored.
    _ignore_signals()
    raise KeyboardInterrupt()


def _ignore_signals() -> None:
    # a handler that does nothing, not SIG_IGN: a signal already pending when this runs
    # (Ctrl-C and SIGTERM together) would otherwise print "Signal 15 ignored due to race
    # condition" with a traceback
    signal.signal(signal.SIGINT, _do_nothing)
    signal.signal(signal.SIGTERM, _do_nothing)


def _do_nothing(signum, frame) -> None:
    pass


def _not_available(name: str, issue: str):
    def main(args: argparse.Namespace) -> int:
        print(f"ride-vo {name}: not available yet (planned in {issue})", file=sys.stderr)
        return 3

    return main


def main(argv: list[str] | None = None) -> int:
    # the handlers go in first: Ctrl-C while the parser imports the commands' modules is an
    # interruption like any other, not a traceback
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = (
            signal.signal(signal.SIGINT, _on_sigint),
            signal.signal(signal.SIGTERM, _on_sigterm),
        )
    command = ""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        command = f" {args.command}" if args.command else ""
        # ride-vo's own messages from INFO up; other libraries' only from WARNING up (their
        # INFO lines, e.g. numexpr's thread count when the recording's imports load it,
        # would land in the middle of the progress bar); --verbose: everything from DEBUG up
        logging.basicConfig(
            level=logging.DEBUG if args.verbose else logging.WARNING,
            format="%(levelname)s %(name)s: %(message)s",
        )
        logging.getLogger("ride_vo").setLevel(logging.DEBUG if args.verbose else logging.INFO)
        if args.command is None:
            parser.print_help()
            return 2
        return _run(args)
    except KeyboardInterrupt as exc:
        if isinstance(exc, Terminated):
            print(f"ride-vo{command}: terminated (SIGTERM)", file=sys.stderr)
            return EXIT_TERMINATED
        print(f"ride-vo{command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous[0])
            signal.signal(signal.SIGTERM, previous[1])


def _run(args: argparse.Namespace) -> int:
    """One sub-command, its errors turned into one line and an exit code (interruptions
    pass through to :func:`main`)."""
    try:
        return int(args._main(args) or 0)
    except RideVOError as exc:
        print(f"ride-vo {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # a path that cannot be read or written: one line, not a traceback
        logging.getLogger("ride_vo").debug("%s", exc, exc_info=True)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"ride-vo {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, not the user's input: one line, the traceback with -v
        if args.verbose:
            traceback.print_exc()
        print(
            f"ride-vo {args.command}: internal error: {type(exc).__name__}: {exc} (a bug in "
            "ride-vo; rerun with -v for the traceback and report it)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
