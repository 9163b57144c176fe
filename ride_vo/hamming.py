"""Exact Hamming nearest neighbours of packed bit strings, as one int8 matrix product.

The bits are unpacked to bytes of 0 or 2 and multiplied with a zero point of 1 on both
sides (onnxruntime's ``MatMulInteger``, VNNI where the CPU has it), i.e. as +-1 vectors:
``prod = bits - 2 hamming``. The nearest columns of a row are then its largest products,
taken in numpy by ``argmax`` along the row, k times (the lower index first on ties); the
nearest row of a column, for a mutual check, is one ``max`` down the columns of
``prod << s | (2^s - 1 - row)``, which keeps the first row on ties. Both reductions run
along contiguous memory; onnxruntime's ``TopK`` and column ``ArgMin`` took longer than the
product itself. On 2,000 x 2,000 ORB descriptors (SCARED frames) that is about half the CPU
of OpenCV's popcount brute force (``tools/bench_matching.py``).

The graph ships as ``ride_vo/graphs/hamming_dot.onnx`` (running needs onnxruntime only);
:func:`build_graph` makes it (needs ``onnx``: ``python tools/build_graphs.py``), and the
tests check the shipped file is what it makes.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

GRAPH_FILE = "hamming_dot.onnx"
_SESSIONS: dict[str, Any] = {}


def build_graph() -> bytes:
    """The serialised ONNX graph: inputs ``a`` [n, B] uint8 bits as 0/2 and ``bt`` [B, m]
    int8 bits as 0/2 (transposed); both zero points are 1 (initialisers), so the output
    ``prod`` [n, m] int32 is the product of +-1 vectors, ``B - 2 hamming``."""
    from onnx import TensorProto, helper

    vi = helper.make_tensor_value_info
    node = helper.make_node("MatMulInteger", ["a", "bt", "a_zero", "b_zero"], ["prod"])
    inputs = [vi("a", TensorProto.UINT8, [None, None]), vi("bt", TensorProto.INT8, [None, None])]
    zeros = [
        helper.make_tensor("a_zero", TensorProto.UINT8, [], [1]),
        helper.make_tensor("b_zero", TensorProto.INT8, [], [1]),
    ]
    graph = helper.make_graph(
        [node], "hamming_dot", inputs, [vi("prod", TensorProto.INT32, [None, None])], zeros
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="ride_vo.hamming"
    )
    model.ir_version = 8
    return model.SerializeToString()


def _session() -> Any:
    """The shipped graph's session, made once per process: one intra-op thread (the
    caller's), no spinning."""
    name = GRAPH_FILE
    if name not in _SESSIONS:
        import onnxruntime as ort

        from ride_vo.errors import NotAvailableError

        graph = resources.files("ride_vo").joinpath("graphs", name)
        try:
            data = graph.read_bytes()
        except OSError as exc:
            raise NotAvailableError(
                f"binary matching: the packaged graph ride_vo/graphs/{name} cannot be read "
                f"({exc}); reinstall ride-vo or run python tools/build_graphs.py"
            ) from None
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        _SESSIONS[name] = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    return _SESSIONS[name]


def _bits02(d: np.ndarray) -> np.ndarray:
    """Packed uint8 rows -> their bits as bytes of 0 or 2."""
    b = np.unpackbits(np.ascontiguousarray(d), axis=1)
    b <<= 1
    return b


def knn(
    d0: np.ndarray,
    d1: np.ndarray,
    k: int,
    columns: bool = False,
    rows_per_block: int = 4096,
) -> Any:
    """The k nearest rows of ``d1`` for each row of ``d0`` (uint8 packed bits, the same
    width): (N0, k) int64 indices and float32 distances in bits, distance inf where d1 has
    fewer than k rows. With ``columns`` also (N1,) int64: each row of d1's nearest row of
    d0 (the first on ties), the reverse pass of a mutual check from the same distances.
    Rows go through in blocks of ``rows_per_block`` (memory ~ 4 bytes x block x N1)."""
    n0, n1 = len(d0), len(d1)
    kk = min(k, n1)
    D = np.full((n0, k), np.inf, np.float32)
    I = np.zeros((n0, k), np.int64)
    col_min = np.full(n1, np.iinfo(np.int64).max, np.int64)
    col_arg = np.zeros(n1, np.int64)
    if n0 and n1:
        sess = _session()
        bits = 8 * d0.shape[1]
        bt = np.ascontiguousarray(_bits02(d1).T.view(np.int8))
        step = max(1, min(rows_per_block, 1 << 20))
        for r0 in range(0, n0, step):
            r1 = min(n0, r0 + step)
            prod = sess.run(None, {"a": _bits02(d0[r0:r1]), "bt": bt})[0]
            rows = np.arange(r1 - r0)
            kept = []
            for j in range(kk):  # largest product = nearest; argmax keeps the lower index
                c = prod.argmax(1)
                v = prod[rows, c]
                D[r0:r1, j] = (bits - v) // 2
                I[r0:r1, j] = c
                if j + 1 < kk:
                    kept.append((c, v))
                    prod[rows, c] = np.iinfo(np.int32).min
            if columns:  # the column pass needs the products the row passes masked
                for c, v in kept:
                    prod[rows, c] = v
                col_min, col_arg = _nearest_rows(prod, bits, r0, col_min, col_arg)
    return (I, D, col_arg) if columns else (I, D)


def _nearest_rows(
    prod: np.ndarray, bits: int, r0: int, col_min: np.ndarray, col_arg: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Fold one row block's products (rows r0.., overwritten) into each column's nearest
    row so far: a later block wins only when strictly nearer, so the first row wins ties."""
    n = len(prod)
    s = max(1, (n - 1).bit_length())
    if (bits + 1) << s < 2**31:  # |prod| <= bits: the key fits int32
        key = prod
        key <<= s
    else:
        key = prod.astype(np.int64) << s
    low = (1 << s) - 1
    key += (low - np.arange(n, dtype=key.dtype))[:, None]  # ties: the smallest row is largest
    best = key.max(0)
    ham = (bits - (best >> s).astype(np.int64)) // 2
    arg = low - (best & low).astype(np.int64) + r0
    better = ham < col_min
    col_min = np.where(better, ham, col_min)
    col_arg = np.where(better, arg, col_arg)
    return col_min, col_arg
