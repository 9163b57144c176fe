"""Where an exported network's time goes on this CPU: onnxruntime's per-operator profile and
the convolutions' arithmetic rate.

    python tools/profile_extractor.py [--model ride_vo/models/ride-t.int8.trunk.onnx]
        [--size 320x256] [--runs 3] [--threads 1] [--json out.json]

Runs the graph on a random image of ``--size`` (W x H, the network input: 320x256 is the
tracker's 320 px SCARED input) with onnxruntime's profiler on, after one warm-up run, and
prints the mean ms per run of each operator type, and the wall and CPU (process) ms of
each run. The multiply-accumulates of every convolution are read from the float graph of
the same network (``<name>.onnx`` beside a ``.trunk`` or ``.int8`` file, whose weights are
plain initialisers): per output pixel ``C_out * C_in / group * k_h * k_w``; over the runs'
CPU time times the convolutions' share of the profile that gives the achieved GMAC per CPU
second (robust to other jobs taking the core), to compare with what the CPU's SIMD can do
(int8 without VNNI, fp32 FMA). The shared machine's load moves the figures: compare within
one run.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

try:
    import onnx
except ImportError:  # not a core dependency (the train and gpu extras have it)
    onnx = None

from ride_vo.errors import exit_with
from ride_vo.features import packaged_model_dir

CONV_OPS = ("Conv", "QLinearConv", "FusedConv", "NchwcConv", "ConvInteger")


def float_graph(model: Path) -> Path:
    """The float export the file was derived from: ``x.onnx`` for ``x.int8.trunk.onnx``,
    ``x.int8.onnx`` or ``x.trunk.onnx``; the file itself otherwise."""
    stem = model.name
    for suffix in (".int8.trunk.onnx", ".int8.onnx", ".trunk.onnx"):
        if stem.endswith(suffix):
            return model.with_name(stem[: -len(suffix)] + ".onnx")
    return model


def conv_macs_per_pixel(model: Path) -> dict[str, int]:
    """Multiply-accumulates per output pixel of each Conv node (stride 1 assumed: the RIDE
    and SiLK trunks keep full resolution), keyed by node name."""
    g = onnx.load(str(model)).graph
    inits = {i.name: list(i.dims) for i in g.initializer}
    out = {}
    for n in g.node:
        if n.op_type == "Conv" and n.input[1] in inits:
            c_out, c_in_g, kh, kw = inits[n.input[1]]
            out[n.name] = c_out * c_in_g * kh * kw
    return out


fail = functools.partial(exit_with, "profile_extractor")  # one line on stderr, exit 2 (or code)


def _shown(path: Path) -> str:
    """A model path as the JSON records it: relative to the repository when inside it."""
    repo = Path(__file__).resolve().parents[1]
    p = Path(path).resolve()
    return str(p.relative_to(repo)) if p.is_relative_to(repo) else str(path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--model", default=str(packaged_model_dir() / "ride-t.int8.trunk.onnx"))
    ap.add_argument("--size", default="320x256", help="network input W x H (default 320x256)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if onnx is None:
        fail("onnx is not installed (pip install onnx; it reads the convolutions' sizes)", 3)
    model = Path(args.model)
    if not model.is_file():  # the shipped default missing is "not available" (exit 3)
        fail(f"{model}: no such file", 3 if args.model == ap.get_default("model") else 2)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        fail(f"--size {args.size!r}: expected W x H, e.g. 320x256")
    if args.runs < 1:
        fail(f"--runs {args.runs}: must be at least 1")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.enable_profiling = True
    so.profile_file_prefix = "profile_extractor"
    sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    feed = {sess.get_inputs()[0].name: np.random.default_rng(0).random((1, 1, h, w), np.float32)}
    sess.run(None, feed)  # warm-up: its operators are left out of the profile below
    wall, cpu = [], []
    for _ in range(args.runs):
        t, c = time.perf_counter(), time.process_time()
        sess.run(None, feed)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    prof = Path(sess.end_profiling())
    events = json.loads(prof.read_text())
    prof.unlink()
    first = min((e for e in events if e.get("name") == "model_run"), key=lambda e: e["ts"])
    warm_end = first["ts"] + first["dur"]
    per_op: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] > warm_end:
            per_op[e["args"].get("op_name", "?")] += e["dur"] / 1e3
    ms = {op: round(v / args.runs, 2) for op, v in per_op.most_common()}
    conv_ms = sum(v for op, v in ms.items() if op in CONV_OPS)
    per_px = conv_macs_per_pixel(float_graph(model))
    # the trunk holds the backbone and the keypoint head only, not the descriptor head
    trunk = ".trunk" in model.name
    macs = sum(v for k, v in per_px.items() if not (trunk and "descriptor_head" in k)) * w * h
    rep = {
        "model": _shown(model),
        "input_wh": [w, h],
        "threads": args.threads,
        "wall_ms": [round(v, 1) for v in wall],
        "cpu_ms": [round(v, 1) for v in cpu],
        "op_ms": ms,
        "conv_gmac": round(macs / 1e9, 2),
        "conv_share": round(conv_ms / sum(ms.values()), 3) if ms else None,
        # on the CPU time of the runs (preemption by other jobs left out), the convolutions'
        # share of it taken from the profile
        "conv_gmac_per_cpu_s": (
            round(macs / 1e9 / (min(cpu) / 1e3 * conv_ms / sum(ms.values())), 1)
            if conv_ms
            else None
        ),
        "load_average": list(os.getloadavg()),
    }
    for op, v in ms.items():
        print(f"{op:>20s} {v:8.1f} ms")
    print(
        f"wall {min(wall):.0f}-{max(wall):.0f} ms, CPU {min(cpu):.0f}-{max(cpu):.0f} ms per run; "
        f"convolutions {rep['conv_gmac']} GMAC, {100 * rep['conv_share']:.0f} % of the kernel "
        f"time, {rep['conv_gmac_per_cpu_s']} GMAC per CPU second; "
        f"load average {rep['load_average'][0]:.1f}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")


if __name__ == "__main__":
    main()
