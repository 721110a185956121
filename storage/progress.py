"""Progress of a long stage: what it has done of how much, shown every few seconds on stderr.

A stage is handed a `Progress` in `io.progress` and calls `update(task, done, total)` as it goes;
it never writes to the terminal itself. `StderrProgress`, the default, redraws one line in place
on a terminal and writes a plain line at most every `interval_s` seconds into a log, each with
an estimate of the time left from the pace so far.
"""

from __future__ import annotations

import sys
import time
from typing import Protocol, TextIO


class Progress(Protocol):
    def update(self, task: str, done: int, total: int) -> None: ...


class NullProgress:
    def update(self, task: str, done: int, total: int) -> None:
        pass


def _duration(seconds: float) -> str:
    seconds = max(0, round(seconds))
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


class StderrProgress:
    """Lines like `dense: 12/49 reference views, 1 min 05 s so far, about 4 min 30 s left`."""

    def __init__(self, stream: TextIO | None = None, interval_s: float = 5.0):
        self.stream = stream
        self.interval_s = interval_s
        self._start: dict[str, float] = {}
        self._last = 0.0

    def update(self, task: str, done: int, total: int) -> None:
        stream = self.stream or sys.stderr
        now = time.monotonic()
        start = self._start.setdefault(task, now)
        tty = stream.isatty()
        finished = done >= total
        if not (finished or (now - self._last) >= (0.5 if tty else self.interval_s)):
            return
        self._last = now
        elapsed = now - start
        line = f"{task}: {done}/{total}, {_duration(elapsed)} so far"
        if 0 < done < total:
            line += f", about {_duration(elapsed / done * (total - done))} left"
        if tty:
            print("\r" + line.ljust(78), end="\n" if finished else "", file=stream, flush=True)
        else:
            print(line, file=stream, flush=True)
        if finished:
            self._start.pop(task, None)
