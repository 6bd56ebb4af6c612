"""Pair slots over real loopback gRPC: complete slots, many pairs, the deadline path, duplicates,
episode restarts, health/reflection and graceful shutdown."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from ugvedge.observation import front_speed_mps


def _payload(f):
    return np.frombuffer(f.payload, dtype="<f4")


def test_full_slot_one_pair(start_edge, connect, expected) -> None:
    edge = start_edge(default_strategy="drl")
    pair = connect(edge, "pair-a")
    front, rear = pair["front"], pair["rear"]
    jr = front.join_reply
    codec = edge.service.codecs["front"]
    assert (jr.codec_id, jr.codec_version, jr.latent_dim) == ("lsa", codec.version, 128)
    assert jr.initial_k == edge.settings.codec.k_initial and jr.strategy == "drl"
    assert len(front.token) == 32 and front.token != rear.token

    ff = front.send(0, k=12, gain_db=10.0, t_up_s=0.004)
    rf = rear.send(0, k=30, gain_db=-20.0, t_up_s=0.09)
    df, dr = front.stream.recv(), rear.stream.recv()
    assert df.slot == dr.slot == 0 and not df.stop and not dr.stop
    exp_f, exp_r, exp_k = expected(edge, _payload(ff), 12, _payload(rf), 30, gains=(10.0, -20.0))
    assert (df.command.linear_mps, df.command.angular_radps) == pytest.approx(exp_f, abs=1e-6)
    assert (dr.command.linear_mps, dr.command.angular_radps) == pytest.approx(exp_r, abs=1e-6)
    assert (df.next_k, dr.next_k) == exp_k
    assert df.t_up_s == pytest.approx(0.004) and dr.t_up_s == pytest.approx(0.09)
    sim = edge.settings.sim
    assert df.command.linear_mps == pytest.approx(front_speed_mps(0, sim))  # soft start
    assert 0.0 < front_speed_mps(0, sim) < sim.v_front_mps
    assert abs(df.command.angular_radps) <= sim.w_max_radps
    assert 0.0 <= dr.command.linear_mps <= sim.v_max_mps


def test_many_pairs(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:9")
    pairs = {f"p{i:02d}": connect(edge, f"p{i:02d}") for i in range(12)}
    for slot in range(3):
        for pair in pairs.values():
            pair["front"].send(slot, k=4 + slot)
            pair["rear"].send(slot, k=5 + slot)
        for pair in pairs.values():
            for u in pair.values():
                dl = u.stream.recv()
                assert dl.slot == slot and dl.next_k == 9
    views = httpx.get(f"{edge.admin_url}/v1/pairs").json()["pairs"]
    assert sorted(v["pair_id"] for v in views) == sorted(pairs)
    assert all(v["counts"]["slots"] == 3 and v["counts"]["late"] == 0 for v in views)


def test_deadline_reuses_last_latent(start_edge, connect, expected) -> None:
    edge = start_edge(default_strategy="fixed:7", slot_deadline_s=0.2)
    pair = connect(edge, "pair-d")
    front, rear = pair["front"], pair["rear"]
    front.send(0, k=10)
    rf0 = rear.send(0, k=20)
    front.stream.recv(), rear.stream.recv()
    ff1 = front.send(1, k=10)  # rear's slot-1 frame never comes in time
    assert front.stream.nothing_within(0.1)  # still waiting for the partner
    df, dr = front.stream.recv(), rear.stream.recv()  # both answered at the deadline
    assert df.slot == dr.slot == 1
    exp_f, exp_r, _ = expected(edge, _payload(ff1), 10, _payload(rf0), 20, slot=1)
    assert (df.command.linear_mps, df.command.angular_radps) == pytest.approx(exp_f, abs=1e-6)
    assert (dr.command.linear_mps, dr.command.angular_radps) == pytest.approx(exp_r, abs=1e-6)
    assert dr.t_up_s == 0.0
    rear.send(1, k=20)  # arrives after its slot was processed: dropped, counted
    front.send(2), rear.send(2)
    assert front.stream.recv().slot == 2 and rear.stream.recv().slot == 2
    stats = httpx.get(f"{edge.admin_url}/v1/stats", params={"pair": "pair-d"}).json()
    assert stats["frames"]["late"] == 1 and stats["frames"]["dropped_late"] == 1
    assert stats["k"]["rear"]["frames"] == 2  # slots 0 and 2; the late one is not a slot frame
    metrics = httpx.get(f"{edge.admin_url}/metrics").text
    assert 'ugvedge_edge_frames_late_total{role="rear"} 1.0' in metrics
    assert 'ugvedge_edge_slots_processed_total{path="deadline"} 1.0' in metrics


def test_late_first_frame_gets_the_downlink_its_stream_missed(start_edge, connect) -> None:
    """Slot 0 is processed at the deadline before the rear's stream attached (streams attach
    with their first frame), so the rear's downlink had nowhere to go; its late slot-0 frame
    is dropped as usual and answered with that downlink, so the rear does not wait until its own
    downlink deadline."""
    edge = start_edge(default_strategy="fixed:7", slot_deadline_s=0.2)
    pair = connect(edge, "pair-l")
    front, rear = pair["front"], pair["rear"]
    front.send(0, k=10)
    df = front.stream.recv()
    assert df.slot == 0 and not df.stop
    rear.send(0, k=20)
    dr = rear.stream.recv(1)
    assert dr.slot == 0 and not dr.stop and dr.next_k == 7
    assert rear.stream.nothing_within(0.3)  # once: not a second copy
    front.send(1), rear.send(1)
    assert front.stream.recv().slot == 1 and rear.stream.recv().slot == 1
    rear.send(1)  # a duplicate of an answered slot: nothing is resent
    front.send(2), rear.send(2)
    assert front.stream.recv().slot == 2 and rear.stream.recv().slot == 2
    metrics = httpx.get(f"{edge.admin_url}/metrics").text
    assert "ugvedge_edge_downlinks_resent_total 1.0" in metrics
    assert "ugvedge_edge_downlinks_undeliverable_total 1.0" in metrics
    stats = httpx.get(f"{edge.admin_url}/v1/stats", params={"pair": "pair-l"}).json()
    assert stats["frames"]["late"] == 1 and stats["frames"]["dropped_late"] == 1


def test_newer_slot_supersedes_a_lost_frame(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:7", slot_deadline_s=5.0)
    pair = connect(edge, "pair-s")
    pair["front"].send(0)  # the rear's slot-0 frame was lost on the way
    pair["rear"].send(1)
    pair["front"].send(1)
    got = [pair["front"].stream.recv(1).slot, pair["front"].stream.recv(1).slot]
    assert got == [0, 1]  # slot 0 answered at once, without waiting 5 s for the deadline
    assert [pair["rear"].stream.recv(1).slot, pair["rear"].stream.recv(1).slot] == [0, 1]


def test_duplicate_frame_dropped_and_counted(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:7")
    pair = connect(edge, "pair-dup")
    front, rear = pair["front"], pair["rear"]
    f0 = front.frame(0)
    front.stream.send(f0)
    front.stream.send(f0)  # a resend of the same slot
    rear.send(0)
    assert front.stream.recv().slot == 0 and rear.stream.recv().slot == 0
    assert front.stream.nothing_within(0.2)  # no second answer
    front.send(1), rear.send(1)
    assert front.stream.recv().slot == 1  # the stream is fine
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()
    assert stats["frames"]["duplicate"] == 1 and stats["frames"]["invalid"] == 0


def test_slot_zero_starts_a_new_episode(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:7")
    pair = connect(edge, "pair-r")
    for slot in (0, 1, 2):
        pair["front"].send(slot), pair["rear"].send(slot)
        pair["front"].stream.recv(), pair["rear"].stream.recv()
    pair["front"].send(0), pair["rear"].send(0)  # world reset: slot clock back to 0
    assert pair["front"].stream.recv().slot == 0 and pair["rear"].stream.recv().slot == 0


def test_health_reflection_and_graceful_stop(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:7")
    ch = grpc.insecure_channel(edge.grpc_target)
    hs = health_pb2_grpc.HealthStub(ch)
    for name in ("", "ugvedge.v1.EdgeOffload"):
        resp = hs.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
        assert resp.status == health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(ch)
    reply = next(
        refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    )
    names = {s.name for s in reply.list_services_response.service}
    assert {"ugvedge.v1.EdgeOffload", "grpc.health.v1.Health"} <= names
    pair = connect(edge, "pair-g")
    pair["front"].send(0), pair["rear"].send(0)
    pair["front"].stream.recv(), pair["rear"].stream.recv()
    edge.stop(grace_s=1.0)
    stop = pair["front"].stream.recv()
    assert stop.stop and "shutting down" in stop.stop_reason
    ch.close()


def test_inference_failure_stops_the_ugvs_not_the_server(start_edge, connect) -> None:
    edge = start_edge(default_strategy="fixed:7")
    pair = connect(edge, "pair-x")
    policies = edge.service.policies
    real = policies.control

    def broken(obs):
        raise RuntimeError("simulated policy failure")

    policies.control = broken
    try:
        pair["front"].send(0), pair["rear"].send(0)
        df, dr = pair["front"].stream.recv(), pair["rear"].stream.recv()
        assert df.stop and dr.stop and "inference error" in df.stop_reason
    finally:
        policies.control = real
    pair["front"].send(1), pair["rear"].send(1)
    df = pair["front"].stream.recv()
    assert df.slot == 1 and not df.stop
    assert "ugvedge_edge_inference_errors_total 1.0" in httpx.get(f"{edge.admin_url}/metrics").text


def test_closed_streams_are_released(start_edge, connect) -> None:
    import time

    edge = start_edge(default_strategy="fixed:7")
    pairs = [connect(edge, f"c{i}") for i in range(3)]
    for p in pairs:
        p["front"].send(0), p["rear"].send(0)
        p["front"].stream.recv(), p["rear"].stream.recv()
    assert httpx.get(f"{edge.admin_url}/healthz").json()["streams"] == 6
    for p in pairs:
        for u in p.values():
            u.stream.close()  # half-close: answered frames, so the edge ends the stream
    t_end = time.time() + 5
    while time.time() < t_end and httpx.get(f"{edge.admin_url}/healthz").json()["streams"]:
        time.sleep(0.05)
    assert httpx.get(f"{edge.admin_url}/healthz").json()["streams"] == 0
    views = httpx.get(f"{edge.admin_url}/v1/pairs").json()["pairs"]
    assert not any(r["connected"] for v in views for r in v["roles"].values())


def test_taken_ports_fail_cleanly(start_edge, make_settings) -> None:
    import socket

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        for field in ("admin_port", "edge_port"):
            s = make_settings(default_strategy="fixed:7")
            setattr(s.service, field, port)
            with pytest.raises(OSError, match="cannot bind"):
                start_edge(settings=s)
    finally:
        taken.close()
