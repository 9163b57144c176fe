"""Exact Hamming nearest neighbours of packed bit strings, as one int8 matrix product.

The bits are unpacked to 0/1 bytes and ``hamming(a, b) = |a| + |b| - 2 a.b``, so the
distances of a block of rows to every column are one integer GEMM (onnxruntime's
``MatMulInteger``, VNNI where the CPU has it), followed in the same graph by ``TopK`` along
rows (the k nearest, ascending, the lower index first on ties) and, for a mutual check,
``ReduceMin``/``ArgMin`` along columns (the first row on ties). On 2,000 x 2,000 ORB
descriptors (SCARED frames) that is a third to a half less CPU than OpenCV's popcount brute force
(``tools/bench_matching.py``).

The two graphs ship as ``ride_vo/graphs/hamming_knn*.onnx`` (running needs onnxruntime
only); :func:`build_graph` makes them (needs ``onnx``: ``python tools/build_graphs.py``),
and the tests check the shipped files are what it makes.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

GRAPH_FILES = {False: "hamming_knn.onnx", True: "hamming_knn_columns.onnx"}
_SESSIONS: dict[bool, Any] = {}


def build_graph(columns: bool) -> bytes:
    """The serialised ONNX graph of one row block. Inputs: ``a`` [n, B] uint8 0/1 bits,
    ``bt`` [B, m] int8 0/1 bits (transposed), ``pa`` [n, 1] and ``pb`` [1, m] int32 bit
    counts, ``k`` [1] int64. Outputs: ``dist`` [n, k] int32 and ``idx`` [n, k] int64; with
    ``columns`` also ``cmin`` [m] int32 and ``carg`` [m] int64."""
    from onnx import TensorProto, helper

    i32, i64 = TensorProto.INT32, TensorProto.INT64
    vi = helper.make_tensor_value_info
    nodes = [
        helper.make_node("MatMulInteger", ["a", "bt"], ["dot"]),
        helper.make_node("Add", ["pa", "pb"], ["pab"]),
        helper.make_node("Add", ["dot", "dot"], ["dot2"]),
        helper.make_node("Sub", ["pab", "dot2"], ["ham"]),
        helper.make_node("TopK", ["ham", "k"], ["dist", "idx"], axis=1, largest=0, sorted=1),
    ]
    outputs = [vi("dist", i32, [None, None]), vi("idx", i64, [None, None])]
    if columns:
        nodes += [
            helper.make_node("ReduceMin", ["ham"], ["cmin"], axes=[0], keepdims=0),
            helper.make_node("ArgMin", ["ham"], ["carg"], axis=0, keepdims=0),
        ]
        outputs += [vi("cmin", i32, [None]), vi("carg", i64, [None])]
    inputs = [
        vi("a", TensorProto.UINT8, [None, None]),
        vi("bt", TensorProto.INT8, [None, None]),
        vi("pa", i32, [None, 1]),
        vi("pb", i32, [1, None]),
        vi("k", i64, [1]),
    ]
    name = "hamming_knn_columns" if columns else "hamming_knn"
    graph = helper.make_graph(nodes, name, inputs, outputs)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="ride_vo.hamming"
    )
    model.ir_version = 8
    return model.SerializeToString()


def _session(columns: bool) -> Any:
    """The shipped graph's session, made once per process: one intra-op thread (the
    caller's), no spinning."""
    if columns not in _SESSIONS:
        import onnxruntime as ort

        from ride_vo.errors import NotAvailableError

        graph = resources.files("ride_vo").joinpath("graphs", GRAPH_FILES[columns])
        try:
            data = graph.read_bytes()
        except OSError as exc:
            raise NotAvailableError(
                f"binary matching: the packaged graph ride_vo/graphs/{GRAPH_FILES[columns]} "
                f"cannot be read ({exc}); reinstall ride-vo or run python tools/build_graphs.py"
            ) from None
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        _SESSIONS[columns] = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    return _SESSIONS[columns]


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
    col_min = np.full(n1, np.iinfo(np.int32).max, np.int64)
    col_arg = np.zeros(n1, np.int64)
    if n0 and n1:
        sess = _session(columns)
        b = np.unpackbits(np.ascontiguousarray(d1), axis=1)
        feeds = {
            "bt": np.ascontiguousarray(b.T.view(np.int8)),
            "pb": b.sum(1, dtype=np.int32)[None, :],
            "k": np.array([kk], np.int64),
        }
        for r0 in range(0, n0, max(1, rows_per_block)):
            r1 = min(n0, r0 + max(1, rows_per_block))
            a = np.unpackbits(np.ascontiguousarray(d0[r0:r1]), axis=1)
            feeds.update(a=a, pa=a.sum(1, dtype=np.int32)[:, None])
            out = sess.run(None, feeds)
            D[r0:r1, :kk] = out[0]
            I[r0:r1, :kk] = out[1]
            if columns:  # blocks in row order: a later block wins only when strictly nearer
                better = out[2] < col_min
                col_min[better] = out[2][better]
                col_arg[better] = out[3][better] + r0
    return (I, D, col_arg) if columns else (I, D)
