"""Write the ONNX graphs the package ships besides the networks (needs ``onnx``).

python tools/build_graphs.py          # ride_vo/graphs/hamming_dot.onnx
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ride_vo import hamming

GRAPHS = Path(__file__).resolve().parents[1] / "ride_vo" / "graphs"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Rewrite the small ONNX graphs the package ships besides the networks "
        f"({hamming.GRAPH_FILE}: exact Hamming nearest neighbours, ride_vo.hamming); "
        "tests/test_hamming.py checks the shipped files are what this writes."
    )
    ap.add_argument(
        "--out", type=Path, default=GRAPHS, help="folder to write into (default ride_vo/graphs)"
    )
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / hamming.GRAPH_FILE).write_bytes(hamming.build_graph())
    print(f"wrote {args.out / hamming.GRAPH_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
