"""`ugvedge bench edge`: pinning the edge and the load generators to separate cores, the echo floor
in the same invocation, replicas behind the router; CPU lists that cannot be honoured."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ugvedge_cli.bench.edge import (
    PinError,
    affinity,
    format_cpus,
    parse_cpus,
    pinned,
    plan_pinning,
)
from ugvedge_cli.main import app

UGVEDGE = [sys.executable, "-m", "ugvedge_cli.main"]
CPUS = sorted(os.sched_getaffinity(0))
TWO_CORES = len(CPUS) >= 2
# a tiny load: a few pairs, 2 s (the echo floor first, then the edge)
TINY = ["--pairs", "2", "--duration", "2", "--warmup", "0.5", "--clients", "1"]

PIN_KEYS = (
    "pinned", "pin_note", "edge_cpus_requested", "edge_cpus", "edge_cpus_by_process",
    "client_cpus_requested", "client_cpus", "client_cpus_by_process",
)  # fmt: skip
ECHO_KEYS = ("echo_rtt_ms_p50", "echo_rtt_ms_p99", "rtt_vs_echo_p50_ratio", "rtt_vs_echo_p99_ratio")
LOAD_KEYS = (
    "pairs", "frames_sent", "frames_answered", "frames_lost", "client_rtt_ms_p50",
    "client_rtt_ms_p99", "slot_latency_ms_p50", "slot_latency_ms_p99", "edge_cpu_percent",
    "client_cpu_percent", "replicas", "routed", "target_met",
)  # fmt: skip


def test_cpu_lists_parse_and_format() -> None:
    assert parse_cpus("0") == {0}
    assert parse_cpus("0,2") == {0, 2}
    assert parse_cpus("1-3") == {1, 2, 3}
    assert parse_cpus("0-1, 3") == {0, 1, 3}
    for bad in ("", "x", "1-", "3-1", "0;1", "-1"):
        with pytest.raises(PinError):
            parse_cpus(bad)
    assert format_cpus({0, 1, 2, 5, 7, 8}) == "0-2,5,7-8"
    assert format_cpus([3]) == "3"


def test_pinning_plan_defaults() -> None:
    two = plan_pinning({0, 1})
    assert two.edges == ({0},) and two.clients == {1} and two.router is None and two.enabled
    four = plan_pinning({0, 1, 2, 3}, replicas=2, routed=True)
    assert four.edges == ({0}, {1}) and four.clients == {2, 3} and four.router == {2, 3}
    shared = plan_pinning({0, 1}, replicas=2, routed=True)  # more replicas than spare cores
    assert shared.edges == ({0}, {0}) and shared.clients == {1}
    each = plan_pinning({0, 1, 2}, edge_cpus=["0", "1"], client_cpus="2", replicas=2, routed=True)
    assert each.edges == ({0}, {1}) and each.clients == {2}
    one = plan_pinning({0})  # one core, nothing asked for: unpinned, and said so
    assert not one.enabled and "one CPU" in (one.note or "")
    assert not plan_pinning({0, 1}, no_pin=True).enabled
    ext = plan_pinning({0, 1}, external_edge=True)
    assert not ext.enabled and "--target" in (ext.note or "")
    assert plan_pinning({0, 1}, external_edge=True, client_cpus="1").clients == {1}


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"edge_cpus": ["7"]}, "CPU 7 does not exist here"),
        ({"client_cpus": "0-9"}, "CPU 2-9 does not exist here"),
        ({"edge_cpus": ["0"], "client_cpus": "0-1"}, "share CPU 0"),
        ({"edge_cpus": ["0-1"]}, "no CPU left for the load generators"),
        ({"edge_cpus": ["0"], "no_pin": True}, "exclude each other"),
        ({"router_cpus": "1"}, "needs --replicas 2 or more"),
        ({"edge_cpus": ["0", "0", "0"], "replicas": 2, "routed": True}, "given 3 times"),
        ({"edge_cpus": ["0"], "external_edge": True}, "with --target pin that edge yourself"),
    ],
)
def test_pinning_plan_refusals(kw: dict, message: str) -> None:
    with pytest.raises(PinError, match=message):
        plan_pinning({0, 1}, **kw)


def test_one_core_refuses_explicit_cpus() -> None:
    with pytest.raises(PinError, match="one CPU only"):
        plan_pinning({0}, edge_cpus=["0"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--edge-cpus", "999"], "CPU 999 does not exist here"),
        (["--edge-cpus", "zero"], "is not a CPU list"),
        (["--client-cpus", "1-0"], "runs backwards"),
    ],
)
def test_a_bad_cpu_list_exits_2_with_a_clear_message(args: list[str], message: str) -> None:
    r = CliRunner().invoke(app, ["bench", "edge", "--pairs", "1", *args])
    assert r.exit_code == 2, r.output
    assert message in r.output


def test_a_one_core_machine_refuses_pinning(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    r = CliRunner().invoke(app, ["bench", "edge", "--pairs", "1", "--edge-cpus", "0"])
    assert r.exit_code == 2 and "one CPU only" in r.output


@pytest.mark.skipif(not TWO_CORES, reason="pinning needs 2 or more CPUs")
def test_a_child_started_pinned_runs_there_and_the_caller_is_restored() -> None:
    before = os.sched_getaffinity(0)
    with pinned(frozenset({CPUS[-1]})):
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert os.sched_getaffinity(0) == before
        time.sleep(0.2)
        assert affinity(child.pid) == [CPUS[-1]]
    finally:
        child.kill()
        child.wait()
    assert affinity(child.pid) is None  # gone


def _bench(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "bench.json"
    r = subprocess.run(
        [*UGVEDGE, "--log-level", "WARNING", "bench", "edge", *TINY, *args, "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


@pytest.mark.slow
def test_bench_edge_pinned_with_the_echo_floor(tmp_path: Path) -> None:
    pin = ["--edge-cpus", str(CPUS[0]), "--client-cpus", str(CPUS[1])] if TWO_CORES else []
    res = _bench(tmp_path, *pin)
    for key in (*LOAD_KEYS, *PIN_KEYS, *ECHO_KEYS, "echo"):
        assert key in res, key
    assert res["frames_sent"] == 2 * 2 * 20 and res["frames_lost"] == 0
    assert res["replicas"] == 1 and res["routed"] is False
    echo = res["echo"]
    assert echo["frames_sent"] == res["frames_sent"] and echo["frames_lost"] == 0
    assert res["echo_rtt_ms_p99"] == echo["rtt_ms_p99"] > 0
    assert res["rtt_vs_echo_p99_ratio"] == round(
        res["client_rtt_ms_p99"] / res["echo_rtt_ms_p99"], 2
    )
    if not TWO_CORES:
        assert res["pinned"] is False and res["pin_note"]
        return
    # the affinity read back from the processes is the one asked for
    assert res["pinned"] is True
    assert res["edge_cpus"] == res["edge_cpus_requested"] == [CPUS[0]]
    assert res["client_cpus"] == res["client_cpus_requested"] == [CPUS[1]]
    assert res["edge_cpus_by_process"] == {"edge": [CPUS[0]]}
    assert res["client_cpus_by_process"] and all(
        v == [CPUS[1]] for v in res["client_cpus_by_process"].values()
    )
    assert echo["server_cpus"] == [CPUS[0]] and echo["client_cpus"] == [CPUS[1]]


@pytest.mark.slow
def test_bench_edge_two_replicas_through_the_router(tmp_path: Path) -> None:
    res = _bench(tmp_path, "--pairs", "4", "--replicas", "2")
    assert res["routed"] is True and res["replicas"] == 2
    assert res["frames_sent"] == 4 * 2 * 20 and res["frames_lost"] == 0
    per = res["per_replica"]
    assert [p["name"] for p in per] == ["edge-0", "edge-1"]
    assert sum(p["pairs_placed"] for p in per) == 4
    assert [p["pairs_seen"] for p in per] == [p["pairs_placed"] for p in per]
    assert sum(p["slots_measured"] for p in per) == res["slots_measured"] > 0
    assert res["router_evicted_calls"] == 0 and res["echo"]["servers"] == 2
    if TWO_CORES:
        assert res["pinned"] is True
        assert all(p["cpus"] == p["cpus_requested"] for p in per)
        assert res["client_cpus"] == res["client_cpus_requested"]
        assert res["router_cpus"] == res["router_cpus_requested"] == res["client_cpus"]
