"""Write the ONNX graphs the package ships besides the networks (needs ``onnx``).

python tools/build_graphs.py          # ride_vo/graphs/hamming_dot.onnx
"""

from __future__ import annotations

from pathlib import Path

from ride_vo import hamming


def main() -> None:
    out = Path(__file__).resolve().parents[1] / "ride_vo" / "graphs"
    out.mkdir(exist_ok=True)
    (out / hamming.GRAPH_FILE).write_bytes(hamming.build_graph())
    print(f"wrote {out.name}/{hamming.GRAPH_FILE}")


if __name__ == "__main__":
    main()
