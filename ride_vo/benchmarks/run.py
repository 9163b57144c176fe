"""``ride-vo bench run``: end-to-end tracker speed per feature method and input size.

Runs :func:`ride_vo.tracker.track` (the same code as ``ride-vo run``, recording off) on the
first frames of a sequence once per (features, input size) and reports frames per second
end to end (wall time of the whole run: reading, rectification, features, depth, matching,
pose, refinement, outputs) with the mean milliseconds per frame of each stage, as a
Markdown table and JSON. The extraction-only benchmark is ``ride-vo bench extract``.

Every row's features and settings are checked before the first run; the files are rewritten
after every run, so that a failed or interrupted bench keeps the rows measured (JSON
``status``: ``complete``, or ``incomplete`` / ``failed`` / ``interrupted`` with fewer rows
than ``runs_planned``).

Input size is the longest image side given to the extractor (``native``: the sequence's own
size); keypoints are still returned in full-resolution pixels. The tracker's own default for
learned features is 320 px (see ``ride_vo.tracker.resolve_features``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
from pathlib import Path

from ride_vo.benchmarks import at_least_1

HELP = "end-to-end tracker frames per second per feature method and input size"


# One tracker run in a fresh interpreter, with whichever ride_vo is first on sys.path: the
# same code runs the current tree and a --baseline checkout (whose API it must share:
# ride_vo.tracker.preset / track, ride_vo.datasets.open_sequence)
_ONE_RUN = """
import json, os, sys, time
src = os.environ.get("RIDE_VO_BENCH_SOURCE")
if src:  # that checkout's ride_vo, ahead of an editable install's import hook
    sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    sys.path.insert(0, src)
import ride_vo
from ride_vo.datasets import open_sequence
from ride_vo.tracker import preset, track
a = json.loads(sys.argv[1])
try:
    seq = open_sequence(a["sequence"], ground_truth=a["ground_truth"])
    cfg = preset(a["preset"])
    cfg.features, cfg.record, cfg.input_size = a["features"], a["record"], a["input_size"]
    for k, v in a["set"].items():
        if hasattr(cfg, k):
            setattr(cfg, k, v)
    frames = range(a["start"], min(a["end"], len(seq)))
    t0, c0 = time.perf_counter(), time.process_time()
    res = track(seq, cfg, a["out"], frames=frames)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
except Exception as e:  # ride_vo's own errors (RideVOError): their message and exit code
    if not hasattr(e, "exit_code"):
        raise
    print("BENCH_ERROR " + json.dumps({"exit_code": e.exit_code, "message": str(e)}))
    sys.exit(e.exit_code)
out = {"wall_s": wall, "cpu_s": cpu, "summary": res.summary, "package": ride_vo.__file__}
print("BENCH_JSON " + json.dumps(out))
"""


def _sizes(text: str) -> list[int | None]:
    out: list[int | None] = []
    for part in text.split(","):
        part = part.strip().lower()
        if part in ("native", "full", "none"):
            out.append(None)
            continue
        try:
            v = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--sizes: {part!r} is not a longest side in px or 'native'"
            ) from None
        if v < 64:
            raise argparse.ArgumentTypeError(f"--sizes: {v} px is too small (>= 64)")
        out.append(v)
    return out


def _frames(text: str) -> tuple[int, int]:
    """'N' (the first N frames) or 'START:END' (0-based, END exclusive)."""
    try:
        if ":" in text:
            a, b = text.split(":")
            start, end = int(a or 0), int(b)
        else:
            start, end = 0, int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--frames: {text!r} is not a frame count or START:END"
        ) from None
    if end - start < 2 or start < 0:
        raise argparse.ArgumentTypeError(f"--frames {text}: need at least 2 frames")
    return start, end


def _repeat(text: str) -> int:
    return at_least_1(text, "runs of every row")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sequence",
        nargs="?",
        default="sequences/synth_gentle",
        help="stereo sequence (default sequences/synth_gentle)",
    )
    p.add_argument(
        "--features",
        nargs="+",
        default=["sift", "orb"],
        help="feature methods (sift orb akaze ride-t ride silk-t ...; default sift orb)",
    )
    p.add_argument(
        "--sizes",
        type=_sizes,
        default=[None],
        help="extractor input sizes, comma list of longest sides in px or 'native' "
        "(default native; learned features at native size are slow on CPU)",
    )
    p.add_argument(
        "--frames",
        type=_frames,
        default=(0, 20),
        help="N (the first N frames, default 20) or START:END (0-based, END exclusive)",
    )
    p.add_argument("--preset", default="default", help="tracker preset (default, fast, ...)")
    p.add_argument(
        "--record", action="store_true", help="write the rerun recording too, as `ride-vo run` does"
    )
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="tracker settings for every run (JSON values), e.g. prefetch_frames=0",
    )
    p.add_argument(
        "--against",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="also run each row with these tracker settings over --set, alternating with "
        "--set alone (a setting's cost beside its baseline in one run), e.g. sgbm_scale=0.5",
    )
    p.add_argument(
        "--baseline",
        metavar="SRC",
        default=None,
        help="also run each row with the ride_vo package under SRC (another checkout, e.g. "
        "from `git archive`), alternating with the current code, each in its own process",
    )
    p.add_argument(
        "--ground-truth",
        default=None,
        help="TUM file of ground truth for the ATE column (else the sequence's own, if any)",
    )
    p.add_argument(
        "--repeat",
        type=_repeat,
        default=1,
        help="run every row this many times, in rounds (default 1): noisy machines",
    )
    p.add_argument(
        "-o",
        "--output",
        default=None,
        help="JSON output, rewritten after every run: its status is 'complete' once all runs "
        "are done ('incomplete', 'interrupted' or 'failed' keep the runs measured so far)",
    )
    p.add_argument(
        "--markdown", default=None, help="also write the table as Markdown here (as often)"
    )


def bench_one(
    seq,
    features: str,
    size: int | None,
    frames: int | tuple[int, int],
    preset: str,
    record: bool = False,
    settings: dict | None = None,
    source: str | None = None,
    ground_truth: str | None = None,
) -> dict:
    """One tracker run in a subprocess (``source``: the ride_vo checkout to import, None =
    the current one); returns fps, per-stage ms and what the tracker reported."""
    import subprocess
    import sys
    import tempfile

    from ride_vo.errors import InputError, NotAvailableError, NothingTracked

    start, end = (0, frames) if isinstance(frames, int) else frames
    arg = {
        "sequence": str(seq.path),
        "features": features,
        "input_size": 0 if size is None else size,  # 0: native (None would be the auto size)
        "preset": preset,
        "record": record,
        "set": settings or {},
        "start": start,
        "end": end,
        "ground_truth": ground_truth,
    }
    env = dict(os.environ)
    env.pop("RIDE_VO_BENCH_SOURCE", None)
    if source is not None:
        env["RIDE_VO_BENCH_SOURCE"] = str(Path(source).resolve())
    # the run's outputs in a folder of this process, removed even when the run is killed
    with tempfile.TemporaryDirectory(prefix="ride-vo-bench-") as out:
        p = subprocess.run(
            [sys.executable, "-c", _ONE_RUN, json.dumps({**arg, "out": out})],
            capture_output=True,
            text=True,
            env=env,
        )
    err = next((x for x in p.stdout.splitlines() if x.startswith("BENCH_ERROR ")), None)
    if err is not None:  # the run's own one-line error, with its exit code
        e = json.loads(err[len("BENCH_ERROR ") :])
        cls = {3: NotAvailableError, 4: NothingTracked}.get(e["exit_code"], InputError)
        raise cls(f"bench run: {features} ({source or 'current'}): {e['message']}")
    line = next((x for x in p.stdout.splitlines() if x.startswith("BENCH_JSON ")), None)
    if p.returncode != 0 or line is None:
        err = (p.stderr.strip().splitlines() or ["no output"])[-1]
        raise InputError(f"bench run: {features} ({source or 'current'}) failed: {err}")
    got = json.loads(line[len("BENCH_JSON ") :])
    want = Path(source).resolve() if source is not None else Path(__file__).resolve().parents[2]
    if not Path(got["package"]).resolve().is_relative_to(want):
        raise InputError(f"bench run: imported {got['package']}, not the ride_vo under {want}")
    s, wall = got["summary"], got["wall_s"]
    ms = {k: float(v) for k, v in s["ms_per_frame"].items()}
    n = int(s["frames_processed"])
    loop_ms = 1e3 * float(s["elapsed_s"]) / max(n, 1)
    if "other" not in ms:  # an older tracker: what its stages do not account for
        ms["unaccounted"] = loop_ms - sum(ms.values())
    total = sum(ms.values())
    feat = ms.get("features", 0.0)
    acc = s.get("accuracy") or {}
    backend = s.get("backend_ms") or {}
    return {
        "code": "baseline" if source else "current",
        "features": s["features"]["name"],
        "input_size": s["features"].get("input_size"),
        "frames": n,
        "first_frame": start,
        "posed": int(s["frames_posed"]),
        "keyframes": int(s["keyframes"]),
        "wall_s": wall,
        "fps": n / wall if wall > 0 else None,
        # CPU time of the whole process (all its threads) per frame: on a machine shared
        # with other jobs, the figure that depends least on what else is running
        "cpu_ms_per_frame": 1e3 * got["cpu_s"] / max(n, 1),
        "loop_fps": n / float(s["elapsed_s"]) if s["elapsed_s"] else None,
        "ms_per_frame": ms,
        "wall_ms_per_frame": loop_ms,
        # everything but the extractor, per frame (the prefetch overlap not credited)
        "backend_ms_mean": loop_ms - feat - ms.get("overlap", 0.0),
        "backend_ms_median": backend.get("median"),
        "non_feature_share": (total - feat) / total if total > 0 else None,
        "ate_sim3_mm": acc.get("ate_sim3_rmse_mm"),
        "ate_se3_mm": acc.get("ate_se3_rmse_mm"),
        "load_average": list(os.getloadavg()),
    }


def _label(row: dict) -> str:
    """The code column: 'current' or 'baseline', with the --against settings of the row."""
    extra = row.get("against") or {}
    code = row.get("code", "current")
    return code + "".join(f", {k}={json.dumps(v)}" for k, v in extra.items())


def markdown_table(result: dict) -> str:
    from ride_vo.tracking.report import MAIN_STAGES as STAGES  # the ms_per_frame keys

    m = result["machine"]
    a, b = result["frame_range"]
    status = result.get("status", "complete")
    lines = [
        f"Sequence {result['sequence']}, frames {a}-{b - 1} (0-based), preset "
        f"{result['preset']}, recording {'on' if result.get('record') else 'off'}; "
        f"{m['cpus']} CPUs, load average {m['loadavg_start'][0]:.1f} at start, "
        f"{m['loadavg_end'][0]:.1f} at end.",
        *(
            []
            if status == "complete"
            else [f"Status {status}: {len(result['rows'])} of {result['runs_planned']} runs."]
        ),
        "",
        "| code | features | input size | frames posed | fps (end to end) | CPU ms/frame | "
        "feature ms | back-end ms mean / median | ms/frame: "
        + " / ".join(STAGES)
        + " / unaccounted | ATE Sim(3) mm |",
        "|---|---|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for r in result["rows"]:
        ms = r["ms_per_frame"]
        stages = " / ".join(f"{ms[k]:.0f}" if k in ms else "-" for k in STAGES)
        # what no stage accounts for ('other' of a current tracker, the remainder of an
        # older one's wall time), and any stage the table has no column for
        other = ms.get("other", ms.get("unaccounted", 0.0)) + sum(
            v for k, v in ms.items() if k not in STAGES and k not in ("other", "unaccounted")
        )
        size = "native" if r["input_size"] is None else f"{r['input_size']} px"
        med = "-" if r.get("backend_ms_median") is None else f"{r['backend_ms_median']:.0f}"
        ate = "-" if r.get("ate_sim3_mm") is None else f"{r['ate_sim3_mm']:.3f}"
        lines.append(
            f"| {_label(r)} | {r['features']} | {size} | "
            f"{r['posed']}/{r['frames']} | {r['fps']:.2f} | {r['cpu_ms_per_frame']:.0f} | "
            f"{ms.get('features', 0.0):.0f} | "
            f"{r['backend_ms_mean']:.0f} / {med} | {stages} / {other:.0f} | {ate} |"
        )
    return "\n".join(lines)


def _row_config(preset_name: str, features: str, size: int | None, record: bool, settings: dict):
    """The tracker settings of one row, built as ``_ONE_RUN`` builds them."""
    from ride_vo.tracker import preset

    cfg = preset(preset_name)
    cfg.features, cfg.record, cfg.input_size = features, record, 0 if size is None else size
    for k, v in settings.items():
        setattr(cfg, k, v)
    return cfg


def check_rows(args: argparse.Namespace, settings: dict, variants: list[dict]) -> None:
    """Before the first run: every row's settings pass the tracker's checks and its
    extractor loads (a missing model is a NotAvailableError, exit 3; an unknown name or a
    bad value an InputError, exit 2), so that no row fails after others were measured."""
    from ride_vo import features as extractors
    from ride_vo.errors import RideVOError
    from ride_vo.tracker import preset
    from ride_vo.tracking import extraction

    preset(args.preset)  # an unknown --preset, as itself
    for features in args.features:
        for size in args.sizes:
            for extra in variants:
                where = f"--features {features}" + "".join(
                    f" --against {k}={json.dumps(v)}" for k, v in extra.items()
                )
                try:
                    cfg = _row_config(
                        args.preset, features, size, args.record, {**settings, **extra}
                    )
                    cfg.check()
                    name, input_size, _ = extraction.resolve_features(cfg)
                    opts = extraction.extractor_options(cfg, name, input_size)
                    extractors.load_extractor(name, **opts)
                except RideVOError as e:
                    raise type(e)(f"bench run: {where}: {e}") from None


def _write(path: Path, text: str) -> None:
    """Replace ``path`` in one step: an interrupt in the middle leaves the previous version."""
    part = path.with_name(path.name + ".partial")
    part.write_text(text)
    os.replace(part, path)


def main(args: argparse.Namespace) -> int:
    from ride_vo.benchmarks import check_writable
    from ride_vo.datasets import open_sequence
    from ride_vo.errors import InputError
    from ride_vo.tracker import parse_frames

    seq = open_sequence(args.sequence, ground_truth=args.ground_truth)
    # the checks of `ride-vo run --frames` (an empty range, negative numbers), END clamped
    frames = parse_frames("{}:{}".format(*args.frames), len(seq))
    if len(frames) < 2:
        raise InputError(f"--frames {frames.start}:{frames.stop}: need at least 2 frames")
    start, end = frames.start, frames.stop
    from ride_vo.tracking.config import TrackerConfig, parse_settings

    settings = parse_settings(args.set, flag="bench run: --set")
    against = parse_settings(args.against, flag="bench run: --against")
    # the current tree's names, types and ranges, before any run (a --baseline checkout
    # ignores a setting it does not have)
    TrackerConfig.from_dict({**settings, **against})
    for flag, out in (("-o", args.output), ("--markdown", args.markdown)):
        if out:  # before the runs, not after them: a bench can take many minutes
            check_writable(Path(out), flag, "bench run")
    if args.baseline is not None and not (Path(args.baseline) / "ride_vo").is_dir():
        raise InputError(f"bench run: --baseline {args.baseline}: no ride_vo package there")
    result = {
        "sequence": str(args.sequence),
        "frames": end - start,
        "frame_range": [start, end],
        "preset": args.preset,
        "record": args.record,
        "settings": settings,
        "against": against,
        "baseline": args.baseline,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "loadavg_start": list(os.getloadavg()),
        },
        "rows": [],
    }
    sources = [None] if args.baseline is None else [args.baseline, None]
    variants = [{}] + ([against] if against else [])
    check_rows(args, settings, variants)
    # every row, in rounds: each round runs every features, size, code and settings once
    plan = list(itertools.product(range(args.repeat), args.features, args.sizes, sources, variants))
    result["runs_planned"] = len(plan)

    def save(status: str) -> str:
        """Write the JSON and Markdown as they stand (after every run, not only at the end)."""
        result["status"] = status
        result["machine"]["loadavg_end"] = list(os.getloadavg())
        table = markdown_table(result)
        if args.output:
            _write(Path(args.output), json.dumps(result, indent=2))
        if args.markdown:
            _write(Path(args.markdown), table + "\n")
        return table

    try:
        for rnd, features, size, src, extra in plan:
            row = bench_one(
                seq,
                features,
                size,
                (start, end),
                args.preset,
                args.record,
                {**settings, **extra},
                src,
                args.ground_truth,
            )
            row["round"] = rnd
            row["against"] = extra
            result["rows"].append(row)
            save("incomplete")
            print(
                f"{_label(row)} {row['features']} @ {row['input_size'] or 'native'}: "
                f"{row['fps']:.2f} fps, {row['cpu_ms_per_frame']:.0f} CPU ms/frame "
                f"({row['posed']}/{row['frames']} posed)",
                flush=True,
            )
    except BaseException as e:  # Ctrl-C, SIGTERM or a failed run: keep the rows measured
        if not isinstance(e, KeyboardInterrupt):
            result["error"] = str(e)
        save("interrupted" if isinstance(e, KeyboardInterrupt) else "failed")
        raise
    print(save("complete"))
    empty = [r for r in result["rows"] if r["posed"] == 0]
    if empty:  # a frame rate of a tracker that tracked nothing is not a result
        from ride_vo.errors import NothingTracked

        which = sorted({f"{r['features']} @ {r['input_size'] or 'native'}" for r in empty})
        raise NothingTracked(
            f"{len(empty)} of {len(result['rows'])} runs posed no frame ({', '.join(which)}); "
            "`ride-vo run` on the same frames says why (the table and files are written)"
        )
    return 0
