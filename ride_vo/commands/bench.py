"""``ride-vo bench ACTION``: runtime benchmarks (actions live in ``ride_vo.benchmarks``)."""

from __future__ import annotations

import argparse

HELP = "runtime benchmarks: `bench extract` (extraction speed, int8 cost), `bench run` (end-to-end fps)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ride_vo.benchmarks import actions

    sub = p.add_subparsers(dest="bench_action", metavar="ACTION")
    for name, mod in actions().items():
        sp = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(sp)
        sp.set_defaults(_bench_main=mod.main)


def main(args: argparse.Namespace) -> int:
    fn = getattr(args, "_bench_main", None)
    if fn is None:
        from ride_vo.benchmarks import actions

        print("ride-vo bench: choose an action: " + ", ".join(actions()))
        return 2
    return int(fn(args) or 0)
