"""A small process supervisor (the base of ``ugvedge_cli.stack.Launcher``): children in their own
process groups, logs to files, clean shutdown (SIGTERM to each group in reverse start order,
SIGKILL after a grace), so Ctrl-C leaves no orphans and no ports held."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen
    log_path: Path
    stopped: bool = False  # ended by ``stop``/``kill``: its exit is no failure

    @property
    def exited(self) -> bool:
        return self.proc.poll() is not None

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class Supervisor:
    """``start(name, argv)`` children; ``stop_all()`` ends them all (also on errors)."""

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.log_dir = log_dir
        self.env = env
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, argv: list[str]) -> Child:
        path = self.log_dir / f"{name}.log"
        with path.open("wb") as out:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # own process group: a Ctrl-C reaches us, not them
                env=self.env,
            )
        child = Child(name, argv, proc, path)
        self.children.append(child)
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def get(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(name)

    def failed(self, allowed_exit: set[str] | None = None) -> list[Child]:
        """Children that exited, except those stopped here and those in ``allowed_exit`` that
        exited with 0."""
        allowed = allowed_exit or set()
        return [
            c
            for c in self.children
            if c.exited and not c.stopped and not (c.name in allowed and c.proc.returncode == 0)
        ]

    def stop(self, child: Child, grace_s: float) -> int | None:
        child.stopped = True
        if child.exited:
            return child.proc.returncode
        _signal_group(child.proc.pid, signal.SIGTERM)
        try:
            return child.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s; killing it", child.name, grace_s)
            _signal_group(child.proc.pid, signal.SIGKILL)
            return child.proc.wait(5.0)

    def start_with_ready_file(
        self,
        name: str,
        argv_for: Callable[[Path], list[str]],
        timeout_s: float,
        error: type[Exception] = RuntimeError,
    ) -> tuple[Child, dict[str, Any]]:
        """Start child ``name`` with ``argv_for(ready_file)`` (the ready file in ``log_dir``)
        and wait until the child writes it; the child and the file's JSON. If the child exits
        or is not ready in ``timeout_s``, it is stopped and ``error`` raised with its last log
        lines."""
        ready = self.log_dir / f"{name}.ready.json"
        ready.unlink(missing_ok=True)
        child = self.start(name, argv_for(ready))
        self.wait_ready(child, ready.exists, timeout_s, error)
        return child, dict(json.loads(ready.read_text()))

    def wait_ready(
        self,
        child: Child,
        probe: Callable[[], T | None | bool],
        timeout_s: float,
        error: type[Exception] = RuntimeError,
        what: str = "get ready",
    ) -> T:
        """Poll ``probe`` until it returns something truthy and return that. If the child
        exits or ``timeout_s`` passes first, the child is stopped and ``error`` raised with
        its last log lines."""
        deadline = time.monotonic() + timeout_s
        while not (got := probe()):
            if child.exited or time.monotonic() > deadline:
                self.stop(child, grace_s=5.0)
                raise error(
                    f"{child.name} did not {what} (exit {child.proc.returncode}); last log "
                    f"lines ({child.log_path}):\n{child.log_tail()}"
                )
            time.sleep(0.05)
        return got  # type: ignore[return-value]

    def kill(self, child: Child) -> int | None:
        """SIGKILL the child's process group (a crash, for fault tests)."""
        child.stopped = True
        _signal_group(child.proc.pid, signal.SIGKILL)
        return child.proc.wait(10)

    def stop_all(self, grace_s: float = 10.0) -> None:
        """SIGTERM every child's group (newest first, so UGVs stop before what they use)."""
        for child in reversed(self.children):
            if not child.exited:
                _signal_group(child.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in reversed(self.children):
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s; killing it", child.name, grace_s)
                _signal_group(child.proc.pid, signal.SIGKILL)
                child.proc.wait(5.0)
            # the group may hold helpers of the child (none expected): end them too
            _signal_group(child.proc.pid, signal.SIGKILL)


def _signal_group(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)
