"""A rerun viewer driven from Python, for the recording figures and the open-time bench: the native viewer
headless (offscreen, no window or X server) through rerun's ViewerClient, drawing with whatever Vulkan adapter
the machine has. Without a GPU that is Mesa's lavapipe (software rendering):

    apt-get install -y mesa-vulkan-drivers     # lavapipe; a docs/bench tool, not a test or CI dependency

`open_viewer()` raises `NoViewer` with the reason when there is no viewer or no adapter to draw with.
"""

from __future__ import annotations

import hashlib
import re
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path


class NoViewer(RuntimeError):
    """No rerun viewer can draw here (no executable, no graphics adapter)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def open_viewer():
    """A headless native viewer (a fresh process, quit on exit) and the name of the adapter it draws with."""
    from rerun.experimental import ViewerClient

    exe = Path(sys.executable).with_name("rerun")
    if not exe.exists():
        raise NoViewer(f"no rerun viewer at {exe}")
    try:
        viewer = ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True,
                                    executable_path=str(exe))
        viewer.get_state()
    except Exception as e:  # the viewer panics without a graphics adapter, and the client cannot connect
        raise NoViewer(f"the headless rerun viewer did not start ({type(e).__name__}: {str(e)[:200]}); "
                       "without a GPU it needs Mesa's lavapipe: apt-get install -y mesa-vulkan-drivers") from None
    try:
        yield viewer
    finally:
        viewer.quit()


def adapter_name(viewer) -> str:
    """The graphics adapter the viewer draws with, from its log (e.g. "llvmpipe (LLVM 15.0.6, 256 bits)")."""
    for entry in viewer.get_logs():
        text = getattr(entry, "message", "") or ""
        found = re.search(r'wgpu adapter.*?name: "([^"]+)"', text)
        if found:
            return found.group(1)
    return "unknown adapter"


def open_and_settle(viewer, paths: list[str], timeout_s: float = 600.0, poll_s: float = 0.25) -> dict:
    """Open recordings (and layouts) and wait until the picture is drawn in full: loading finished and two
    screenshots in a row identical. Returns seconds from the open call: `open` (the call returned),
    `loaded` (nothing left loading) and `settled` (the first screenshot of the picture that then stayed:
    the first frame drawn in full, to within one screenshot's time)."""
    def frame() -> str:
        return hashlib.sha1(screenshot(viewer, max_size=640)).hexdigest()

    t0 = time.perf_counter()
    viewer.open(paths)
    out = {"open": time.perf_counter() - t0}
    previous, seen = None, None
    while time.perf_counter() - t0 < timeout_s:
        state = viewer.get_state()
        shot, at = frame(), time.perf_counter() - t0
        if not state.loading and "loaded" not in out:
            out["loaded"] = at
        if shot == previous and "loaded" in out:
            out["settled"] = seen
            return out
        previous, seen = shot, at
        time.sleep(poll_s)
    raise TimeoutError(f"{paths[0]}: the viewer had not settled after {timeout_s:.0f} s")


def screenshot(viewer, max_size: int | None = None, patience_s: float = 180.0) -> bytes:
    """A PNG of the whole viewer. A software rasterizer on a loaded machine can miss the viewer's 15 s
    deadline for a frame (the first frames upload the data), so a timed-out frame is asked for again."""
    give_up = time.perf_counter() + patience_s
    while True:
        try:
            return viewer.take_screenshot(max_size=max_size)
        except TimeoutError:
            if time.perf_counter() > give_up:
                raise


def view_reports(viewer) -> list[str]:
    """What the views of the current layout failed to draw (the viewer's error badges)."""
    return [f"{v.name}: {r.severity}: {r.summary}" for v in viewer.get_state().views for r in v.reports]
