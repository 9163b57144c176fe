"""Errors that the CLI turns into a one-line message and a non-zero exit."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import NoReturn


class RideVOError(Exception):
    """A problem with the user's input or environment, stated in one line.

    The message should name the file (or option) and the problem, e.g.
    ``"calibration /x/endoscope_calibration.yaml: missing key 'M1'"``.
    """

    exit_code = 2


class InputError(RideVOError):
    """Bad or missing input data: files, calibration, images."""


class NotAvailableError(RideVOError):
    """A feature that is not built yet, or whose optional dependency is missing."""

    exit_code = 3


class NothingTracked(RideVOError):
    """A run went through its frames but posed none (its outputs are written)."""

    exit_code = 4


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; an InputError naming it when it is binary (an image, an
    archive, a file saved in another encoding) instead of a UnicodeDecodeError."""
    p = Path(path)
    data = p.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(
            f"{p}: not a text {what} (byte 0x{data[e.start]:02x} at offset {e.start} is not "
            "UTF-8 text)"
        ) from None


def exit_with(prog: str, msg: str, code: int = 2) -> NoReturn:
    """For scripts without ride-vo's CLI around them (``tools/``): ``prog: msg`` as one line
    on stderr and exit ``code`` (the CLI's codes: 2 bad input, 3 not available)."""
    print(f"{prog}: {msg}", file=sys.stderr)
    raise SystemExit(code)
