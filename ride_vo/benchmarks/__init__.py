"""Benchmarks behind ``ride-vo bench ACTION``.

Each action is a module ``ride_vo/benchmarks/<action>.py`` defining ``HELP`` (one line),
``add_arguments(parser)`` and ``main(args) -> int`` (heavy imports inside functions, as for
sub-commands). ``ride-vo bench`` discovers them: adding an action (e.g. ``run`` for the
tracker) is one new module, no edit elsewhere.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
from pathlib import Path
from types import ModuleType


def actions() -> dict[str, ModuleType]:
    """{action name: module} of every benchmark module with HELP, add_arguments and main."""
    out: dict[str, ModuleType] = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if all(hasattr(mod, a) for a in ("HELP", "add_arguments", "main")):
            out[info.name.replace("_", "-")] = mod
    return out


def check_writable(path: Path, flag: str, action: str) -> None:
    """InputError unless ``path`` can be written (its folder made if need be): checked
    before a benchmark starts, not after its first measurement."""
    from ride_vo.errors import InputError

    probe = path.with_name(path.name + ".probe")
    try:
        if path.is_dir():
            raise IsADirectoryError(21, "is a folder", str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(
            f"{action}: {flag} {path}: cannot write there ({e.strerror or e})"
        ) from None


def at_least_1(text: str, why: str = "") -> int:
    """argparse ``type=`` for a count of at least 1 (``why``: what it counts, for the
    message)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v}: must be at least 1{f' ({why})' if why else ''}")
    return v
