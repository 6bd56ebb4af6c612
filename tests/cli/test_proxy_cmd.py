"""`ugvedge proxy` as a real process and `ugvedge bench proxy`'s JSON."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from typer.testing import CliRunner

from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from ugvedge_cli.main import app

ROOT = Path(__file__).resolve().parents[2]


def test_bad_flags_exit_2_with_a_message() -> None:
    runner = CliRunner()
    for args, needle in [
        (["proxy", "--port", "70000"], "--port"),
        (["proxy", "--edge-port", "0"], "--edge-port"),
        (["proxy", "--edge-target", "a:1", "--edge-target", "no-port"], "not host:port"),
        (["proxy", "--edge-targets-file", "/nonexistent/replicas"], "cannot read"),
        (["proxy", "--channel-mode", "nope"], "invalid configuration"),
        (["proxy", "--loss-prob", "1.5"], "invalid configuration"),
        (["bench", "proxy", "--k-values", "0,200"], "--k-values"),
    ]:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, r.output
        assert needle in r.output


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_proxy_process_serves_health_metrics_and_stops_on_sigterm() -> None:
    dead_edge = _free_port()  # nothing listens there
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ugvedge_cli.main",
            "proxy",
            "--port",
            "0",
            "--metrics-port",
            "0",
            "--edge-port",
            str(dead_edge),
        ],  # fmt: skip
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        m = None
        deadline = time.monotonic() + 60
        while m is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            m = re.search(r"serving on (\S+:\d+) -> edge \S+, metrics on :(\d+)", line)
        assert m, "proxy did not report its address"
        target, metrics_port = m.group(1), int(m.group(2))
        with grpc.insecure_channel(target) as ch:
            r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=5)
            assert r.status == health_pb2.HealthCheckResponse.SERVING
            try:
                edge_pb2_grpc.EdgeOffloadStub(ch).Join(edge_pb2.JoinRequest(pair_id="p"), timeout=5)
                raise AssertionError("Join through a proxy with no edge must fail")
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.UNAVAILABLE
        url = f"http://127.0.0.1:{metrics_port}/metrics"
        body = urllib.request.urlopen(url, timeout=5).read().decode()
        assert "ugvedge_proxy_hold_seconds" in body
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_bench_proxy_json(tmp_path: Path) -> None:
    out = tmp_path / "proxy.json"
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "proxy",
            "--pairs",
            "1",
            "--slots",
            "40",
            "--k-values",
            "1,127",
            "--json",
            str(out),
        ],  # fmt: skip
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d.keys() >= {"frames", "delay_err_ms_p50", "delay_err_ms_p99", "rel_abs_err_p99",
                        "target_met", "proxy_own_err_ms", "by_gain_db"}  # fmt: skip
    assert d["frames"] == 80 and d["streams"] == 2
    assert d["k_range"] == [1, 127]
    assert d["proxy_own_err_ms"]["min"] >= 0.0  # a hold never ends early
    assert d["delay_err_ms_p50"] <= d["delay_err_ms_p99"]
    assert sum(v["frames"] for v in d["by_gain_db"].values()) == 80
    assert set(d["gains_db"]) <= {-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0}
