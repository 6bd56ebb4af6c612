"""`ugvedge edge` and `ugvedge bench edge` from the command line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from ugvedge_cli.main import app


def test_edge_without_models_fails_clearly(tmp_path) -> None:
    r = CliRunner().invoke(
        app,
        [
            "edge",
            "--models-dir",
            str(tmp_path),
            "--db",
            str(tmp_path / "x.db"),
            "--port",
            "0",
            "--admin-port",
            "0",
        ],
    )
    assert r.exit_code == 2 and "codec_lsa_front" in r.output and "not registered" in r.output


def test_edge_bad_strategy_fails_clearly(tmp_path) -> None:
    r = CliRunner().invoke(app, ["edge", "--strategy", "fixed:999", "--models-dir", str(tmp_path)])
    assert r.exit_code == 2 and "fixed:K needs 1 <= K <= 127" in r.output


def _serve_once(tmp_path, models_dir) -> str:
    """Start `ugvedge edge` (the stack launcher), check /healthz, SIGTERM it; its output."""
    import httpx

    from ugvedge.config import Settings
    from ugvedge_cli.stack import Launcher

    with Launcher(Settings(), tmp_path / "logs") as launcher:
        argv = ["--models-dir", str(models_dir), "--db", str(tmp_path / "e.db")]
        child, info = launcher.start_edge("edge", argv, free_ports=True, timeout_s=60)
        h = httpx.get(f"http://127.0.0.1:{info['admin_port']}/healthz").json()
        assert h["status"] == "ok"
        code = launcher.stop(child, grace_s=30)
    out = child.log_path.read_text()
    assert code == 0, out
    assert "edge stopped" in out
    return out


def test_edge_serves_and_stops_on_sigterm_token_printed_once(tmp_path, models_dir) -> None:
    import os
    import stat

    from edge_service.admin_token import token_path

    first = _serve_once(tmp_path, models_dir)
    path = token_path(tmp_path / "e.db")
    token = path.read_text().strip()
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert f"admin token (new, printed once): {token}" in first
    assert first.count(token) == 1  # printed, never logged
    second = _serve_once(tmp_path, models_dir)  # same DB: the stored token, not shown again
    assert token not in second and path.read_text().strip() == token


@pytest.mark.slow
def test_bench_edge_small_run(tmp_path) -> None:
    out = tmp_path / "bench.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ugvedge_cli.main",
            "bench",
            "edge",
            "--pairs",
            "3",
            "--duration",
            "3",
            "--warmup",
            "1",
            "--clients",
            "1",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    for key in (
        "pairs",
        "rate_hz",
        "frames_sent",
        "frames_answered",
        "frames_lost",
        "slot_latency_ms_p50",
        "slot_latency_ms_p99",
        "throughput_fps",
    ):
        assert key in res
    assert res["pairs"] == 3 and res["frames_sent"] == 3 * 2 * 30
    assert res["frames_lost"] == 0 and res["frames_answered"] == res["frames_sent"]
    assert res["slots_measured"] > 0
    assert res["batch_size_mean"] >= 1 and res["inference_ms_per_batch_mean"] > 0
    # the shipped, trained artifacts when models/ has them, labelled stand-ins otherwise
    from ugvedge.config import Settings
    from ugvedge_cli.bench.edge import _have_real_models

    s = Settings()
    assert res["policies_trained"] is _have_real_models(s.paths.models_dir, s)
