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
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path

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
def web_viewer(recording: str | Path, width: int = 1600, height: int = 900):
    """(DevTools page, the time Chromium was started): rerun serving `recording` to its web viewer, and a
    headless Chromium started on the viewer's URL once it is served; both stopped on exit."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    exe = Path(sys.executable).with_name("rerun")
    if not chromium or not exe.exists():
        raise NoViewer("no chromium (apt-get install -y chromium) or no rerun viewer for the web-viewer timing")
    web, grpc, debug = _free_port(), _free_port(), _free_port()
    profile = tempfile.mkdtemp(prefix="bench-chromium-")
    server = subprocess.Popen([str(exe), str(recording), "--web-viewer", "--web-viewer-port", str(web),
                               "--port", str(grpc), "--renderer", "webgl"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
    browser = None
    try:
        _wait_http(f"http://127.0.0.1:{web}/", 60)
        t0 = time.perf_counter()
        browser = subprocess.Popen([chromium, "--headless=new", "--no-sandbox", "--use-gl=angle",
                                    "--use-angle=swiftshader-webgl", "--enable-unsafe-swiftshader",
                                    "--ignore-gpu-blocklist", f"--window-size={width},{height}",
                                    f"--remote-debugging-port={debug}", f"--user-data-dir={profile}", url],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        pages = json.loads(_wait_http(f"http://127.0.0.1:{debug}/json/list", 60))
        yield DevTools(next(p for p in pages if p.get("type") == "page")["webSocketDebuggerUrl"]), t0
    finally:
        for proc in (browser, server):
            if proc is not None:
                _stop(proc)
        shutil.rmtree(profile, ignore_errors=True)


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


def open_in_web_viewer(recording: str | Path, timeout_s: float = 180.0, poll_s: float = 0.5, quiet_s: float = 5.0,
                       close: float = 0.02) -> tuple[dict, bytes]:
    """Seconds from starting Chromium on the viewer's URL until `settled` (the first screenshot of the picture
    that then stayed unchanged for `quiet_s`: the default view drawn in full; while data arrive the viewer
    redraws, its time bar grows and its latency counter ticks, and a loaded machine can stall the stream for a
    screenshot or two) and `drawn` (the first screenshot within `close` (share of pixels) of that picture: its
    content on screen; the light welcome and error screens no longer pass for it); and that picture."""
    with web_viewer(recording) as (page, t0):
        shots, since = [], 0.0
        while time.perf_counter() - t0 < timeout_s:
            try:
                png, at = page.screenshot(), time.perf_counter() - t0
            except TimeoutError:
                break
            if not shots or png != shots[-1][1]:
                shots.append((at, png))
                since = at
            elif at - since >= quiet_s:
                final = _grey(png)
                drawn = next(t for t, p in shots if (abs(_grey(p) - final) > 24).mean() < close)
                return {"drawn": drawn, "settled": since}, png
            time.sleep(poll_s)
        raise TimeoutError(f"{recording}: the web viewer had not settled after {timeout_s:.0f} s "
                           f"({len(shots)} pictures)")
