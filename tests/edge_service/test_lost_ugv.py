"""A UGV whose stream is gone mid-episode: its partner is told to stop at once, the episode is
stored as aborted (once), every other pair is served as before; a stream the edge refused
itself does not count as lost."""

from __future__ import annotations

import dataclasses
import time

import httpx
import pytest

from ugvedge.v1 import common_pb2, edge_pb2


def _episodes(edge) -> list[dict]:
    return httpx.get(f"{edge.admin_url}/v1/episodes").json()["episodes"]


def _wait_for(pred, timeout: float = 10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


@pytest.fixture
def two_pairs(start_edge, connect):
    edge = start_edge(default_strategy="fixed:6", slot_deadline_s=0.3, ugv_lost_abort_s=0.5)
    pairs = {"a": connect(edge, "a"), "b": connect(edge, "b")}
    for pair in pairs.values():
        pair["front"].send(0), pair["rear"].send(0)
    for pair in pairs.values():
        assert pair["front"].stream.recv().slot == pair["rear"].stream.recv().slot == 0
    return edge, pairs


def test_lost_ugv_stops_partner_aborts_episode_once(two_pairs, report_episode) -> None:
    edge, pairs = two_pairs
    a, b = pairs["a"], pairs["b"]
    a["front"].stream.cancel()  # the front UGV's process dies: its connection goes
    time.sleep(0.1)
    a["rear"].send(1)
    dl = a["rear"].stream.recv(timeout=1.0)  # at the slot deadline (0.3 s): a stop
    assert dl.slot == 1 and dl.stop and "front UGV" in dl.stop_reason
    time.sleep(0.3)  # lost for longer than a slot deadline: answered at once from now on
    t0 = time.monotonic()
    a["rear"].send(2)
    dl = a["rear"].stream.recv(timeout=1.0)
    assert dl.slot == 2 and dl.stop and time.monotonic() - t0 < 0.25
    # the other pair is untouched
    b["front"].send(1), b["rear"].send(1)
    for r in ("front", "rear"):
        got = b[r].stream.recv()
        assert got.slot == 1 and not got.stop
    # the episode is stored as aborted with its reason, outside the success rate
    eps = _wait_for(lambda: [e for e in _episodes(edge) if e["outcome"] == "aborted"])
    assert len(eps) == 1
    assert eps[0]["pair_id"] == "a" and eps[0]["reason"] == "front_lost" and eps[0]["seed"] == -1
    assert eps[0]["edge_slots"] >= 2  # slots 0 and 1 (2 as well if it came first)
    stats = httpx.get(f"{edge.admin_url}/v1/stats").json()
    assert stats["aborted"] == 1 and stats["aborted_reasons"] == {"front_lost": 1}
    assert stats["episodes"] == 0
    assert (
        'ugvedge_edge_episodes_total{outcome="aborted"} 1.0'
        in httpx.get(f"{edge.admin_url}/metrics").text
    )
    # the front comes back (Join, new stream, as the UGV client does): the pair drives again
    front = a["front"]
    front.join_reply = front.stub.Join(
        edge_pb2.JoinRequest(pair_id="a", role=common_pb2.ROLE_FRONT)
    )
    front.token = front.join_reply.session_token
    front.binding = dataclasses.replace(front.binding, token=front.token)
    front.reopen()
    a["front"].send(3), a["rear"].send(3)
    for r in ("front", "rear"):
        got = a[r].stream.recv()
        assert got.slot == 3 and not got.stop
    # the world's late report of the same episode is acknowledged, not stored a second time
    ep_id = report_episode(a["front"], 7, "success", "success", 4)
    assert ep_id == eps[0]["id"]
    assert [e["id"] for e in _episodes(edge) if e["pair_id"] == "a"] == [ep_id]
    # the next episode is stored normally
    a["front"].send(0), a["rear"].send(0)
    assert a["front"].stream.recv().slot == 0
    assert report_episode(a["front"], 8, "success", "success", 1) != ep_id
    assert len([e for e in _episodes(edge) if e["pair_id"] == "a"]) == 2


def test_refused_stream_is_not_a_lost_ugv(two_pairs) -> None:
    edge, pairs = two_pairs
    a = pairs["a"]
    f = a["front"].frame(1)
    f.k = 0  # refused: INVALID_ARGUMENT
    a["front"].stream.send(f)
    a["front"].stream.expect_error()
    a["rear"].send(1)  # answered at the deadline with the front's last latent: a command
    dl = a["rear"].stream.recv()
    assert dl.slot == 1 and not dl.stop
    time.sleep(0.7)  # past ugv_lost_abort_s
    assert not [e for e in _episodes(edge) if e["outcome"] == "aborted"]


def test_ugv_leaving_between_episodes_aborts_nothing(two_pairs, report_episode) -> None:
    edge, pairs = two_pairs
    a = pairs["a"]
    report_episode(a["front"], 3, "failure", "box_dropped", 1)
    a["front"].stream.cancel()
    a["rear"].stream.cancel()
    time.sleep(0.8)
    eps = _episodes(edge)
    assert [e["outcome"] for e in eps] == ["failure"]
