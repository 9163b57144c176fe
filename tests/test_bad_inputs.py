"""``ride-vo run`` on every kind of bad input, and stopped by SIGINT / SIGTERM mid-run.

Each case runs the real entry point in a subprocess and must end with one clear line on
stderr (naming the file or option and the problem), exit with the documented code
(``ride_vo.cli``: 0 done, 2 bad input, 4 nothing tracked, 130 SIGINT, 143 SIGTERM), print
no traceback, and leave outputs that are valid for what was processed: nothing at all
when the input is refused before tracking; otherwise a summary.json whose status says how
the run ended, a trajectory.txt with one row per posed frame and a run.rrd that
``rerun rrd verify`` accepts.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from tracker_scene import break_png_pixels, make_sequence

N_BASE = 4  # frames of the rendered sequence every case starts from
N_LONG = 1500  # frames of the sequence the signal cases stop mid-run


def _rerun() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    assert found, "the rerun CLI (rerun-sdk, a dependency of ride-vo) is not installed"
    return found


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    root, _ = make_sequence(tmp_path_factory.mktemp("bad_inputs") / "base", n_frames=N_BASE)
    return root


def _frame(d: Path, side: str, i: int) -> Path:
    return d / side / f"frame_{i:04d}.png"


def _gray(d: Path, side: str, i: int, size: tuple[int, int]) -> None:
    cv2.imwrite(str(_frame(d, side, i)), np.full((size[1], size[0]), 128, np.uint8))


def _long(d: Path, base: Path) -> None:
    """N_LONG frames going back and forth over the base frames (hard links), no ground truth."""
    for name in ("left", "right", "groundtruth.txt", "times.txt"):
        p = d / name
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    order = list(range(N_BASE)) + list(range(N_BASE - 2, 0, -1))
    for side in ("left", "right"):
        (d / side).mkdir()
        for i in range(N_LONG):
            os.link(_frame(base, side, order[i % len(order)]), d / side / f"frame_{i:05d}.png")


def _mono_video(d: Path) -> Path:
    v = d / "mono.avi"
    w = cv2.VideoWriter(str(v), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(3):
        w.write(np.full((48, 64, 3), 40 * i + 20, np.uint8))
    w.release()
    return v


def _mono_folder(d: Path) -> Path:
    f = d / "images"
    f.mkdir()
    for i in range(3):
        shutil.copy(_frame(d, "left", i), f / f"{i:03d}.png")
    return f


@dataclass
class Case:
    prepare: Callable[[Path, Path], Path | None]  # (sequence copy, base) -> SEQ (None: the copy)
    rc: int
    last_line: tuple[str, ...]  # every one of these is in the last line of stderr
    outputs: str  # none | finished | failed | interrupted
    out: str = "out"  # the -o argument, relative to the case folder
    signal: int | None = None  # sent once the run has written its first summary
    again: bool = False  # then Ctrl-C 0.05-0.2 s later, while the outputs are being finished
    skipped: int = 0  # frames recorded as skipped
    lost: int = 0  # frames recorded as lost


def _no_calibration(d: Path, base: Path) -> None:
    (d / "endoscope_calibration.yaml").unlink()


def _bad_calibration(d: Path, base: Path) -> None:
    (d / "endoscope_calibration.yaml").write_text("%YAML:1.0\nM1: [1, 2\n")


def _one_right_missing(d: Path, base: Path) -> None:
    _frame(d, "right", N_BASE - 1).unlink()


def _all_left_small(d: Path, base: Path) -> None:
    for i in range(N_BASE):
        _gray(d, "left", i, (120, 100))


def _one_right_small(d: Path, base: Path) -> None:
    _gray(d, "right", 2, (120, 100))


def _first_left_small(d: Path, base: Path) -> None:
    _gray(d, "left", 0, (120, 100))


def _all_right_small(d: Path, base: Path) -> None:
    for i in range(N_BASE):
        _gray(d, "right", i, (120, 100))


def _truncated(d: Path, base: Path) -> None:
    f = _frame(d, "left", 2)
    f.write_bytes(f.read_bytes()[:200])


def _empty(d: Path, base: Path) -> None:
    _frame(d, "right", 1).write_bytes(b"")


def _right_undecodable(d: Path, base: Path) -> None:
    """The first keyframe's right image: header and IEND intact, pixel data broken, so only
    the decode the keyframe asks for finds it bad."""
    break_png_pixels(_frame(d, "right", 0))


def _not_an_image(d: Path, base: Path) -> None:
    _frame(d, "left", 2).write_text("not an image\n")


def _file_in_the_way(d: Path, base: Path) -> None:
    (d.parent / "taken").write_text("keep me\n")


CASES: dict[str, Case] = {
    "missing path": Case(
        lambda d, b: d / "no_such_sequence", 2, ("no_such_sequence", "no such file"), "none"
    ),
    "missing calibration": Case(_no_calibration, 2, ("calibration",), "none"),
    "unreadable calibration": Case(
        _bad_calibration, 2, ("endoscope_calibration.yaml", "cannot parse"), "none"
    ),
    "mismatched left/right counts": Case(
        _one_right_missing,
        2,
        (f"left/ has {N_BASE} images but right/ has {N_BASE - 1}",),
        "none",
    ),
    "calibration of the wrong image size": Case(
        _all_left_small,
        2,
        ("endoscope_calibration.yaml", "does not match the 120x100 images"),
        "none",
    ),
    "one right image of the wrong size": Case(
        _one_right_small,
        0,
        ("frame 2 skipped", "right/frame_0002.png", "120x100"),
        "finished",
        skipped=1,
    ),
    # the first frame is skipped like any other, not taken as the sequence's size
    "first left image of the wrong size": Case(
        _first_left_small,
        0,
        ("frame 0 skipped", "left/frame_0000.png", "120x100"),
        "finished",
        skipped=1,
    ),
    "truncated frame": Case(
        _truncated,
        0,
        ("frame 2 skipped", "left/frame_0002.png", "truncated"),
        "finished",
        skipped=1,
    ),
    "empty frame": Case(
        _empty, 0, ("frame 1 skipped", "right/frame_0001.png", "empty file"), "finished", skipped=1
    ),
    "non-image frame": Case(
        _not_an_image,
        0,
        ("frame 2 skipped", "left/frame_0002.png", "not a decodable image"),
        "finished",
        skipped=1,
    ),
    "a keyframe's right image that does not decode": Case(
        _right_undecodable,
        0,
        ("frame 0", "right image not usable", "right/frame_0000.png", "not a decodable image"),
        "finished",
        lost=1,
    ),
    "all frames skipped (every right image the wrong size)": Case(
        _all_right_small,
        4,
        ("ride-vo run: error: nothing could be tracked", f"0 of {N_BASE} frames posed"),
        "failed",
        skipped=N_BASE,
    ),
    "output path is a file": Case(
        _file_in_the_way, 2, ("-o", "taken", "exists and is not a folder"), "none", out="taken"
    ),
    "output path under a file": Case(
        _file_in_the_way,
        2,
        ("-o", "taken/out", "cannot create the output folder"),
        "none",
        out="taken/out",
    ),
    "monocular video": Case(
        lambda d, b: _mono_video(d), 2, ("mono.avi", "stereo sequences only"), "none"
    ),
    "monocular image folder": Case(
        lambda d, b: _mono_folder(d), 2, ("images", "stereo sequences only"), "none"
    ),
    "SIGINT mid-run": Case(
        _long, 130, ("ride-vo run: interrupted",), "interrupted", signal=signal.SIGINT
    ),
    "SIGTERM mid-run": Case(
        _long, 143, ("ride-vo run: terminated (SIGTERM)",), "interrupted", signal=signal.SIGTERM
    ),
    "SIGINT twice": Case(
        _long, 130, ("ride-vo run: interrupted",), "interrupted", signal=signal.SIGINT, again=True
    ),
    "SIGTERM, then SIGINT": Case(
        _long,
        143,
        ("ride-vo run: terminated (SIGTERM)",),
        "interrupted",
        signal=signal.SIGTERM,
        again=True,
    ),
}


def _start(argv: list[str], cwd: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "RIDE_VO_MODEL_DIR"}
    return subprocess.Popen(
        [sys.executable, "-m", "ride_vo", *argv],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a shell without job control starts background jobs with SIGINT ignored, and an
        # ignored signal stays ignored across exec: give the child Ctrl-C's default back
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _signal_when_running(proc: subprocess.Popen, summary: Path, sig: int, again: bool) -> None:
    deadline = time.monotonic() + 180
    while not summary.is_file():
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before it was signalled"
        assert time.monotonic() < deadline, "the run wrote no summary within 180 s"
        time.sleep(0.05)
    proc.send_signal(sig)
    if again:  # impatient Ctrl-Cs must not cut the final writes short
        for gap in (0.05, 0.05, 0.1):
            time.sleep(gap)
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_one_clear_line_and_valid_outputs(name, base, tmp_path) -> None:
    case = CASES[name]
    d = tmp_path / "seq"
    shutil.copytree(base, d)
    seq = case.prepare(d, base) or d
    out = tmp_path / case.out
    taken = (tmp_path / "taken").read_text() if (tmp_path / "taken").exists() else None
    argv = ["run", str(seq), "-o", str(out), "--features", "orb", "-q"]
    proc = _start(argv, tmp_path)
    if case.signal is not None:
        _signal_when_running(proc, out / "summary.json", case.signal, case.again)
    try:
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        proc.kill()
    text = stdout + stderr
    assert "Traceback" not in text, text
    assert proc.returncode == case.rc, text
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert lines, "no message on stderr"
    for part in case.last_line:
        assert part in lines[-1], f"{part!r} not in the last line {lines[-1]!r}"
    if case.rc == 2:  # refused before tracking: one line in all, no outputs
        assert len(lines) == 1, stderr
        assert lines[0].startswith("ride-vo run: error: "), lines[0]
    if taken is not None:
        assert (tmp_path / "taken").read_text() == taken
    if case.outputs == "none":
        assert not (out.is_dir() and any(out.iterdir()))
        return
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == case.outputs
    assert len(s["skipped_frames"]) == case.skipped
    rows = [
        ln for ln in (out / "trajectory.txt").read_text().splitlines() if not ln.startswith("#")
    ]
    assert len(rows) == s["frames_posed"]
    if case.outputs == "finished":
        assert s["frames_processed"] == N_BASE
        assert s["frames_posed"] == N_BASE - case.skipped - case.lost
        assert len(s["lost_frames"]) == case.lost
    elif case.outputs == "failed":
        assert s["frames_posed"] == 0 and s["frames_processed"] == N_BASE
        assert s["error"] in lines[-1]
    else:  # stopped mid-run, with what it had tracked so far
        assert 0 < s["frames_processed"] < N_LONG and s["frames_posed"] > 0
    r = subprocess.run(
        [_rerun(), "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr
