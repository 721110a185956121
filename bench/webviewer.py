"""The rerun web viewer in headless Chromium, for timing how long a recording takes to open there: rerun
serves the viewer and the recording (`rerun FILE --web-viewer`), Chromium draws it with SwiftShader
(software WebGL) and is driven over the DevTools protocol by the small WebSocket client below (no
dependency). A bench tool, not a test or CI dependency:

    apt-get install -y chromium
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from functools import partial
from pathlib import Path

import numpy as np

from bench.viewer import NoViewer, _free_port


class DevTools:
    """One DevTools-protocol WebSocket to a page target: `call(method, **params)` -> its result."""

    def __init__(self, ws_url: str, timeout_s: float = 300.0):
        host, _, path = ws_url.removeprefix("ws://").partition("/")
        name, _, port = host.partition(":")
        self.sock = socket.create_connection((name, int(port)), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(f"GET /{path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise NoViewer(f"DevTools refused the WebSocket: {head[:80]!r}")
        self.next_id = 0
        self.events: list[dict] = []  # the protocol's events (Network.*, Page.*, Runtime.*), in arrival order

    def _read(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.sock.recv(n - len(out))
            if not chunk:
                raise ConnectionError("DevTools closed the WebSocket")
            out += chunk
        return out

    def _message(self) -> dict:
        payload = b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            n = int.from_bytes(self._read(2 if n == 126 else 8), "big") if n >= 126 else n
            payload += self._read(n)
            if b0 & 0x80:  # the final fragment
                return json.loads(payload)

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        data = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        n = len(data)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big")
                                if n < 65536 else bytes([0x80 | 127]) + n.to_bytes(8, "big"))
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))
        while True:
            message = self._message()
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            if "method" in message:
                self.events.append(message)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])


def _wait_http(url: str, timeout_s: float) -> bytes:
    give_up = time.perf_counter() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                return r.read()
        except OSError:
            if time.perf_counter() > give_up:
                raise
            time.sleep(0.3)


@contextmanager
def viewer_server(recording: str | Path, via: str = "grpc"):
    """The URL of rerun's web viewer on `recording`, served until exit. `via`: "grpc", `rerun FILE
    --web-viewer` streaming the file through its gRPC proxy (what `roadhealth open --web` does); "http", the
    viewer fetching the .rrd as a static file (`?url=http://.../FILE.rrd`) from a plain HTTP server."""
    exe = Path(sys.executable).with_name("rerun")
    if not exe.exists():
        raise NoViewer(f"no rerun viewer at {exe} for the web-viewer timing")
    recording = Path(recording).resolve()
    web, grpc = _free_port(), _free_port()
    with ExitStack() as stack:
        if via == "http":
            data = stack.enter_context(_file_server(recording.parent))
            source = f"{data}/{urllib.parse.quote(recording.name)}"
        else:
            source = f"rerun+http://127.0.0.1:{grpc}/proxy"
        server = subprocess.Popen([str(exe), source if via == "http" else str(recording), "--web-viewer",
                                   "--web-viewer-port", str(web), "--port", str(grpc), "--renderer", "webgl"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stack.callback(_stop, server)
        _wait_http(f"http://127.0.0.1:{web}/", 60)
        yield f"http://127.0.0.1:{web}/?url={urllib.parse.quote(source, safe='')}&renderer=webgl"


@contextmanager
def _file_server(folder: Path):
    """The base URL of a threaded HTTP server of `folder`, with the CORS header the viewer's fetch needs (it is
    served from another port)."""
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    class Handler(SimpleHTTPRequestHandler):
        def end_headers(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")
            super().end_headers()

        def log_message(self, *args) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(Handler, directory=str(folder)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        thread.join()


@contextmanager
def browser(profile: Path, width: int = 1600, height: int = 900):
    """(DevTools page on about:blank, seconds Chromium took to start, its CPU seconds so far by process type):
    headless Chromium drawing WebGL with SwiftShader, on the profile folder `profile` (its HTTP cache: a
    second browser on it opens warm), stopped on exit."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        raise NoViewer("no chromium (apt-get install -y chromium) for the web-viewer timing")
    debug = _free_port()
    t0 = time.perf_counter()
    proc = subprocess.Popen([chromium, "--headless=new", "--no-sandbox", "--use-gl=angle",
                             "--use-angle=swiftshader-webgl", "--enable-unsafe-swiftshader",
                             "--ignore-gpu-blocklist", f"--window-size={width},{height}",
                             f"--remote-debugging-port={debug}", f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        pages = json.loads(_wait_http(f"http://127.0.0.1:{debug}/json/list", 60))
        page = DevTools(next(p for p in pages if p.get("type") == "page")["webSocketDebuggerUrl"])
        yield page, time.perf_counter() - t0, partial(_cpu_seconds, proc.pid)
    finally:
        _stop(proc)


def _cpu_seconds(pid: int) -> dict[str, float]:
    """User + system CPU seconds of a Chromium's processes so far, by --type (renderer: the page and the
    viewer's wasm; gpu-process: SwiftShader's drawing; browser: the rest)."""
    import psutil

    out: dict[str, float] = defaultdict(float)
    root = psutil.Process(pid)
    for p in [root, *root.children(recursive=True)]:
        try:
            kind = next((a.split("=", 1)[1] for a in p.cmdline() if a.startswith("--type=")), "browser")
            t = p.cpu_times()
            out[kind] += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return dict(out)


def _stop(proc: subprocess.Popen) -> None:
    """Stop a process we started and its children (`rerun` is a launcher of the viewer binary, Chromium a
    tree of processes)."""
    import psutil

    try:
        children = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        children = []
    for p in [*children, proc]:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(children, timeout=30)
    proc.wait(timeout=30)


def _grey(png: bytes):
    import io

    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("L").reduce(4), dtype=np.int16)


def open_in_web_viewer(url: str, profile: Path, timeout_s: float = 180.0, poll_s: float = 0.5,
                       quiet_s: float = 5.0, close: float = 0.02) -> tuple[dict, bytes]:
    """Open the viewer page `url` in a fresh headless Chromium on `profile` and time it, in seconds from the
    navigation: `settled` (the first screenshot of the picture that then stayed unchanged for `quiet_s`: the
    default view drawn in full; while data arrive the viewer redraws, its time bar grows and its latency
    counter ticks, and a loaded machine can stall the stream for a screenshot or two), `drawn` (the first
    screenshot within `close` (share of pixels) of that picture: its content on screen; the light welcome and
    error screens no longer pass for it), and where the time before went (`phases`, from the DevTools events);
    and that picture."""
    with browser(profile) as (page, started, cpu):
        for domain in ("Network", "Page", "Runtime"):
            page.call(f"{domain}.enable")
        page.call("Page.addScriptToEvaluateOnNewDocument", source=FRAME_CLOCK)
        t0 = time.time()
        page.call("Page.navigate", url=url)
        shots, since = [], 0.0
        while time.time() - t0 < timeout_s:
            try:
                png, at = page.screenshot(), time.time() - t0
            except TimeoutError:
                break
            except RuntimeError:  # between the blank page and the viewer's: no page to capture yet
                time.sleep(poll_s)
                continue
            if not shots or png != shots[-1][1]:
                shots.append((at, png, cpu()))
                since = at
            elif at - since >= quiet_s:
                final = _grey(png)
                drawn, _, used = next(s for s in shots if (abs(_grey(s[1]) - final) > 24).mean() < close)
                frames = page.call("Runtime.evaluate", expression="JSON.stringify(window.__frames)",
                                   returnByValue=True)["result"].get("value")
                return {"browser_start": started, "drawn": drawn, "settled": since,
                        **frame_stats(json.loads(frames or "[]"), drawn),
                        **{f"cpu_{k}": used[k] - shots[0][2].get(k, 0.0) for k in sorted(used)},
                        **phases(page.events, t0)}, png
            time.sleep(poll_s)
        raise TimeoutError(f"{url}: the web viewer had not settled after {timeout_s:.0f} s ({len(shots)} pictures)")


# the page's animation frames (the viewer draws in one each), as milliseconds since the navigation
FRAME_CLOCK = """window.__frames = [];
const __raf = window.requestAnimationFrame.bind(window);
window.requestAnimationFrame = (f) => __raf((t) => { window.__frames.push(t); f(t); });"""


def frame_stats(frames_ms: list[float], until_s: float) -> dict:
    """How many frames the viewer drew until `until_s` and the median and longest time between two."""
    t = np.asarray([f / 1000 for f in frames_ms if f / 1000 <= until_s])
    gaps = np.diff(t) if len(t) > 1 else np.zeros(1)
    return {"frames": len(t), "frame_median_s": float(np.median(gaps)), "frame_max_s": float(gaps.max())}


def phases(events: list[dict], t0: float) -> dict:
    """Seconds from `t0` (wall clock, the navigation) to each step of opening the viewer, from the DevTools
    events: the page loaded, the viewer's wasm downloaded (and whether from the browser's cache), the wasm
    compiled and started (the page's "Wasm loaded" console message), the recording's first and last bytes
    received; None for a step that did not happen."""
    wall = next((e["params"]["wallTime"] - e["params"]["timestamp"] for e in events
                 if e["method"] == "Network.requestWillBeSent"), None)
    if wall is None:
        return {}
    at = {}  # monotonic browser timestamps -> seconds from t0
    urls = {e["params"]["requestId"]: e["params"]["request"]["url"] for e in events
            if e["method"] == "Network.requestWillBeSent"}
    cached = {}
    data: list[float] = []
    for e in events:
        m, p = e["method"], e["params"]
        rel = (p["timestamp"] + wall - t0) if "timestamp" in p and m != "Runtime.consoleAPICalled" else None
        url = urls.get(p.get("requestId"), "")
        if m == "Page.loadEventFired":
            at.setdefault("page_loaded", rel)
        elif m == "Network.responseReceived" and url.endswith(".wasm"):
            cached["wasm_from_cache"] = bool(p["response"].get("fromDiskCache"))
        elif m == "Network.loadingFinished" and url.endswith(".wasm"):
            at["wasm_downloaded"] = rel
        elif m == "Runtime.consoleAPICalled" and any("Wasm loaded" in str(a.get("value", "")) for a in p["args"]):
            at["wasm_started"] = p["timestamp"] / 1000 - t0
        elif m == "Network.dataReceived" and (url.endswith(".rrd") or "/proxy" in url or "rerun." in url):
            data.append(rel)
    if data:
        at |= {"data_first": data[0], "data_last": data[-1]}
    return {**at, **cached}


def cold_and_warm(recording: str | Path, via: str = "grpc", timeout_s: float = 180.0) -> list[tuple[str, dict, bytes]]:
    """Open `recording` twice, each in a fresh Chromium on one new profile and one viewer server (so one origin):
    "cold" (an empty HTTP cache) and "warm" (what the first left in it); [(which, timing with the load
    average at its start, the settled picture)]."""
    import tempfile

    profile = Path(tempfile.mkdtemp(prefix="bench-chromium-"))
    out = []
    try:
        with viewer_server(recording, via) as url:
            for which in ("cold", "warm"):
                load = os.getloadavg()[0]
                timing, png = open_in_web_viewer(url, profile, timeout_s=timeout_s)
                out.append((which, {**timing, "load": load}, png))
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    return out


def empty_recording(path: Path) -> Path:
    """A recording with nothing logged: what opening the viewer itself costs."""
    import rerun as rr

    stream = rr.RecordingStream("roadhealth")
    stream.save(str(path))
    stream.flush()
    stream.disconnect()
    return path
