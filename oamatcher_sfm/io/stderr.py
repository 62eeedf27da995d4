"""What native code writes on file descriptor 2, captured for one call.

C libraries (libjpeg in OpenCV, faiss in COLMAP) report through fd 2, past
Python's `sys.stderr`; a scoped redirect lets a caller read, keep or drop it.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def with_stderr(fn: Callable[[], T]) -> tuple[T, str]:
    """`(fn(), what it wrote to file descriptor 2)`; fd 2 is restored after."""
    sys.stderr.flush()  # Python's buffered lines are not the call's
    with tempfile.TemporaryFile() as sink:
        saved = os.dup(2)
        try:
            os.dup2(sink.fileno(), 2)
            value = fn()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        sink.seek(0)
        return value, sink.read().decode("utf-8", "replace")


def kept_lines(text: str, drop: tuple[str, ...]) -> str:
    """`text` less the lines that start with one of `drop`, the others unchanged."""
    lines = text.splitlines(keepends=True)
    return "".join(line for line in lines if not line.startswith(drop))


def without_stderr_lines(fn: Callable[[], T], drop: tuple[str, ...]) -> T:
    """`fn()`, with the lines it writes to fd 2 that start with one of `drop`
    left out; every other line is written back to fd 2 unchanged."""
    value, text = with_stderr(fn)
    kept = kept_lines(text, drop)
    if kept:
        os.write(2, kept.encode())
    return value
