"""The stack launcher (ugvedge_cli/stack.py): the `ugvedge` global options it gives children,
what counts as a failed child, and its errors."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from ugvedge.config import Settings
from ugvedge_cli.stack import Launcher, StackError, global_options


def test_global_options_pass_config_overrides_then_extras() -> None:
    out = global_options(
        {"sim": {"lidar_preset": "tiny"}, "edge": {"slot_deadline_s": 2}},
        {"sim": {"max_slots": 40}, "paths": {"db_path": "/tmp/x.db"}},
        log_level="WARNING",
        config_file="c.toml",
    )
    assert out[:4] == ["--log-level", "WARNING", "--config", "c.toml"]
    sets = [out[i + 1] for i, a in enumerate(out) if a == "--set"]
    assert sets == [
        "sim.lidar_preset=tiny",
        "sim.max_slots=40",
        "edge.slot_deadline_s=2",
        "paths.db_path=/tmp/x.db",
    ]


def _python_launcher(tmp_path: Path) -> Launcher:
    return Launcher(Settings(), tmp_path / "logs", prog=[sys.executable, "-c"])


def test_an_exited_child_fails_a_stopped_one_does_not(tmp_path: Path) -> None:
    with _python_launcher(tmp_path) as launcher:
        ok = launcher.start_service("ok", ["import sys; sys.exit(0)"])
        bad = launcher.start_service("bad", ["print('boom'); raise SystemExit(3)"])
        slow = launcher.start_service("slow", ["import time; time.sleep(30)"])
        ok.proc.wait(30)
        bad.proc.wait(30)
        with pytest.raises(StackError, match="bad exited with code 3") as err:
            launcher.check_children(allowed_exit={"ok"})
        assert "boom" in str(err.value)
        launcher.kill(slow)
        assert launcher.failed(allowed_exit={"ok"}) == [bad]  # killed on purpose: no failure


def test_an_edge_that_never_gets_ready_is_reported(tmp_path: Path) -> None:
    launcher = _python_launcher(tmp_path)
    launcher.prog = [sys.executable, "-c", "import sys; print('no models'); sys.exit(2)"]
    with launcher, pytest.raises(StackError, match="did not get ready") as err:
        launcher.start_edge("edge", free_ports=True, timeout_s=30)
    assert "no models" in str(err.value)
