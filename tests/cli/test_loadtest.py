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


@pytest.mark.slow
@pytest.mark.skipif(not TRACE.exists(), reason="tests/data/latent_traces_small.npz not recorded")
def test_soak_sim_pair_plus_replay_pairs_through_the_proxy(tmp_path: Path) -> None:
    """The soak, short: one real sim pair (world + two UGV processes) beside replay pairs, all
    through the proxy: no frame lost in either group, p99 and the edge's RSS reported. The
    60-s figure in docs/RELIABILITY.md comes from the same command with --duration 60."""
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [UGVEDGE, *_sets(tmp_path), "--set", "sim.lidar_preset=tiny", "loadtest", "--pairs", "4",
         "--sim-pairs", "1", "--rate", "10", "--duration", "12", "--warmup", "2", "--trace",
         str(TRACE), "--clients", "1", "--json", str(out)],
        capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["through_proxy"] and res["sim_pairs"] == 1 and res["pairs"] == 4
    assert res["frames_sent"] > 0 and res["frames_lost"] == 0, res
    assert res["sim"]["frames_answered"] > 0 and res["sim"]["frames_lost"] == 0, res["sim"]
    assert res["frames_lost_total"] == 0
    assert res["rtt_ms_p99"] is not None and res["sim"]["rtt_ms_p99"] is not None
    rss = res["edge_rss_mb"]
    assert rss["start"] > 0 and rss["end"] > 0 and rss["max"] >= rss["end"]
