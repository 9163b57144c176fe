"""Split an exported raw-layout RIDE graph into a dense trunk and a sparse descriptor head.

The raw graph (``score`` + ``desc_raw``) computes the descriptor head (a 5x5 conv, ReLU,
1x1 conv: 15 % of ride-t's MACs) at every map pixel, although only the kept keypoints'
descriptors are used. The split writes two graphs:

- ``<stem>.trunk.onnx``: ``image`` -> ``score`` (unchanged) and ``trunk``, the backbone
  features both heads read, [1, C, H' + k - 1, W' + k - 1] (k = the head's kernel size);
- ``<stem>.head.onnx``: ``patches`` [N, C, k, k] -> ``desc`` [N, C_D * G, 1, 1], the same
  head convolutions with the same weights, applied to the k x k trunk window of each kept
  keypoint (score-map pixel (r, c) reads trunk rows r..r+k-1, columns c..c+k-1).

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
    p = Path(model_path)
    return p.with_name(p.stem + ".trunk.onnx")


def head_path(model_path: str | Path) -> Path:
    """``x.onnx`` -> ``x.head.onnx``."""
    p = Path(model_path)
    return p.with_name(p.stem + ".head.onnx")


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


def _conv_weight(graph, input_name: str):
    """The weight initializer of the first Conv that reads ``input_name``."""
    inits = {t.name: t for t in graph.initializer}
    for n in graph.node:
        if n.op_type == "Conv" and n.input[0] == input_name and n.input[1] in inits:
            return inits[n.input[1]]
    raise ValueError(f"no Conv with a constant weight reads {input_name!r}")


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
    channels = _conv_weight(g, trunk_name).dims[1]
    tp, hp = trunk_path(model_path), head_path(model_path)
    image = next(i for i in g.input if i.name == "image")
    score = next(o for o in g.output if o.name == "score")
    for out, inp, outputs, renames in (
        (tp, image, [score.name, trunk_name], {trunk_name: "trunk"}),
        (
            hp,
            helper.make_tensor_value_info("patches", TensorProto.FLOAT, ["N", channels, k, k]),
            [head_out],
            {trunk_name: "patches", head_out: "desc"},
        ),
    ):
        stop = "image" if out == tp else trunk_name
        nodes = _needed_nodes(g, outputs, stop)
        used = {i for n in nodes for i in n.input}
        inits = [t for t in g.initializer if t.name in used]
        new_nodes = []
        for n in nodes:
            c = onnx.NodeProto()
            c.CopyFrom(n)
            c.input[:] = [renames.get(i, i) for i in c.input]
            c.output[:] = [renames.get(o, o) for o in c.output]
            new_nodes.append(c)
        outs = [
            score
            if o == "score"
            else helper.make_tensor_value_info(renames[o], TensorProto.FLOAT, [None] * 4)
            for o in outputs
        ]
        sub_graph = helper.make_graph(
            new_nodes, f"{g.name or 'ride'}_{out.stem}", [inp], outs, inits
        )
        sub = helper.make_model(sub_graph, opset_imports=model.opset_import)
        sub.ir_version = model.ir_version
        onnx.checker.check_model(sub)
        onnx.save(sub, str(out))
    tmeta = dict(meta)
    tmeta["outputs"] = ["score", "trunk"]
    tmeta["output_layout"] = "trunk"
    tmeta["head_model"] = hp.name
    tmeta["head_kernel"] = k
    tmeta["split_from"] = model_path.name
    tmeta["split_from_sha256"] = file_sha256(model_path)  # a stale split is not used
    tp.with_suffix(".json").write_text(json.dumps(tmeta, indent=2) + "\n")
    return tp, hp
