"""Two real edge replicas sharing one PostgreSQL store: the admin API of either answers for the
fleet (/v1/stats, /v1/episodes, /v1/pairs), a strategy set on one reaches the pair on the
other, a pair that moves is shown where it is now, a replica that stops is shown without live
state, and a report retried on the other replica is stored once."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx

FLUSH_S = 0.1  # the store's flush and the fleet's publish interval in these edges


def run_slots(pair: dict[str, Any], slots: range, k: int = 8) -> list[Any]:
    out = []
    for slot in slots:
        pair["front"].send(slot, k=k)
        pair["rear"].send(slot, k=k)
        out.append((pair["front"].stream.recv(), pair["rear"].stream.recv()))
    return out


def eventually(check: Callable[[], Any], timeout: float = 10.0) -> Any:
    """``check()``'s first truthy result; the fleet view converges within a few intervals."""
    deadline = time.monotonic() + timeout
    while True:
        result = check()
        if result or time.monotonic() > deadline:
            assert result, "not reached in time"
            return result
        time.sleep(FLUSH_S / 2)


def test_two_replicas_answer_for_the_fleet(
    tmp_path, pg_url, make_settings, start_edge, connect, report_episode, admin_auth
) -> None:
    edges = []
    for name in ("a", "b"):
        s = make_settings(store_flush_s=FLUSH_S, default_strategy="fixed:5")
        s.paths.db_path = tmp_path / f"{name}.sqlite3"  # unused with db_url but per replica
        s.paths.db_url = pg_url
        edges.append(start_edge(s))
    a, b = edges
    assert a.server.fleet is not None and b.server.fleet is not None
    pa, pb = connect(a, "pa"), connect(b, "pb")
    run_slots(pa, range(3))
    run_slots(pb, range(4))
    ida = report_episode(pa["front"], 1, "success", "success", 3)
    idb = report_episode(pb["front"], 2, "failure", "box_dropped", 4)
    assert ida != idb

    for edge in edges:  # stats and episodes: every replica's, from either
        s = httpx.get(f"{edge.admin_url}/v1/stats").json()
        assert s["episodes"] == 2 and s["successes"] == 1
        assert s["k"]["front"]["frames"] == 7 and s["k"]["rear"]["frames"] == 7
        eps = httpx.get(f"{edge.admin_url}/v1/episodes").json()["episodes"]
        assert sorted((e["id"], e["pair_id"]) for e in eps) == sorted([(ida, "pa"), (idb, "pb")])

    def fleet_pairs(edge: Any) -> dict[str, Any]:
        return {p["pair_id"]: p for p in httpx.get(f"{edge.admin_url}/v1/pairs").json()["pairs"]}

    # pairs: a's own live, b's as b published it
    seen = eventually(lambda: (v := fleet_pairs(a)) and set(v) == {"pa", "pb"} and v)
    assert seen["pb"]["roles"]["front"]["connected"] and seen["pb"]["counts"]["slots"] == 4
    one = httpx.get(f"{a.admin_url}/v1/pairs/pb").json()
    assert one["counts"]["frames"] == 8 and one["strategy"] == "fixed:5"
    assert httpx.get(f"{a.admin_url}/v1/pairs/nobody").status_code == 404

    # a strategy stored through a reaches pb on b
    r = httpx.put(f"{a.admin_url}/v1/pairs/pb/strategy", json={"strategy": "fixed:17"},
                  headers=admin_auth)  # fmt: skip
    assert r.status_code == 200
    eventually(lambda: b.call_soon(lambda: b.service.pairs.pairs["pb"].strategy.spec) == "fixed:17")
    ((df, dr),) = run_slots(pb, range(4, 5))
    assert df.next_k == dr.next_k == 17
    assert eventually(lambda: fleet_pairs(a)["pb"]["strategy"] == "fixed:17")

    # b stops: its pair is shown with its last counters and no live state once b's rows age
    for u in pb.values():
        u.stream.close()
    b.stop()
    gone = eventually(
        lambda: (v := fleet_pairs(a)["pb"]) and not v["roles"]["rear"]["joined"] and v
    )
    assert not gone["roles"]["front"]["connected"] and gone["pending_slot"] is None
    assert gone["counts"]["slots"] == 5

    # pb moves to a: a new session there; the retried report of b's episode is not stored again
    moved = connect(a, "pb")
    assert moved["front"].join_reply.strategy == "fixed:17"  # its stored strategy came along
    assert report_episode(moved["front"], 2, "failure", "box_dropped", 4) == idb
    run_slots(moved, range(2))
    now = eventually(lambda: (v := fleet_pairs(a)["pb"])["roles"]["front"]["connected"] and v)
    assert now["counts"]["slots"] == 2  # a's own, live
    s = httpx.get(f"{a.admin_url}/v1/stats").json()
    assert s["episodes"] == 2 and s["k"]["front"]["frames"] == 10


def test_a_pair_that_went_on_at_another_replica_is_not_stored_as_aborted_where_it_left(
    tmp_path, pg_url, make_settings, start_edge, connect, report_episode
) -> None:
    """The proxy ends a live replica's streams (it left the proxy's healthy set) and the pair
    goes on at the other replica: the replica it left does not store the episode as aborted
    when its lost-UGV timeout passes (the world reports it to the other one), while a pair
    lost there without going on anywhere is aborted as before. Every episode counts once."""
    edges = []
    for name in ("a", "b"):
        s = make_settings(store_flush_s=FLUSH_S, ugv_lost_abort_s=1.0)
        s.paths.db_path = tmp_path / f"{name}.sqlite3"
        s.paths.db_url = pg_url
        edges.append(start_edge(s))
    a, b = edges
    moved, solo = connect(a, "moved"), connect(a, "solo")
    run_slots(moved, range(3))
    run_slots(solo, range(2))
    for u in (*moved.values(), *solo.values()):
        u.stream.cancel()  # as the proxy's eviction (or a UGV's death) ends them
    there = connect(b, "moved")  # the moved pair's UGVs join B mid-episode and go on
    run_slots(there, range(3, 6))

    def reasons() -> dict[str, int]:
        return httpx.get(f"{a.admin_url}/v1/stats").json()["aborted_reasons"]

    assert eventually(lambda: reasons().get("front_rear_lost") == 1)  # solo's abort

    def settled() -> bool:  # moved's timer ran out too and its handling finished
        p = a.service.pairs.pairs["moved"]
        return p.episode.frames == 0 and not p.aborting and not p.abort_timers

    eventually(lambda: a.call_soon(settled))
    assert a.call_soon(lambda: a.service.pairs.pairs["moved"].aborted_episode_id) is None
    episode_id = report_episode(there["front"], 9, "success", "success", 6)
    eps = httpx.get(f"{b.admin_url}/v1/episodes").json()["episodes"]
    assert sorted((e["pair_id"], e["outcome"]) for e in eps) == [
        ("moved", "success"), ("solo", "aborted"),
    ]  # fmt: skip
    (stored,) = [e for e in eps if e["pair_id"] == "moved"]
    assert stored["id"] == episode_id and stored["edge_slots"] == 3  # B's slots only
    s = httpx.get(f"{b.admin_url}/v1/stats").json()
    assert s["episodes"] == 1 and s["aborted"] == 1
