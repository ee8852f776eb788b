#!/usr/bin/env python3
"""Open ``razor-view REC.tlog --serve`` in headless Chromium and check that the viewer draws.

    python scripts/view_in_browser.py [REC.tlog] [--out runs/view_in_browser.png] [--timeout 120]
                                      [--chromium PATH] [--chromium-arg ARG ...] [-v]

It starts razor-view on the recording (default ``recordings/thesis_20s.tlog``), waits until the
web viewer answers, and opens its address in headless Chromium (Debian's ``chromium``) with WebGL2
on SwiftShader, Chromium's CPU renderer (no GPU, no display), driven over the DevTools protocol
(a small websocket client below: the standard library only). Once the viewer has drawn and
settled, a click at the start of the time bar plays the recording from its beginning, and two
screenshots a few seconds apart are checked: the board's box in the 3D view, a series across
most of each time-series plot (roll, pitch, heading, gyro, accelerometer, magnetometer, bias,
NIS), and the 3D view changed between them (the board moves). The last screenshot goes to
``--out``, the browser's console to ``--out`` with ``.console.txt`` instead of ``.png``.

One summary line; exit 0 when the viewer drew while playing, 1 when it did not (the console's
warnings and errors follow on stderr), 2 when it could not be tried (no chromium, the ports in
use, razor-view did not start).

razor-view serves on fixed ports (9090 the viewer, 9876 the data: rerun's defaults), so one such
run at a time on a machine.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import sysconfig
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field

import numpy as np

from host.view.sink import GRPC_PORT, WEB_PORT, listening  # the ports razor-view --serve uses

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_RECORDING = os.path.join(ROOT, "recordings", "thesis_20s.tlog")
DEFAULT_OUT = os.path.join(ROOT, "runs", "view_in_browser.png")
WIDTH, HEIGHT = 1600, 1000
# WebGL2 on SwiftShader through ANGLE: rerun's wgpu renderer then finds a (CPU) GL adapter. Recent
# Chromium gives WebGL no software fallback unless asked (--enable-unsafe-swiftshader).
SWIFTSHADER = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist")
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", *SWIFTSHADER, "--enable-webgl", "--no-first-run",
                  "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                  "--disable-dev-shm-usage", "--mute-audio", "--hide-scrollbars", f"--window-size={WIDTH},{HEIGHT}")

# the series colours host/view/scene.py draws with (x, y, z; the estimate; the truth)
SERIES_RGB = ((230, 60, 60), (60, 190, 60), (60, 110, 230), (240, 120, 20), (120, 120, 255))


# --- a minimal DevTools-protocol client (a websocket over the standard library) -----------------

class DevTools:
    """Just enough of RFC 6455 for Chromium's DevTools endpoint: text frames, client masking,
    fragmentation, ping/pong. Events are kept in ``events`` as they come."""

    def __init__(self, ws_url: str, timeout: float = 90.0):
        m = re.match(r"ws://([^/:]+):(\d+)(/.*)", ws_url)
        host, port, path = m.group(1), int(m.group(2)), m.group(3)
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the websocket: {head.decode(errors='replace')}")
        self._id = 0
        self.events: list[dict] = []

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise ConnectionError("DevTools closed the connection")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        body = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
        self.sock.sendall(head + mask + body)

    def _message(self) -> dict:
        data = b""
        while True:
            b0, b1 = self._read(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
            if opcode == 0x9:
                self._send_frame(0xA, payload)
                continue
            if opcode == 0x8:
                raise ConnectionError("DevTools closed the websocket")
            if opcode in (0x1, 0x2, 0x0):
                data += payload
                if b0 & 0x80:
                    return json.loads(data)

    def call(self, method: str, **params) -> dict:
        self._id += 1
        mine = self._id
        self._send_frame(0x1, json.dumps({"id": mine, "method": method, "params": params}).encode())
        while True:
            msg = self._message()
            if msg.get("id") == mine:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)

    def pump(self, seconds: float) -> None:
        """Collect events for a while (a cheap call that returns at once keeps the loop simple)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.call("Runtime.evaluate", expression="1")
            time.sleep(0.2)

    def close(self) -> None:
        try:
            self._send_frame(0x8, b"")
        except OSError:
            pass
        self.sock.close()


def console_lines(events: list[dict]) -> list[str]:
    """The page's console and the browser's log entries, one line each (as Chromium prints them)."""
    out = []
    for ev in events:
        p = ev.get("params", {})
        if ev["method"] == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            out.append(f"console.{p.get('type')}: {text.strip()}")
        elif ev["method"] == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            out.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
        elif ev["method"] == "Log.entryAdded":
            e = p.get("entry", {})
            out.append(f"log.{e.get('level')} ({e.get('source')}): {e.get('text')} {e.get('url', '')}".rstrip())
    return out


# --- what the screenshot must show ------------------------------------------------------------

@dataclass
class Region:
    name: str
    box: tuple  # x0, y0, x1, y1 as fractions of the viewer's content area


def regions() -> list[Region]:
    """Where host/view/scene.py's blueprint puts each view: four columns, 3:2:2:2; the 3D view over
    the text log (3:1) in the first; the three angle plots; the three sensor plots; bias, NIS and
    the two link plots (rerun's own colours, not checked). Boxes leave the view titles out."""
    cols = np.cumsum([0, 3, 2, 2, 2]) / 9.0
    out = [Region("board", (0.0, 0.04, cols[1] - 0.01, 0.72))]
    for c, column in ((1, ("roll", "pitch", "heading")), (2, ("gyro", "accelerometer", "magnetometer"))):
        for r, name in enumerate(column):
            out.append(Region(name, (cols[c] + 0.01, (r + 0.12) / 3, cols[c + 1] - 0.01, (r + 0.92) / 3)))
    for r, name in enumerate(("gyro bias", "NIS")):
        out.append(Region(name, (cols[3] + 0.01, (r + 0.15) / 4, 0.99, (r + 0.9) / 4)))
    return out


MIN_BOARD_PIXELS = 3000  # the box is tens of thousands of pixels at 1600 x 1000
MIN_COVERAGE = 0.5  # a drawn series crosses most of its plot; a legend's dots cover a few columns


def content_area(img: np.ndarray) -> tuple:
    """Below rerun's top bar (about 3.6 % of the height) and above its time bar (about 3.5 %)."""
    h, w = img.shape[:2]
    return 0, int(0.036 * h), w, h - int(0.035 * h)


def _crop(img: np.ndarray, box: tuple) -> np.ndarray:
    x0, y0, x1, y1 = content_area(img)
    w, h = x1 - x0, y1 - y0
    a, b, c, d = box
    return img[y0 + int(b * h):y0 + int(d * h), x0 + int(a * w):x0 + int(c * w)]


def board_mask(img: np.ndarray) -> np.ndarray:
    """The board's box: orange (240, 120, 20) lit and seen through the translucent truth ghost,
    so anything clearly warm (red well above green and blue)."""
    px = img[..., :3].astype(np.int32)
    return (px[..., 0] - px[..., 2] > 40) & (px[..., 0] - px[..., 1] > 30)


def series_mask(img: np.ndarray, tol: float = 0.06) -> np.ndarray:
    """Pixels of one of the series colours (near in chromaticity, and saturated: not the grey
    grid, axes or text). Anti-aliased line pixels blend with either theme's background, so the
    chromaticity test is loose and the saturation one strict."""
    px = img[..., :3].astype(np.float64)
    chroma = px / (px.sum(axis=-1, keepdims=True) + 1e-9)
    sat = px.max(axis=-1) - px.min(axis=-1)
    near = np.zeros(img.shape[:2], bool)
    for rgb in SERIES_RGB:
        t = np.asarray(rgb, np.float64)
        near |= np.sqrt(((chroma - t / t.sum()) ** 2).sum(axis=-1)) < tol
    return near & (sat > 60)


def check(img: np.ndarray, previous: np.ndarray | None = None) -> dict:
    """board: its pixels in the 3D view; each plot: the share of its columns a series crosses;
    with a previous frame, how many pixels of the 3D view changed. ok when all are drawn."""
    regs = regions()
    board = int(board_mask(_crop(img, regs[0].box)).sum())
    plots = {r.name: round(float(series_mask(_crop(img, r.box)).any(axis=0).mean()), 2) for r in regs[1:]}
    res = {"board_px": board, "plots": plots,
           "ok": board >= MIN_BOARD_PIXELS and all(v >= MIN_COVERAGE for v in plots.values())}
    if previous is not None and previous.shape == img.shape:
        a, b = _crop(img, regs[0].box), _crop(previous, regs[0].box)
        res["moved_px"] = int((np.abs(a.astype(np.int32) - b.astype(np.int32)).max(axis=-1) > 30).sum())
    return res


def time_bar(img: np.ndarray) -> tuple[int, int] | None:
    """Where the time bar's scrubber starts: the longest dark run in the bottom strip."""
    h = img.shape[0]
    light = np.median(img) > 128  # rerun follows the browser's theme; headless Chromium's is light
    best = None
    for y in range(h - int(0.035 * h), h):
        px = img[y, :, :3]
        dark = px.max(axis=-1) < 90 if light else px.min(axis=-1) > 90
        runs = np.flatnonzero(np.diff(np.concatenate(([0], dark.astype(np.int8), [0]))))
        if runs.size:
            lengths = runs[1::2] - runs[::2]
            i = int(np.argmax(lengths))
            if lengths[i] > img.shape[1] // 3 and (best is None or lengths[i] > best[2]):
                best = (int(runs[2 * i]), y, int(lengths[i]))
    return (best[0] + 6, best[1]) if best else None


def read_png(data: bytes) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


# --- the run ----------------------------------------------------------------------------------

@dataclass
class Outcome:
    code: int  # 0 drawn, 1 not drawn, 2 could not try
    line: str
    screenshot: str | None = None
    console: list = field(default_factory=list)
    seconds: float = 0.0
    checks: dict = field(default_factory=dict)


def find_chromium(name: str | None = None) -> str | None:
    for candidate in ([name] if name else ["chromium", "chromium-browser", "google-chrome"]):
        path = shutil.which(candidate)
        if path:
            return path
    return None


def _razor_view() -> list:
    exe = os.path.join(sysconfig.get_path("scripts"), "razor-view")  # this environment's
    if os.access(exe, os.X_OK):
        return [exe]
    exe = shutil.which("razor-view")
    return [exe] if exe else [sys.executable, "-c", "import sys; from host.cli.view import main; sys.exit(main())"]


def _wait_serving(proc, err_path: str, timeout: float) -> str:
    """razor-view's stderr says where the viewer is, then that it serves; then the page answers."""
    end = time.monotonic() + timeout
    url = None
    while time.monotonic() < end:
        with open(err_path, errors="replace") as f:
            text = f.read()
        m = re.search(r"web viewer at (\S+)", text)
        url = m.group(1) if m else None
        if url and "serving" in text:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{WEB_PORT}/", timeout=2) as r:
                    if r.status == 200:
                        return url
            except OSError:
                pass
        if proc.poll() is not None:
            raise RuntimeError(f"razor-view exited ({proc.returncode}): {text.strip()}")
        time.sleep(0.2)
    raise RuntimeError(f"razor-view did not serve within {timeout:.0f} s")


def _devtools_port(profile: str, proc, timeout: float) -> int:
    path = os.path.join(profile, "DevToolsActivePort")
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if os.path.exists(path):
            with open(path) as f:
                lines = f.read().split()
            if lines:
                return int(lines[0])
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited ({proc.returncode}) before DevTools was up")
        time.sleep(0.1)
    raise RuntimeError("chromium's DevTools did not come up")


def _page_ws(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
        targets = json.load(r)
    return next(t["webSocketDebuggerUrl"] for t in targets if t.get("type") == "page")


def _click(dt: DevTools, x: int, y: int) -> None:
    """A click egui sees: it handles input once a frame, and a frame takes a while on SwiftShader,
    so the pointer arrives first and the button stays down across frames."""
    dt.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
    dt.pump(0.6)
    dt.call("Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", buttons=1, clickCount=1)
    dt.pump(0.6)
    dt.call("Input.dispatchMouseEvent", type="mouseReleased", x=x, y=y, button="left", buttons=0, clickCount=1)


NOISE = re.compile(r"dbus|D-Bus|:INFO:CONSOLE")  # the console lines come over DevTools already
MESSAGE = re.compile(r"^\[\d+:\d+:\d{4}/")  # how Chromium starts each message on stderr


def _browser_log(console: list[str], chromium_err: str) -> list[str]:
    """The page's console (DevTools; rerun's DEBUG messages cut to their first line, those of the
    shader translator left out: shader sources and overload lists), then Chromium's own log (the
    GPU process says there when WebGL cannot start), without the D-Bus noise of a machine without
    a session bus."""
    naga = sum(" DEBUG naga::" in line[:40] for line in console)
    out = [line.split("\n", 1)[0][:300] + (" [...]" if "\n" in line else "") if " DEBUG " in line[:40]
           else line for line in console if " DEBUG naga::" not in line[:40]]
    out.append(f"({naga} DEBUG messages of naga, the shader translator, left out)")
    out.append("--- chromium --enable-logging=stderr --v=0, without the console and D-Bus ---")
    if os.path.exists(chromium_err):
        with open(chromium_err, errors="replace") as f:
            messages: list[list[str]] = []
            for ln in f:
                if MESSAGE.match(ln) or not messages:
                    messages.append([])
                messages[-1].append(ln.rstrip())
        out += ["\n".join(m) for m in messages if not NOISE.search(m[0])]
    return out


def run(recording: str = DEFAULT_RECORDING, out: str = DEFAULT_OUT, timeout: float = 120.0,
        chromium: str | None = None, log=lambda s: None, flags: tuple = CHROMIUM_FLAGS) -> Outcome:
    """razor-view REC --serve, the page in headless Chromium until drawn and settled, a click at
    the start of the time bar (the viewer follows the stream's end; from the start it plays),
    then two frames a few seconds apart: both drawn, and the board moved between them."""
    started = time.monotonic()
    browser = find_chromium(chromium)
    if browser is None:
        return Outcome(2, "chromium is not installed (Debian: apt-get install chromium)")
    busy = [p for p in (WEB_PORT, GRPC_PORT) if listening("127.0.0.1", p)]
    if busy:
        return Outcome(2, f"port {' and '.join(map(str, busy))} in use (another razor-view --serve?); "
                          "razor-view serves on rerun's fixed ports")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    console_path = os.path.splitext(out)[0] + ".console.txt"
    work = tempfile.mkdtemp(prefix="view_in_browser-")
    view_err, chromium_err = os.path.join(work, "razor-view.stderr"), os.path.join(work, "chromium.stderr")
    view = chrome = dt = None
    console: list[str] = []
    timings = {}

    def elapsed() -> float:
        return round(time.monotonic() - started, 1)

    try:
        with open(view_err, "w") as err:
            view = subprocess.Popen(_razor_view() + [recording, "--serve"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                    stderr=err, start_new_session=True)
        try:
            url = _wait_serving(view, view_err, 60)
        except RuntimeError as exc:
            return Outcome(2, str(exc))
        timings["served"] = elapsed()
        log(f"{elapsed():5.1f} s: razor-view serves {url}")
        profile = os.path.join(work, "profile")
        with open(chromium_err, "w") as err:
            chrome = subprocess.Popen([browser, *flags, "--enable-logging=stderr", "--v=0",
                                       f"--user-data-dir={profile}", "--remote-debugging-port=0", "about:blank"],
                                      stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        dt = DevTools(_page_ws(_devtools_port(profile, chrome, 30)))
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        dt.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)
        dt.call("Page.navigate", url=url)
        log(f"{elapsed():5.1f} s: chromium opened it")
        deadline = started + timeout

        def frame(wait: float, previous=None):
            dt.pump(wait)
            data = base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])
            img = read_png(data)
            res = check(img, previous)
            log(f"{elapsed():5.1f} s: {res}")
            return data, img, res

        # 1. drawn, and settled (the first frames still fit the camera and the plots' ranges)
        data = img = res = last = None
        while time.monotonic() < deadline:
            data, img, res = frame(2.0)
            failed = [ln for ln in console_lines(dt.events) if ln.startswith("console.error: Failed to start")]
            if failed:  # rerun's web viewer says so, and shows it on the page
                raise RuntimeError(f"rerun's web viewer did not start: {failed[0][len('console.error: '):]}")
            if res["ok"] and last is not None and last["ok"] \
                    and abs(res["board_px"] - last["board_px"]) <= 0.1 * last["board_px"]:
                break
            if res["ok"] and "drawn" not in timings:
                timings["drawn"] = elapsed()
            last = res
        else:
            raise TimeoutError(f"not drawn within {timeout:.0f} s" if not (res and res["ok"])
                               else f"drawn but not settled within {timeout:.0f} s")
        timings["settled"] = elapsed()
        # 2. play from the start: a click at the beginning of the time bar (again if the board
        # stays still: a click can land in a frame that misses it)
        moved = False
        for attempt in range(3):
            _click(dt, *(time_bar(img) or (275, HEIGHT - 16)))
            timings.setdefault("played", elapsed())
            _, before, _ = frame(2.0)
            data, img, res = frame(3.0, before)
            if res["ok"] and res["moved_px"] > 500:
                moved = True
                break
            if time.monotonic() > deadline:
                break
        timings["clicks"] = attempt + 1
        with open(out, "wb") as f:
            f.write(data)
        timings["done"] = elapsed()
        console = console_lines(dt.events)
        board, plots = res["board_px"], res["plots"]
        drawn = [k for k, v in plots.items() if v >= MIN_COVERAGE]
        summary = (f"board {board} px, {len(drawn)}/{len(plots)} plots drawn "
                   f"(series across {min(plots.values()):.0%}-{max(plots.values()):.0%} of each)")
        if res["ok"] and moved:
            return Outcome(0, f"drawn while playing: {summary}, the board moved ({res['moved_px']} px "
                              f"of the 3D view changed in 3 s)", out, console, elapsed(), {**res, **timings})
        why = "the board did not move while playing" if res["ok"] else \
            f"not drawn while playing ({', '.join(k for k in plots if k not in drawn) or 'the board'})"
        return Outcome(1, f"{why}: {summary}", out, console, elapsed(), {**res, **timings})
    except (TimeoutError, RuntimeError, OSError, ConnectionError, StopIteration) as exc:
        if dt is not None:
            console = console_lines(dt.events)
            try:
                with open(out, "wb") as f:
                    f.write(base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"]))
            except (OSError, RuntimeError, ConnectionError):
                pass
        return Outcome(1, f"{exc}", out if os.path.exists(out) else None, console, elapsed(), timings)
    finally:
        if dt is not None:
            dt.close()
        # razor-view gets its Ctrl-C first (ignored when this runs as a background job: then TERM)
        for proc, sigs in ((chrome, (signal.SIGTERM, signal.SIGKILL)),
                           (view, (signal.SIGINT, signal.SIGTERM, signal.SIGKILL))):
            for sig in sigs:
                if proc is None or proc.poll() is not None:
                    break
                os.killpg(proc.pid, sig)
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    pass
        if chrome is not None:
            with open(console_path, "w") as f:
                f.write("\n".join(_browser_log(console, chromium_err)) + "\n")
        shutil.rmtree(work, ignore_errors=True)


def errors_and_warnings(console: list[str]) -> list[str]:
    """The console lines worth reading: not rerun's DEBUG chatter (shader sources and the like)."""
    keep = []
    for line in console:
        first = line.split("\n", 1)[0]
        if " DEBUG " in first or first.startswith("console.debug"):
            continue
        keep.append(first[:240])
    return keep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", nargs="?", default=DEFAULT_RECORDING, metavar="REC.tlog")
    ap.add_argument("--out", default=DEFAULT_OUT, metavar="PNG", help="the screenshot (default runs/view_in_browser.png)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds for the whole run (default 120)")
    ap.add_argument("--chromium", help="the browser (default: chromium on PATH)")
    ap.add_argument("--chromium-arg", action="append", default=[], metavar="ARG",
                    help="one more argument for chromium (repeat it); --no-swiftshader leaves out "
                         "the SwiftShader flags (to see what the viewer says without WebGL)")
    ap.add_argument("-v", "--verbose", action="store_true", help="say what each screenshot showed")
    args = ap.parse_args(argv)
    flags = [f for f in CHROMIUM_FLAGS if not ("--no-swiftshader" in args.chromium_arg and f in SWIFTSHADER)]
    flags += [a for a in args.chromium_arg if a != "--no-swiftshader"]
    o = run(args.recording, args.out, args.timeout, args.chromium,
            log=(lambda s: print(s, file=sys.stderr)) if args.verbose else (lambda s: None), flags=tuple(flags))
    where = f"; screenshot {os.path.relpath(o.screenshot)}" if o.screenshot else ""
    print(f"view_in_browser: {'OK' if o.code == 0 else 'FAIL' if o.code == 1 else 'SKIP'}: {o.line}"
          f"{where}; {o.seconds:.0f} s")
    if o.code == 1:
        lines = errors_and_warnings(o.console)
        print("browser console, without DEBUG (all of it: " + os.path.splitext(args.out)[0] + ".console.txt):\n  "
              + "\n  ".join(lines[-20:] or ["(nothing)"]), file=sys.stderr)
    return o.code


if __name__ == "__main__":
    sys.exit(main())
