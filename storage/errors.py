"""Turning expected failures into one line on stderr and a non-zero exit, never a trace."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from dataclasses import dataclass


class StageError(RuntimeError):
    """A stage could not do its job; the message is one line for the user."""


class StoreError(StageError):
    """The store or its catalog could not be read or written now (busy, full, read-only)."""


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
        yield status
    except (StageError, ValueError, OSError, LookupError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        status.code = 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        status.code = 130
