"""GPU speed table: learned extraction frames/s (ride, ride-t; fp32 and fp16) at 640x512 and
the tracker's frames/s on the bundled sample, written as Markdown into docs/benchmarks/.

    python tools/gpu_speed.py                      # on a machine with CUDA (tools/gpu_speed.sh)
    python tools/gpu_speed.py --dry-run -o /tmp/gpu.md   # anywhere: CPU, tiny sizes, 1 iteration

Extraction: onnxruntime's CUDAExecutionProvider on a 640x512 gray frame of the bundled
sample, the network only (session.run) and the whole RideExtractor call, median of
``--iters`` runs after ``--warmup``; fp16 = the fp32 graph converted with
onnxconverter-common (float16 inside, float32 inputs and outputs). Models: the shipped
ride-t; ride from the model folder when it is there, else random weights exported with
``ride-vo export --random ride`` (needs torch; speed does not depend on the weights), else
the row says why it is missing. Tracker: ``ride-vo run`` on the bundled sample with
``--device cuda`` for ride-t (native size, the GPU default) and ride, fps end to end.

``--backend torch`` (``auto`` picks it where onnxruntime has no CUDA but PyTorch does, as on
the lent device machines, which cannot be given the 239 MiB onnxruntime-gpu wheel) times the
same network in PyTorch instead: the exported graph's module (``ride_vo.ride.export``: the
plain network and its raw-layout tail) on CUDA in float32 and under float16 autocast, from
``model/<name>.pt`` or random weights, the network only (the extractor's keypoint selection
is not timed there; the tracker rows then run the extractor on the CPU and say so).

Without CUDA the script says so and, unless ``--dry-run``, exits 3 without writing the
table; ``--dry-run`` runs the same code on the CPU with tiny sizes (what tests check).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLE = ROOT / "sequences" / "synth_gentle"


def cuda_available() -> bool:
    try:
        import onnxruntime as ort
    except ImportError:
        return False
    return "CUDAExecutionProvider" in ort.get_available_providers()


def torch_cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def time_network_torch(
    name: str, precision: str, device: str, size: tuple[int, int], iters: int, warmup: int
) -> dict:
    """The exported graph's module (plain network + raw-layout tail) in PyTorch: median ms
    of one forward pass on a (1, 1, H, W) input, synchronised; float16 under autocast."""
    import torch

    from ride_vo.benchmarks.extract import time_call
    from ride_vo.ride import export as ex
    from ride_vo.ride.network import random_model

    ckpt = ROOT / "model" / f"{name}.pt"
    if ckpt.is_file():
        plain, cfg, _ = ex.plain_network(ckpt)
        note = "trained"
    else:
        plain, cfg, _ = ex.plain_network(random_model(name, 0))
        note = "random weights"
    net = ex._ExportWrapper(plain, cfg, "raw").eval().to(device)
    w, h = size
    x = torch.rand(1, 1, h, w, device=device)
    use_amp = precision == "fp16"
    amp_dtype = torch.float16 if device == "cuda" else torch.bfloat16

    def run() -> None:
        with torch.inference_mode(), torch.autocast(device, dtype=amp_dtype, enabled=use_amp):
            net(x)
        if device == "cuda":
            torch.cuda.synchronize()

    ms = 1e3 * statistics.median(time_call(run, iters, warmup))
    return {
        "note": note,
        "providers": [f"torch {device}"],
        "network_ms": ms,
        "extract_ms": float("nan"),
        "fps": 1e3 / ms,
        "fps_of": "network",
    }


def fp16_copy(src: Path, dst: Path) -> Path:
    """The fp32 graph with float16 weights and activations, float32 inputs and outputs."""
    import onnx
    from onnxconverter_common import float16

    m = float16.convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    onnx.save(m, str(dst))
    dst.with_suffix(".json").write_text(src.with_suffix(".json").read_text())
    return dst


def model_for(name: str, work: Path) -> tuple[Path | None, str]:
    """(ONNX path, note) of ``name``: the model folder's, else random weights."""
    from ride_vo.features import default_model_path

    p = default_model_path(name)
    if p.is_file():
        return p, "trained"
    out = work / f"{name}.onnx"
    r = subprocess.run(
        [sys.executable, "-m", "ride_vo.cli", "export", "--random", name, "-o", str(out)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0 or not out.is_file():
        why = (r.stderr.strip().splitlines() or ["export failed"])[-1]
        return None, f"no {name}.onnx and no random export ({why})"
    return out, "random weights"


def time_extraction(
    path: Path, providers: list[str], size: tuple[int, int], iters: int, warmup: int
) -> dict:
    import cv2

    from ride_vo.features.ride import RideExtractor

    img = cv2.imread(str(sorted((SAMPLE / "left").iterdir())[0]), cv2.IMREAD_GRAYSCALE)
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    ex = RideExtractor(path, max_keypoints=2000, providers=providers)
    x = ex.preprocess(img)[0]
    sess = ex.session
    name = sess.get_inputs()[0].name
    for _ in range(warmup):
        sess.run(None, {name: x})
        ex(img)
    net, total = [], []
    for _ in range(iters):
        t0 = time.perf_counter()
        sess.run(None, {name: x})
        net.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ex(img)
        total.append(time.perf_counter() - t0)
    return {
        "providers": sess.get_providers(),
        "network_ms": 1e3 * statistics.median(net),
        "extract_ms": 1e3 * statistics.median(total),
        "fps": 1.0 / statistics.median(total),
    }


def time_tracker(features: str, device: str, frames: int, work: Path, model_dir: Path) -> dict:
    out = work / f"run_{features}"
    env = dict(os.environ, RIDE_VO_MODEL_DIR=str(model_dir))
    cmd = [sys.executable, "-m", "ride_vo.cli", "run", str(SAMPLE), "--features", features,
           "--device", device, "--frames", f"0:{frames}", "--no-record", "-q", "-o", str(out)]  # fmt: skip
    if device == "cpu":  # the dry run: the CPU size
        cmd += ["--preset", "default"]
    else:
        cmd += ["--preset", "native"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    s = json.loads((out / "summary.json").read_text())
    return {
        "frames": s["frames_processed"],
        "posed": s["frames_posed"],
        "fps_loop": s["fps"],
        "fps_process": s["frames_processed"] / wall,
        "input_size": s["features"]["input_size"],
        "device": s["features"].get("device"),
        "ms_per_frame": s["ms_per_frame"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", default=str(ROOT / "docs" / "benchmarks" / "gpu.md"))
    p.add_argument("--json", default=None, help="also write the raw numbers here")
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--frames", type=int, default=100, help="tracker frames (default 100)")
    p.add_argument("--models", default="ride-t,ride", help="learned models (default ride-t,ride)")
    p.add_argument("--dry-run", action="store_true", help="CPU, 160x128, 1 iteration, 4 frames")
    p.add_argument("--backend", choices=("auto", "ort", "torch"), default="auto",
                   help="extraction through onnxruntime (ort) or the same network in PyTorch "
                   "(torch); auto: ort with CUDA, else torch with CUDA")  # fmt: skip
    a = p.parse_args(argv)
    cuda = cuda_available()
    backend = a.backend
    if backend == "auto":
        backend = "torch" if not cuda and torch_cuda_available() else "ort"
    if not a.dry_run and backend == "ort" and not cuda:
        print("gpu_speed: onnxruntime has no CUDAExecutionProvider here (install the gpu extra "
              "on a machine with an NVIDIA GPU); nothing measured", file=sys.stderr)  # fmt: skip
        return 3
    if not a.dry_run and backend == "torch" and not torch_cuda_available():
        print("gpu_speed: PyTorch has no CUDA here; nothing measured", file=sys.stderr)
        return 3
    if a.dry_run:
        providers, device, size, iters, warmup, frames = ["CPUExecutionProvider"], "cpu", (160, 128), 1, 0, 4  # fmt: skip
    else:
        providers, device, size = ["CUDAExecutionProvider", "CPUExecutionProvider"], "cuda", (640, 512)  # fmt: skip
        iters, warmup, frames = a.iters, a.warmup, a.frames
    track_device = device if backend == "ort" else "cpu"  # torch: onnxruntime is on the CPU
    rows, track_rows = [], []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu-speed-") as tmp:
        work = Path(tmp)
        mdir = work / "models"
        mdir.mkdir()
        for name in [m.strip() for m in a.models.split(",") if m.strip()]:
            path, note = model_for(name, work)
            if path is not None:  # also the tracker rows' models
                for f in (path, path.with_suffix(".json")):
                    (mdir / f"{name}{f.suffix}").write_bytes(f.read_bytes())
            elif backend == "ort":
                rows.append({"model": name, "precision": "-", "note": note})
                continue
            for prec in ("fp32", "fp16"):
                row = {"model": name, "precision": prec, "note": note if backend == "ort" else "-"}
                try:
                    if backend == "torch":  # the note comes with the timing
                        row.update(time_network_torch(name, prec, device, size, iters, warmup))
                    else:
                        src = (
                            path if prec == "fp32" else fp16_copy(path, work / f"{name}.fp16.onnx")
                        )
                        row.update(time_extraction(src, providers, size, iters, warmup))
                except Exception as e:  # noqa: BLE001 - a row says what failed
                    row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"
                rows.append(row)
        for name in ("orb", "ride-t", "ride"):
            if name != "orb" and not (mdir / f"{name}.onnx").is_file():
                continue
            track_rows.append(
                {"features": name, **time_tracker(name, track_device, frames, work, mdir)}
            )
    elapsed = time.perf_counter() - t_start
    gpu = "CPU (dry run)" if a.dry_run else _gpu_name()
    lines = [
        "# GPU speed",
        "",
        f"Written by `python tools/gpu_speed.py{' --dry-run' if a.dry_run else ''}` "
        f"({elapsed:.0f} s) on {gpu}, {platform.platform()}.",
        "",
        f"Extraction at {size[0]}x{size[1]}, 2,000 keypoints, median of {iters} after "
        f"{warmup} warm-up runs:",
        "",
        "| model | weights | precision | provider | network ms | extract ms | frames/s |",
        "|---|---|---|---|---:|---:|---:|",
    ]
    if backend == "torch":
        lines[-4:-3] = [
            "Extraction timed in PyTorch (`--backend torch`: onnxruntime has no CUDA here), "
            f"the network alone at {size[0]}x{size[1]}, median of {iters} after {warmup} "
            "warm-up runs; frames/s of the network (the extractor's keypoint selection not "
            "timed):"
        ]
    for r in rows:
        if "fps" in r:
            ext = "-" if math.isnan(r["extract_ms"]) else f"{r['extract_ms']:.1f}"
            lines.append(
                f"| {r['model']} | {r['note']} | {r['precision']} | {r['providers'][0]} | "
                f"{r['network_ms']:.1f} | {ext} | {r['fps']:.1f} |"
            )
        else:
            lines.append(
                f"| {r['model']} | {r['note']} | {r['precision']} | - | - | - | "
                f"{r.get('error', 'not measured')} |"
            )
    lines += [
        "",
        f"Tracker on the bundled sample ({SAMPLE.name}, frames 0-{frames - 1}, "
        f"`--device {track_device}`, no recording):",
        "",
        "| features | input size | frames posed | frames/s (tracking loop) | frames/s (whole process) |",
        "|---|---|---|---:|---:|",
    ]
    for r in track_rows:
        if "error" in r:
            lines.append(f"| {r['features']} | - | - | {r['error']} | - |")
            continue
        size_s = "native" if r["input_size"] is None else f"{r['input_size']} px"
        lines.append(
            f"| {r['features']} | {size_s} | {r['posed']}/{r['frames']} | "
            f"{r['fps_loop']:.1f} | {r['fps_process']:.1f} |"
        )
    out = Path(a.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    if a.json:
        Path(a.json).write_text(json.dumps({"extraction": rows, "tracker": track_rows}, indent=2))
    print(f"wrote {out} ({elapsed:.0f} s)")
    return 0


def _gpu_name() -> str:
    try:
        r = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=20,
        )
        return r.stdout.strip().splitlines()[0] if r.returncode == 0 and r.stdout else "a GPU"
    except (OSError, subprocess.SubprocessError):
        return "a GPU"


if __name__ == "__main__":
    sys.exit(main())
