"""gRPC's experiments are set by the process entry points before grpc loads, and importing the
packages sets nothing."""

from __future__ import annotations

import os
import subprocess
import sys

from ugvedge.grpc_runtime import GRPC_EXPERIMENTS


def _child(code: str, env_extra: dict[str, str] | None = None, on: bool = True) -> str:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("GRPC_EXPERIMENTS", "UGVEDGE_GRPC_POLLER_IO")
    }
    if not on:
        env["UGVEDGE_GRPC_POLLER_IO"] = "0"
    env.update(env_extra or {})
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_importing_a_package_sets_nothing() -> None:
    for pkg in ("ugvedge", "edge_service", "uplink_proxy", "ugv_client", "simulator", "training"):
        code = f"import {pkg}, os; print(repr(os.environ.get('GRPC_EXPERIMENTS')))"
        assert _child(code) == "None", pkg


def test_the_command_line_entry_point_sets_it_before_grpc_loads() -> None:
    code = (
        "import ugvedge_cli.main, os; from ugvedge.grpc_runtime import grpc_runtime_applied; "
        "print(os.environ['GRPC_EXPERIMENTS'], grpc_runtime_applied())"
    )
    assert _child(code) == f"{GRPC_EXPERIMENTS} True"
    off = "import ugvedge_cli.main, os; print(repr(os.environ.get('GRPC_EXPERIMENTS')))"
    assert _child(off, on=False) == "None"


def test_a_users_setting_wins_and_late_configuration_is_reported() -> None:
    code = (
        "from ugvedge.grpc_runtime import configure_grpc_runtime as c; import os; "
        "print(c(), repr(os.environ['GRPC_EXPERIMENTS']))"
    )
    assert _child(code, {"GRPC_EXPERIMENTS": ""}) == "True ''"
    late = (
        "import grpc; from ugvedge.grpc_runtime import configure_grpc_runtime as c, "
        "grpc_runtime_applied; print(c(), grpc_runtime_applied())"
    )
    assert _child(late) == "False False"
