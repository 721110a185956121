"""Turning expected failures into one line on stderr and a non-zero exit, never a trace."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass


class StageError(RuntimeError):
    """A stage could not do its job; the message is one line for the user."""


class StoreError(StageError):
    """The store or its catalog could not be read or written now (busy, full, read-only)."""


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal (SIGTERM, SIGHUP): unwound like Ctrl-C, so every flow and
    stage run it had open ends 'killed' and its temp folders go, instead of dying with them 'running'."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"terminated by {signal.Signals(signum).name}")


def stop_in(exc: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or stop signal an error was raised from, if any: native code (a pybind11 module that
    was importing, a C callback) turns the KeyboardInterrupt it caught into an error of its own."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


@contextlib.contextmanager
def stops_kept() -> Iterator[None]:
    """Inside, an error raised from a Ctrl-C or stop signal is raised as that interrupt again, so the run
    ends 'killed' with the shell's 130/143 instead of 'failed' with a trace."""
    try:
        yield
    except Exception as exc:
        stop = stop_in(exc)
        if stop is None:
            raise
        raise stop from None


@contextlib.contextmanager
def stop_signals_unwind(signums=(signal.SIGTERM, signal.SIGHUP)) -> Iterator[None]:
    """While inside, the first of these signals raises Terminated in the main thread (a second one
    ends the process at once, as the default would); the previous handlers come back after."""
    def handler(signum, frame):
        signal.signal(signum, signal.SIG_DFL)
        raise Terminated(signum)

    if threading.current_thread() is not threading.main_thread():  # only the main thread takes handlers
        yield
        return
    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def one_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


@dataclass
class ExitStatus:
    code: int = 0


@contextlib.contextmanager
def user_errors() -> Iterator[ExitStatus]:
    """Catch the errors a user can cause (bad files, bad params) and print them as one line."""
    status = ExitStatus()
    try:
        with stops_kept():
            yield status
    except (StageError, ValueError, OSError, LookupError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        status.code = 1
    except KeyboardInterrupt as exc:  # Ctrl-C, or Terminated: the shell's 128 + signal number
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"error: {one_line(exc) if isinstance(exc, Terminated) else 'interrupted'}", file=sys.stderr)
        status.code = 128 + signum
