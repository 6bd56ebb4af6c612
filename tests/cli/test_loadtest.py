"""`ugvedge loadtest` (replay through the proxy, small) and `ugvedge health` on real processes."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

UGVEDGE = str(Path(sys.executable).with_name("ugvedge"))
TRACE = Path(__file__).resolve().parents[1] / "data" / "latent_traces_small.npz"


def _ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    out = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return out


def _sets(tmp_path: Path) -> list[str]:
    edge, proxy, admin, metrics, world = _ports(5)
    sets = {
        "service.edge_port": edge, "service.proxy_port": proxy, "service.admin_port": admin,
        "service.proxy_metrics_port": metrics, "service.world_port": world,
        "paths.runs_dir": str(tmp_path / "runs"), "paths.models_dir": str(tmp_path / "none"),
    }  # fmt: skip
    return [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]


def test_health_reports_a_service_that_is_not_there(tmp_path: Path) -> None:
    r = subprocess.run([UGVEDGE, *_sets(tmp_path), "health", "edge", "--timeout", "0.5"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1 and "unhealthy" in r.stderr
    r = subprocess.run([UGVEDGE, "health", "nonsense"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "unknown service" in r.stderr


def test_replay_needs_a_trace(tmp_path: Path) -> None:
    r = subprocess.run([UGVEDGE, *_sets(tmp_path), "loadtest", "--pairs", "1", "--duration", "2",
                        "--warmup", "0"], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "--record-trace" in r.stderr


@pytest.mark.slow
@pytest.mark.skipif(not TRACE.exists(), reason="tests/data/latent_traces_small.npz not recorded")
def test_replay_loadtest_through_the_proxy(tmp_path: Path) -> None:
    out = tmp_path / "load.json"
    r = subprocess.run(
        [UGVEDGE, *_sets(tmp_path), "loadtest", "--pairs", "3", "--rate", "10", "--duration", "3",
         "--warmup", "1", "--through-proxy", "--trace", str(TRACE), "--clients", "1",
         "--json", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["mode"] == "replay" and res["through_proxy"] and res["pairs"] == 3
    assert res["frames_sent"] == 3 * 2 * 30
    assert res["frames_answered"] + res["frames_lost"] == res["frames_sent"]
    assert res["frames_answered"] >= 0.95 * res["frames_sent"]
    assert 0 < res["rtt_ms_p50"] <= res["rtt_ms_p95"] <= res["rtt_ms_p99"]
    assert res["edge_cpu_percent"] is not None and res["proxy_cpu_percent"] is not None
    assert res["edge_t_up_mean_ms"] > 0  # frames carried the proxy's stamp
    assert res["policies_trained"] is False and "pi3" in res["stand_ins"]
