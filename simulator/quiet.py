"""Silence C-level output: pybullet prints warnings to stdout and its build banner to stderr
from C, bypassing Python's sys.stdout/sys.stderr, so only a file-descriptor redirect hides them.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator


def _flush_c_stdio() -> None:
    """Flush C stdio buffers, so text written while redirected does not leak out later."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_stdout(*, stderr: bool = False) -> Iterator[None]:
    """Redirect fd 1 (and fd 2 with ``stderr=True``) to /dev/null for the duration."""
    streams = [sys.stdout] + ([sys.stderr] if stderr else [])
    fds: list[int] = []
    for stream in streams:
        try:
            fds.append(stream.fileno())
        except (AttributeError, ValueError, OSError):  # e.g. pytest capture without a real fd
            continue
    if not fds:
        yield
        return
    for stream in streams:
        stream.flush()
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        for stream in streams:
            stream.flush()
        _flush_c_stdio()
        for fd, keep in zip(fds, saved, strict=True):
            os.dup2(keep, fd)
            os.close(keep)
        os.close(devnull)


silenced_stdout = quiet_stdout  # alias


def import_pybullet_quietly() -> None:
    """Import pybullet with its build banner (printed to stderr on import) hidden."""
    if "pybullet" not in sys.modules:
        with quiet_stdout(stderr=True):
            import pybullet  # noqa: F401
