"""`ugvedge world` as a real process: serves, refuses a busy shm key, stops on SIGTERM."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from simulator.client import WorldClient

ROOT = Path(__file__).resolve().parents[2]
UGVEDGE = [sys.executable, "-m", "ugvedge_cli.main"]


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*UGVEDGE, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_bad_flags_exit_2_with_a_message() -> None:
    from typer.testing import CliRunner

    from ugvedge_cli.main import app

    runner = CliRunner()
    for args, needle in [
        (["world", "--shm-key", "-5"], "--shm-key"),
        (["world", "--lidar-preset", "nope", "--no-shm"], "unknown LiDAR preset"),
        (["world", "--port", "70000", "--no-shm"], "--port"),
    ]:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, r.output
        assert needle in r.output


@pytest.mark.slow
def test_world_process_serves_and_stops_cleanly() -> None:
    key = 50_000 + os.getpid() % 10_000
    proc = subprocess.Popen(
        [
            *UGVEDGE,
            "world",
            "--port",
            "0",
            "--shm-key",
            str(key),
            "--lidar-preset",
            "tiny",
            "--seed",
            "200001",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        target = None
        deadline = time.monotonic() + 60
        assert proc.stderr is not None
        while target is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            m = re.search(r"serving on (\S+:\d+)", line)
            target = m.group(1) if m else None
        assert target, "world did not report its address"

        busy = _run("world", "--port", "0", "--shm-key", str(key))
        assert busy.returncode == 2 and "already uses key" in busy.stderr

        async def scenario() -> None:
            from simulator.shm_lidar import SharedMemoryLidar
            from ugvedge.config import SimSettings

            async with WorldClient(target) as c:
                await c.wait_ready(10)
                st = await c.status()
                assert (st.episode, st.seed, st.slot, st.shm_key) == (1, 200001, 0, key)
                scan = await c.scan("rear", 0)
                with SharedMemoryLidar(key, "rear", SimSettings(lidar_preset="tiny")) as lidar:
                    np.testing.assert_array_equal(lidar.scan(), scan.points)
                await c.drive("front", 0, 0.5, 0.0)
                assert (await c.drive("rear", 0, 0.5, 0.0)).slot == 1

        asyncio.run(scenario())
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
