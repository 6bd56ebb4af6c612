"""gRPC's experiments are set before grpc loads, in every process that imports our packages."""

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


def test_set_before_grpc_loads_by_any_top_level_package() -> None:
    for pkg in ("edge_service", "uplink_proxy", "ugv_client", "ugvedge_cli"):
        code = (
            f"import {pkg}, os, sys; from ugvedge.grpc_runtime import grpc_runtime_applied; "
            "print(os.environ['GRPC_EXPERIMENTS'], grpc_runtime_applied())"
        )
        assert _child(code) == f"{GRPC_EXPERIMENTS} True", pkg


def test_on_by_default_off_when_turned_off() -> None:
    code = "import edge_service, os; print(repr(os.environ.get('GRPC_EXPERIMENTS')))"
    assert _child(code) == repr(GRPC_EXPERIMENTS)
    assert _child(code, on=False) == "None"


def test_a_users_setting_wins_and_late_import_is_reported() -> None:
    code = "import ugvedge, os; print(repr(os.environ['GRPC_EXPERIMENTS']))"
    assert _child(code, {"GRPC_EXPERIMENTS": ""}) == "''"
    late = (
        "import grpc, ugvedge; from ugvedge.grpc_runtime import grpc_runtime_applied; "
        "print(grpc_runtime_applied())"
    )
    assert _child(late) == "False"
