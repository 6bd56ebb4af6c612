"""The edge's and the proxy's /metrics pass ``promtool check metrics`` (Prometheus' own linter:
base units, counter suffixes, help texts), scraped from live servers after real traffic, so every
family exports samples, not only its HELP line.

promtool comes with Debian's ``prometheus`` package (``.ci/run`` installs it); where it is not
installed the test is skipped and says so.
"""

from __future__ import annotations

import queue
import shutil
import subprocess
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from ugvedge.config import load_settings
from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.server import RunningProxy, start_proxy_server

PROMTOOL = shutil.which("promtool")
GOAL = (4.0, 0.3, -0.2)


def _promtool(text: str) -> subprocess.CompletedProcess[str]:
    assert PROMTOOL is not None
    return subprocess.run(
        [PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True, timeout=60
    )


def _drive_a_pair_through(edge: Any, proxy_port: int, slots: int) -> None:
    """Join both UGVs of a pair via the proxy, run ``slots`` slots and report the episode."""
    with grpc.insecure_channel(f"127.0.0.1:{proxy_port}") as ch:
        stub = edge_pb2_grpc.EdgeOffloadStub(ch)
        outboxes: dict[str, queue.Queue[Any]] = {}
        replies: dict[str, Any] = {}
        token = ""
        for role in ("front", "rear"):
            join = stub.Join(
                edge_pb2.JoinRequest(pair_id="prom", role=role_to_proto(role)), timeout=10
            )
            token = join.session_token if role == "front" else token
            codec = edge.service.codecs[role]
            binding = StreamBinding(
                join.session_token, "prom", role, codec.codec_id, codec.version, "float32"
            )
            outboxes[role] = queue.Queue()
            replies[role] = stub.Control(
                iter(outboxes[role].get, None), metadata=binding.metadata(), timeout=30
            )
        try:
            for slot in range(slots):
                for role, box in outboxes.items():
                    z = np.random.default_rng([slot, len(role)]).normal(size=8).astype("f4")
                    goal = GOAL if role == "front" else None
                    box.put(build_uplink_frame(role=role, slot=slot, latent_z=z, dtype="float32",
                                               goal=goal, episode_seed=1))  # fmt: skip
                for role in outboxes:
                    assert next(replies[role]).slot == slot
        finally:
            for box in outboxes.values():
                box.put(None)
        stub.ReportEpisode(
            edge_pb2.EpisodeReport(session_token=token, pair_id="prom", seed=1,
                                   outcome="success", reason="success", slots=slots,
                                   sim_time_s=0.1 * slots),
            timeout=10,
        )  # fmt: skip


@pytest.mark.skipif(
    PROMTOOL is None,
    reason="promtool is not installed (Debian: apt-get install prometheus; .ci/run does)",
)
def test_edge_and_proxy_metrics_pass_promtool(start_edge) -> None:
    edge = start_edge(default_strategy="fixed:8")
    s = load_settings(overrides={"channel": {"mode": "levels"}})
    proxy: RunningProxy = edge.call(
        start_proxy_server(
            s, host="127.0.0.1", port=0, upstream_target=edge.grpc_target, metrics_port=0
        )
    )
    try:
        _drive_a_pair_through(edge, proxy.port, slots=3)
        texts = {
            "edge": httpx.get(f"{edge.admin_url}/metrics", timeout=10).text,
            "proxy": httpx.get(f"http://127.0.0.1:{proxy.metrics_port}/metrics", timeout=10).text,
        }
    finally:
        edge.call(proxy.stop(0))
    assert 'ugvedge_edge_frames_received_total{role="front"} 3.0' in texts["edge"]
    assert "ugvedge_proxy_forwarded_bytes_total{role=" in texts["proxy"]
    assert proxy.metrics.value("ugvedge_proxy_forwarded_bytes_total", {"role": "rear"}) > 0
    for name, text in texts.items():
        run = _promtool(text)
        assert run.returncode == 0 and not run.stdout.strip(), (name, run.stdout, run.stderr)


@pytest.mark.skipif(PROMTOOL is None, reason="promtool is not installed")
def test_promtool_refuses_a_bits_counter() -> None:
    """The linter is live here: the proxy's old bits counter is what it reports."""
    run = _promtool(
        "# HELP ugvedge_proxy_bits_total Serialized bits\n"
        "# TYPE ugvedge_proxy_bits_total counter\n"
        'ugvedge_proxy_bits_total{role="rear"} 8.0\n'
    )
    assert run.returncode != 0 and 'use base unit "bytes"' in run.stdout + run.stderr
