#!/usr/bin/env python
"""Open a recording in the Rerun web viewer in headless Chromium and look at it.

Serves the .rrd with ``rerun --serve-web`` (loopback only), loads the viewer page in
headless Chromium (software WebGL: SwiftShader), driven over the DevTools protocol on a
pipe (no extra packages), and screenshots it every few seconds until the left-image view
(top of the right column of the ``ride-vo run`` layout) shows an image, or until
``--wait`` runs out. Server and browser are killed when it ends.

    python tools/check_viewer.py runs/<name>/run.rrd -o runs/<name>/web_viewer.png

The viewer streams the recording in and follows it to its last frame; each frame's JPEG
is decoded when that frame is shown, and until it is the view draws only the keypoints
and matches over a loading indicator (later frames: the previous image, dimmed). With
software rendering on a few cores that takes from seconds to minutes, so the check waits
for the image instead of screenshotting at a fixed time. The viewer is told to render
with WebGL: with WebGPU enabled (``--renderer webgpu``) on SwiftShader it crashes at
start (a 32 MiB mapped buffer is over that adapter's limit).

Prints one JSON line (screenshot, seconds waited, pixel statistics, ok). Exit status 0
when the image is seen, 1 when not, 2 when chromium, rerun or the recording is missing.
Needs Debian's ``chromium`` (``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OVERLAY_RGB = [(255, 200, 0), (40, 220, 60), (230, 40, 40)]  # ride_vo.recording's colours


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False


def _pipe_fds(read_end: int, write_end: int) -> None:
    """In the browser's child process: its DevTools pipe ends on fds 3 (in) and 4 (out)."""
    import fcntl

    a = fcntl.fcntl(read_end, fcntl.F_DUPFD, 100)  # out of the way of 3 and 4 first
    b = fcntl.fcntl(write_end, fcntl.F_DUPFD, 100)
    os.dup2(a, 3)
    os.dup2(b, 4)


class Cdp:
    """Chrome DevTools protocol over ``--remote-debugging-pipe`` (NUL-framed JSON)."""

    def __init__(self, to_browser: int, from_browser: int) -> None:
        self.w, self.r = to_browser, from_browser
        self.buf = b""
        self.next_id = 0
        self.events: list[dict] = []

    def _read_msg(self, deadline: float) -> dict:
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no answer from chromium")
            ready, _, _ = select.select([self.r], [], [], min(left, 1.0))
            if ready:
                data = os.read(self.r, 1 << 20)
                if not data:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self.buf += data
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict:  # fmt: skip
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            m = self._read_msg(deadline)
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)


def console_lines(events: list[dict]) -> list[str]:
    """The page's console output, exceptions and browser log entries (debug left out)."""
    out = []
    for e in events:
        p = e.get("params", {})
        if e.get("method") == "Runtime.consoleAPICalled" and p.get("type") != "debug":
            args = " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"])
            out.append(f"console.{p.get('type')}: {args}")
        elif e.get("method") == "Runtime.exceptionThrown":
            out.append(f"exception: {p.get('exceptionDetails', {}).get('text')}")
        elif e.get("method") == "Log.entryAdded":
            en = p.get("entry", {})
            out.append(f"log.{en.get('level')}: {en.get('text')}")
    return out


def _stop(p: subprocess.Popen | None) -> None:
    if p is None or p.poll() is not None:
        return
    os.killpg(p.pid, 15)  # its own session: the browser's helper processes go with it
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, 9)
        p.wait()


def screenshot(
    rrd: Path,
    out: Path,
    done: Callable[[np.ndarray], bool],
    size: tuple[int, int] = (1600, 1000),
    wait_s: float = 180.0,
    min_wait_s: float = 0.0,
    renderer: str = "webgl",
    chromium: str = "chromium",
    rerun: str | None = None,
    log: Path | None = None,
    series: Path | None = None,
) -> tuple[list[str], float | None]:
    """Serve ``rrd`` and screenshot the web viewer to ``out`` until ``done(rgb)`` holds.

    Returns the page's console lines and the seconds from loading the page to the first
    screenshot that satisfied ``done`` (None: ``wait_s`` ran out; ``out`` is the last one).
    ``min_wait_s``: look no earlier (to let a long recording stream in to its end).
    ``series``: a folder that keeps every screenshot, named by its time.
    """
    rerun = rerun or str(ROOT / ".venv" / "bin" / "rerun")
    grpc_port, web_port = _free_port(), _free_port()
    if log:
        log.parent.mkdir(parents=True, exist_ok=True)
    srv_log = open(log or os.devnull, "w")  # noqa: SIM115 (closed in finally)
    br_log = open(str(log) + ".chromium" if log else os.devnull, "w")  # noqa: SIM115
    server = browser = None
    fds: list[int] = []
    profile = tempfile.mkdtemp(prefix="check_viewer_")
    try:
        server = subprocess.Popen(
            [rerun, "--serve-web", str(rrd), "--bind", "127.0.0.1", "--port", str(grpc_port),
             "--web-viewer-port", str(web_port)],
            stdin=subprocess.DEVNULL, stdout=srv_log, stderr=subprocess.STDOUT,
            start_new_session=True, env={**os.environ, "RERUN_ANALYTICS": "off"},
        )  # fmt: skip
        if not _wait_port(web_port, 30) or not _wait_port(grpc_port, 30):
            raise RuntimeError("rerun --serve-web did not start listening")
        r_b, w_b = os.pipe()  # the browser reads commands on fd 3
        r_c, w_c = os.pipe()  # and writes answers on fd 4
        fds = [r_b, w_b, r_c, w_c]
        args = [
            chromium, "--headless", "--no-sandbox", "--disable-gpu-sandbox",
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
            "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--mute-audio",
            "--disable-dev-shm-usage", f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}", "--remote-debugging-pipe",
        ]  # fmt: skip
        if renderer == "webgpu":
            args.append("--enable-unsafe-webgpu")
        browser = subprocess.Popen(
            [*args, "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=br_log,
            start_new_session=True,
            pass_fds=(3, 4),  # kept open after preexec_fn has put the pipe ends there
            preexec_fn=lambda: _pipe_fds(r_b, w_c),
        )  # fmt: skip
        os.close(r_b)  # the browser holds these now: its exit closes the pipe
        os.close(w_c)
        fds = [w_b, r_c]
        cdp = Cdp(w_b, r_c)
        page = next(t for t in cdp.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        sid = cdp.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})
        sid = sid["sessionId"]
        for m in ("Page.enable", "Runtime.enable", "Log.enable"):
            cdp.call(m, session=sid)
        metrics = {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False}
        cdp.call("Emulation.setDeviceMetricsOverride", metrics, session=sid)
        proxy = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        url = f"http://127.0.0.1:{web_port}/?url={proxy}"
        if renderer != "auto":
            url += f"&renderer={renderer}"
        cdp.call("Page.navigate", {"url": url}, session=sid)
        t0 = time.monotonic()
        png, seen = b"", None
        while time.monotonic() - t0 < wait_s:
            time.sleep(2.0)
            shot = cdp.call("Page.captureScreenshot", {"format": "png"}, session=sid, timeout=90)
            png = base64.b64decode(shot["data"])
            t = time.monotonic() - t0
            if series is not None:
                series.mkdir(parents=True, exist_ok=True)
                (series / f"t{t:05.1f}.png").write_bytes(png)
            if t >= min_wait_s and done(decode_png(png)):
                seen = round(t, 1)
                break
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        return console_lines(cdp.events), seen
    finally:
        _stop(browser)
        _stop(server)
        for fd in fds:
            os.close(fd)
        srv_log.close()
        br_log.close()
        shutil.rmtree(profile, ignore_errors=True)


def decode_png(png: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])  # RGB


def is_blank(img: np.ndarray) -> bool:
    """One flat colour (or nearly): the page or the viewer has drawn nothing."""
    return float(img.reshape(-1, 3).std(axis=0).max()) < 3.0


IMAGE_VIEW = (0.53, 0.08, 0.97, 0.55)  # x0, y0, x1, y1 as fractions of the window
PLOTS = (0.53, 0.62, 0.97, 0.75)  # the "inliers" plot below it: no image there


def image_view_stats(img: np.ndarray, box: tuple[float, ...] = IMAGE_VIEW) -> dict:
    """Pixel statistics of the left-image view (right column, top 3/5 of the layout).

    The view's background is the commonest colour on the edge of ``box`` (the margins
    beside the image). ``coverage``: the fraction of the box more than 24 (of 255, in some
    channel) from it and not of the keypoint / match colours; ``contrast``: the 5-95
    percentile range of those pixels' brightness. Background with the overlays on it:
    coverage near 0; an image still loading (dimmed): coverage about 0.9, contrast under
    40; the image at full strength: coverage about 0.9, contrast 70-140.
    """
    h, w = img.shape[:2]
    x0, y0, x1, y1 = int(box[0] * w), int(box[1] * h), int(box[2] * w), int(box[3] * h)
    reg = img[y0:y1, x0:x1].astype(np.int16)
    edge = np.concatenate([reg[:4].reshape(-1, 3), reg[-4:].reshape(-1, 3),
                           reg[:, :4].reshape(-1, 3), reg[:, -4:].reshape(-1, 3)])  # fmt: skip
    q = edge >> 3
    keys = q[:, 0] * 1024 + q[:, 1] * 32 + q[:, 2]
    vals, counts = np.unique(keys, return_counts=True)
    bg = edge[keys == vals[counts.argmax()]].mean(axis=0)
    a = reg.reshape(-1, 3)
    overlay = np.array(OVERLAY_RGB, np.int16)
    near_overlay = (np.abs(a[:, None, :] - overlay[None]).max(axis=2) < 40).any(axis=1)
    image = (np.abs(a - bg).max(axis=1) > 24) & ~near_overlay
    lum = a[image].mean(axis=1)
    lo, hi = np.percentile(lum, [5, 95]) if len(lum) else (0.0, 0.0)
    return {
        "region": [x0, y0, x1, y1],
        "background_rgb": [round(float(c)) for c in bg],
        "coverage": round(float(image.mean()), 3),
        "contrast": round(float(hi - lo), 1),
    }


def check(img: np.ndarray, min_coverage: float = 0.5, min_contrast: float = 50.0) -> dict:
    """``image_view_stats`` plus ``blank`` and ``ok``: not blank, and the image view covered
    (``min_coverage``) by something of image-like contrast (``min_contrast``)."""
    stats = image_view_stats(img)
    blank = is_blank(img)
    ok = not blank and stats["coverage"] >= min_coverage and stats["contrast"] >= min_contrast
    return {"blank": blank, **stats, "ok": ok}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Open a recording in the Rerun web viewer (headless Chromium), screenshot "
        "it and check that the left-image view shows the image."
    )
    ap.add_argument("rrd", type=Path, help="recording to open (a ride-vo run.rrd)")
    ap.add_argument("-o", "--out", type=Path, help="screenshot (default: web_viewer.png by it)")
    ap.add_argument("--size", default="1600x1000", help="window size WxH (default 1600x1000)")
    ap.add_argument(
        "--wait", type=float, default=180.0, help="most seconds to wait for the image (default 180)"
    )
    ap.add_argument(
        "--min-wait",
        type=float,
        default=0.0,
        help="look no earlier: let a long recording stream in first (default 0)",
    )
    ap.add_argument(
        "--min-coverage",
        type=float,
        default=0.5,
        help="least fraction of the view the image covers (default 0.5)",
    )
    ap.add_argument(
        "--min-contrast",
        type=float,
        default=50.0,
        help="least 5-95%% brightness range of the image (default 50)",
    )
    ap.add_argument(
        "--renderer",
        default="webgl",
        choices=["webgl", "webgpu", "auto"],
        help="the viewer's renderer (default webgl; auto: the viewer picks)",
    )
    ap.add_argument("--chromium", default="chromium", help="browser executable (chromium)")
    ap.add_argument("--rerun", default=None, help="rerun CLI (default .venv/bin/rerun)")
    ap.add_argument("--log", type=Path, help="write the server's output here (+ .chromium)")
    ap.add_argument("--series", type=Path, help="keep every screenshot taken, in this folder")
    ap.add_argument("--console", action="store_true", help="print the page's console lines")
    a = ap.parse_args(argv)
    if not a.rrd.is_file():  # the user's input first, then what the machine lacks
        print(f"check_viewer: no such recording: {a.rrd}", file=sys.stderr)
        return 2
    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        print(f"check_viewer: --size {a.size!r}: expected WxH, e.g. 1600x1000", file=sys.stderr)
        return 2
    if not shutil.which(a.chromium):
        print(f"check_viewer: {a.chromium} not found (apt-get install chromium)", file=sys.stderr)
        return 2
    rerun = a.rerun or str(ROOT / ".venv" / "bin" / "rerun")
    if not shutil.which(rerun):
        print(f"check_viewer: no rerun CLI at {rerun}", file=sys.stderr)
        return 2
    out = a.out or a.rrd.with_name("web_viewer.png")
    lines, seen = screenshot(
        a.rrd, out, lambda img: check(img, a.min_coverage, a.min_contrast)["ok"], (w, h),
        a.wait, a.min_wait, renderer=a.renderer, chromium=a.chromium, rerun=rerun,
        log=a.log, series=a.series,
    )  # fmt: skip
    if a.console:
        print("\n".join(lines))
    res = check(decode_png(out.read_bytes()), a.min_coverage, a.min_contrast)
    print(json.dumps({"screenshot": str(out), "image_seen_after_s": seen, **res}))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
