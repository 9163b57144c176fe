"""Split an exported raw-layout RIDE graph into a dense trunk and a sparse descriptor head.

The raw graph (``score`` + ``desc_raw``) computes the descriptor head (a 5x5 conv, ReLU,
1x1 conv: 15 % of ride-t's MACs) at every map pixel, although only the kept keypoints'
descriptors are used. The split writes two graphs:

- ``<stem>.trunk.onnx``: ``image`` -> ``score`` (unchanged) and ``trunk``, the backbone
  features both heads read, channels last: [1, H' + k - 1, W' + k - 1, C] (k = the head's
  kernel size; the transpose runs inside onnxruntime, at no measurable cost);
- ``<stem>.head.onnx``: ``trunk`` and ``index`` [N, k * k] (int64 flat pixel indices
  ``row * (W' + k - 1) + col`` of each kept keypoint's k x k trunk window, rows then
  columns: score-map pixel (r, c) reads trunk rows r..r+k-1, columns c..c+k-1) ->
  ``desc`` [N, C_D * G]: a Gather of the N windows and the head's two convolutions as
  two matrix products (5x5 conv = [N, k*k*C] x [k*k*C, C_h], then ReLU and the 1x1 conv),
  with the same weights. One GEMM over all keypoints instead of N tiny convolutions and
  no numpy patch copy: about 3x less CPU time than a conv head on gathered patches.

``RideExtractor`` uses the pair when ``<stem>.trunk.onnx`` sits beside the model (its
sidecar names the head file); the outputs equal the raw graph's to float rounding
(``tests/test_features_sparse_head.py``); the trunk's sidecar records the SHA-256 of the
graph it was split from, and the extractor ignores a split whose source has changed.
Needs the ``onnx`` package (export time only).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def trunk_path(model_path: str | Path) -> Path:
    """``x.onnx`` -> ``x.trunk.onnx``."""
    return model_files(Path(model_path))["trunk"]


def head_path(model_path: str | Path) -> Path:
    """``x.onnx`` -> ``x.head.onnx``."""
    return model_files(Path(model_path))["head"]


def _producer(graph, name: str):
    for n in graph.node:
        if name in n.output:
            return n
    raise ValueError(f"no node produces {name!r}")


def find_descriptor_head(graph) -> tuple[str, str, int]:
    """(trunk tensor, head output tensor, kernel size) of a raw-layout RIDE graph: from
    ``desc_raw`` back through Reshapes to the head's last Conv, its ReLU and first Conv."""
    n = _producer(graph, "desc_raw")
    while n.op_type == "Reshape":
        n = _producer(graph, n.input[0])
    if n.op_type != "Conv":
        raise ValueError(f"desc_raw comes from {n.op_type}, expected the head's last Conv")
    head_out = n.output[0]
    relu = _producer(graph, n.input[0])
    first = _producer(graph, relu.input[0]) if relu.op_type == "Relu" else None
    if first is None or first.op_type != "Conv":
        raise ValueError("descriptor head is not Conv -> Relu -> Conv")
    k = [a for a in first.attribute if a.name == "kernel_shape"]
    pads = [a for a in first.attribute if a.name == "pads"]
    if not k or (pads and any(pads[0].ints)):
        raise ValueError("descriptor head's first Conv must have a kernel_shape and no padding")
    kh, kw = k[0].ints
    if kh != kw:
        raise ValueError(f"descriptor head kernel {kh}x{kw} is not square")
    return first.input[0], head_out, int(kh)


def _needed_nodes(graph, outputs: list[str], stop: str) -> list:
    """Nodes (in graph order) needed to compute ``outputs`` from the tensor ``stop``."""
    producers = {o: n for n in graph.node for o in n.output}
    need, todo = set(), list(outputs)
    while todo:
        t = todo.pop()
        n = producers.get(t)
        if t == stop or n is None or id(n) in need:
            continue
        need.add(id(n))
        todo.extend(n.input)
    return [n for n in graph.node if id(n) in need]


def _conv_params(graph, node) -> tuple:
    """(weight [O, C, kh, kw], bias [O] or None) of a Conv with constant inputs; refuses
    groups, strides and dilations other than 1 (the head's matrix form assumes none)."""
    from onnx import numpy_helper

    inits = {t.name: t for t in graph.initializer}
    # the exporter may store one constant for equal values and reach it through Identity
    # nodes (an untrained network's BatchNorm-folded biases are all equal)
    alias = {n.output[0]: n.input[0] for n in graph.node if n.op_type == "Identity"}

    def constant(name: str):
        seen = set()
        while name not in inits and name in alias and name not in seen:
            seen.add(name)
            name = alias[name]
        return inits.get(name)

    for a in node.attribute:
        if (
            a.name == "group"
            and a.i != 1
            or a.name in ("strides", "dilations")
            and any(v != 1 for v in a.ints)
        ):
            raise ValueError(f"descriptor head conv {node.name}: {a.name} is not 1")
    weight = constant(node.input[1])
    if weight is None:
        raise ValueError(f"descriptor head conv {node.name}: weight is not a constant")
    b = None
    if len(node.input) > 2 and node.input[2]:
        bias = constant(node.input[2])
        if bias is None:
            raise ValueError(f"descriptor head conv {node.name}: bias is not a constant")
        b = numpy_helper.to_array(bias)
    return numpy_helper.to_array(weight), b


def sparse_head_graph(graph, trunk_name: str, head_out: str, k: int, opset_import):
    """The descriptor head as Gather + two MatMuls (see the module docstring), from the
    Conv -> Relu -> Conv that reads ``trunk_name`` in the raw graph."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

    last = _producer(graph, head_out)
    first = _producer(graph, _producer(graph, last.input[0]).input[0])
    w1, b1 = _conv_params(graph, first)
    w2, b2 = _conv_params(graph, last)
    if w2.shape[2:] != (1, 1):
        raise ValueError("descriptor head's last conv is not 1x1")
    hidden, channels = w1.shape[:2]
    # rows of the window matrix are (dy, dx, c), as the Gather lays them out
    w1m = np.ascontiguousarray(w1.transpose(2, 3, 1, 0).reshape(k * k * channels, hidden))
    w2m = np.ascontiguousarray(w2[:, :, 0, 0].T)
    consts = [
        numpy_helper.from_array(np.array([-1, channels], np.int64), "pixels_shape"),
        numpy_helper.from_array(np.array([-1, k * k * channels], np.int64), "windows_shape"),
        numpy_helper.from_array(w1m.astype(np.float32), "w_spatial"),
        numpy_helper.from_array(w2m.astype(np.float32), "w_out"),
    ]
    nodes = [
        helper.make_node("Reshape", ["trunk", "pixels_shape"], ["pixels"]),
        helper.make_node("Gather", ["pixels", "index"], ["windows_3d"], axis=0),
        helper.make_node("Reshape", ["windows_3d", "windows_shape"], ["windows"]),
        helper.make_node("MatMul", ["windows", "w_spatial"], ["hidden_0"]),
    ]
    h = "hidden_0"
    if b1 is not None:
        consts.append(numpy_helper.from_array(b1.astype(np.float32), "b_spatial"))
        nodes.append(helper.make_node("Add", [h, "b_spatial"], ["hidden_1"]))
        h = "hidden_1"
    nodes.append(helper.make_node("Relu", [h], ["hidden"]))
    out = "desc" if b2 is None else "desc_0"
    nodes.append(helper.make_node("MatMul", ["hidden", "w_out"], [out]))
    if b2 is not None:
        consts.append(numpy_helper.from_array(b2.astype(np.float32), "b_out"))
        nodes.append(helper.make_node("Add", [out, "b_out"], ["desc"]))
    inputs = [
        helper.make_tensor_value_info("trunk", TensorProto.FLOAT, [1, "H", "W", channels]),
        helper.make_tensor_value_info("index", TensorProto.INT64, ["N", k * k]),
    ]
    outputs = [helper.make_tensor_value_info("desc", TensorProto.FLOAT, ["N", w2.shape[0]])]
    g = helper.make_graph(nodes, f"{graph.name or 'ride'}_sparse_head", inputs, outputs, consts)
    return helper.make_model(g, opset_imports=opset_import)


def split_descriptor_head(model_path: str | Path) -> tuple[Path, Path]:
    """Write ``<stem>.trunk.onnx`` + ``.trunk.json`` and ``<stem>.head.onnx`` beside the
    raw-layout ``model_path`` (its sidecar must say ``"outputs": ["score", "desc_raw"]``)."""
    import onnx
    from onnx import TensorProto, helper

    model_path = Path(model_path)
    meta = json.loads(model_path.with_suffix(".json").read_text())
    if meta.get("outputs") != ["score", "desc_raw"]:
        raise ValueError(f"{model_path}: only the raw output layout can be split")
    model = onnx.load(str(model_path))
    g = model.graph
    trunk_name, head_out, k = find_descriptor_head(g)
    tp, hp = trunk_path(model_path), head_path(model_path)
    image = next(i for i in g.input if i.name == "image")
    score = next(o for o in g.output if o.name == "score")
    nodes = _needed_nodes(g, [score.name, trunk_name], "image")
    used = {i for n in nodes for i in n.input}
    inits = [t for t in g.initializer if t.name in used]
    # make_graph copies the nodes; the trunk's features leave channels last
    new_nodes = [*nodes, helper.make_node("Transpose", [trunk_name], ["trunk"], perm=[0, 2, 3, 1])]
    outs = [score, helper.make_tensor_value_info("trunk", TensorProto.FLOAT, [None] * 4)]
    trunk_graph = helper.make_graph(new_nodes, f"{g.name or 'ride'}_trunk", [image], outs, inits)
    for out, sub in (
        (tp, helper.make_model(trunk_graph, opset_imports=model.opset_import)),
        (hp, sparse_head_graph(g, trunk_name, head_out, k, model.opset_import)),
    ):
        sub.ir_version = model.ir_version
        onnx.checker.check_model(sub)
        onnx.save(sub, str(out))
    tmeta = dict(meta)
    tmeta["outputs"] = ["score", "trunk"]
    tmeta["output_layout"] = "trunk"
    tmeta["head_model"] = hp.name
    tmeta["head_kernel"] = k
    tmeta["head_input"] = "index"
    tmeta["split_from"] = model_path.name
    tmeta["split_from_sha256"] = file_sha256(model_path)  # a stale split is not used
    tp.with_suffix(".json").write_text(json.dumps(tmeta, indent=2) + "\n")
    return tp, hp


def model_files(onnx_path: Path) -> dict[str, Path]:
    """Every file of the model ``<stem>.onnx`` by role, each named from its stem (the one
    place that names them): its sidecar, trunk/head split, int8 copy and its trunk."""
    p = Path(onnx_path)
    d, s = p.parent, p.stem
    return {
        "model": p,
        "sidecar": d / f"{s}.json",
        "trunk": d / f"{s}.trunk.onnx",
        "trunk_sidecar": d / f"{s}.trunk.json",
        "head": d / f"{s}.head.onnx",
        "int8": d / f"{s}.int8.onnx",
        "int8_sidecar": d / f"{s}.int8.json",
        "int8_trunk": d / f"{s}.int8.trunk.onnx",
        "int8_trunk_sidecar": d / f"{s}.int8.trunk.json",
    }


SPLIT = ("trunk", "trunk_sidecar", "head")  # the files a re-split replaces
