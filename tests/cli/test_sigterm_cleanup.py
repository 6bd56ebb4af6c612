"""A command that starts processes and is sent SIGTERM runs its cleanup and takes its
daemonic workers with it (``ugvedge_cli.common.exit_cleanly_on_sigterm``, `bench edge`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

SCRIPT = """
import multiprocessing as mp, time, typer
from ugvedge_cli.common import exit_cleanly_on_sigterm
app = typer.Typer()
@app.command()
def main(ctx: typer.Context, handle: bool = True):
    if handle:
        exit_cleanly_on_sigterm(ctx)
    p = mp.get_context("spawn").Process(target=time.sleep, args=(60,), daemon=True)
    p.start()
    print(p.pid, flush=True)
    try:
        time.sleep(60)
    finally:
        print("cleanup ran", flush=True)
if __name__ == "__main__":
    app()
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"


def _run(tmp_path: Path, *args: str) -> tuple[int, str, int]:
    script, out = tmp_path / "cmd.py", tmp_path / "out.txt"
    script.write_text(SCRIPT)
    # stdout to a file: the worker inherits it, so a pipe would stay open until it exits
    with out.open("w") as f:
        proc = subprocess.Popen([sys.executable, str(script), *args], stdout=f, cwd=os.getcwd())
    deadline = time.monotonic() + 60
    while not out.read_text().strip() and time.monotonic() < deadline:
        time.sleep(0.05)
    child = int(out.read_text().split()[0])
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(30)
    return rc, out.read_text(), child


def test_sigterm_runs_cleanup_and_ends_the_workers(tmp_path: Path) -> None:
    rc, out, child = _run(tmp_path)
    assert rc == 128 + signal.SIGTERM and "cleanup ran" in out
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(child)


def test_without_it_the_worker_outlives_a_sigterm(tmp_path: Path) -> None:
    # the behaviour the handler exists for: the default action skips cleanup, orphans workers
    rc, out, child = _run(tmp_path, "--no-handle")
    try:
        assert rc == -signal.SIGTERM and "cleanup ran" not in out
        time.sleep(0.5)
        assert _alive(child)
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)
