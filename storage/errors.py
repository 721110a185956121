"""Turning expected failures into one line on stderr and a non-zero exit, never a trace."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from dataclasses import dataclass

from storage.stage import StageError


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
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"error: {message}", file=sys.stderr)
        status.code = 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        status.code = 130
