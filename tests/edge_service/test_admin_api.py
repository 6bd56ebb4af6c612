"""Admin REST against a real edge: strategy switch, stats, episodes, /metrics, persistence."""

from __future__ import annotations

import os
import stat

import httpx
import numpy as np
import pytest

from edge_service.admin_token import token_path
from edge_service.stats import wilson_interval


def run_slots(pair, slots, k_front, k_rear, **kw):
    out = []
    for slot in slots:
        pair["front"].send(slot, k=k_front, **kw)
        pair["rear"].send(slot, k=k_rear, **kw)
        out.append((pair["front"].stream.recv(), pair["rear"].stream.recv()))
    return out


def test_strategy_switch_takes_effect_next_slot(start_edge, connect, admin_auth, expected):
    edge = start_edge(default_strategy="fixed:5")
    url = f"{edge.admin_url}/v1/pairs/sw/strategy"
    pair = connect(edge, "sw")
    assert (
        pair["front"].join_reply.initial_k == 5 and pair["front"].join_reply.strategy == "fixed:5"
    )
    ((df, dr),) = run_slots(pair, [0], 8, 8)
    assert df.next_k == dr.next_k == 5
    assert httpx.put(url, json={"strategy": "fixed:17"}).status_code == 401
    bad = httpx.put(url, json={"strategy": "fixed:17"}, headers={"Authorization": "Bearer no"})
    assert bad.status_code == 401 and bad.headers["www-authenticate"] == "Bearer"
    for spec in ("fixed:500", "fixed:0", "bogus", "greedy:x", ""):
        r = httpx.put(url, json={"strategy": spec}, headers=admin_auth)
        assert r.status_code == 422, (spec, r.text)
    r = httpx.put(url, json={"strategy": "fixed:17"}, headers=admin_auth)
    assert r.status_code == 200 and r.json()["strategy"] == "fixed:17"
    ((df, dr),) = run_slots(pair, [1], 8, 8)
    assert df.next_k == dr.next_k == 17
    assert httpx.put(url, json={"strategy": "full"}, headers=admin_auth).status_code == 200
    ((df, _),) = run_slots(pair, [2], 8, 8)
    assert df.next_k == 127
    assert httpx.put(url, json={"strategy": "greedy:0"}, headers=admin_auth).status_code == 200
    pair["front"].send(3, k=8, gain_db=10.0)
    pair["rear"].send(3, k=8, gain_db=-20.0)
    assert (pair["front"].stream.recv().next_k, pair["rear"].stream.recv().next_k) == (127, 1)
    assert httpx.put(url, json={"strategy": "random:3"}, headers=admin_auth).status_code == 200
    ((df, dr),) = run_slots(pair, [4], 8, 8)
    assert 1 <= df.next_k <= 127 and 1 <= dr.next_k <= 127
    assert httpx.put(url, json={"strategy": "drl"}, headers=admin_auth).status_code == 200
    f5 = pair["front"].send(5, k=9)
    r5 = pair["rear"].send(5, k=11)
    df, dr = pair["front"].stream.recv(), pair["rear"].stream.recv()
    _, _, ks = expected(
        edge, np.frombuffer(f5.payload, "<f4"), 9, np.frombuffer(r5.payload, "<f4"), 11
    )
    assert (df.next_k, dr.next_k) == ks
    assert httpx.get(f"{edge.admin_url}/v1/pairs/sw").json()["strategy"] == "drl"
    assert httpx.get(f"{edge.admin_url}/v1/pairs/nope").status_code == 404
    assert httpx.get(f"{edge.admin_url}/v1/pairs/bad%20id").status_code == 422


def test_stats_and_metrics_reflect_what_was_sent(start_edge, connect, report_episode):
    edge = start_edge(default_strategy="fixed:5")
    a, b = connect(edge, "pa"), connect(edge, "pb")
    run_slots(a, range(4), 10, 20, gain_db=0.0, t_up_s=0.010)  # 4 slots of k 10/20
    run_slots(b, range(2), 100, 127, gain_db=0.0, t_up_s=0.030)
    ep1 = report_episode(a["front"], 7, "success", "success", 4)
    ep2 = report_episode(b["front"], 8, "failure", "collision", 2)
    assert ep2 > ep1 > 0
    api = edge.admin_url
    s = httpx.get(f"{api}/v1/stats").json()
    assert s["episodes"] == 2 and s["successes"] == 1 and s["success_rate"] == 0.5
    assert s["success_rate_ci95"] == pytest.approx(list(wilson_interval(1, 2)))
    assert s["failure_reasons"] == {"collision": 1}
    assert s["k"]["front"] == {
        "frames": 6,
        "mean": pytest.approx(40.0),
        "p50": 10,
        "p95": 100,
        "histogram": {"10": 4, "100": 2},
    }
    assert s["k"]["rear"]["histogram"] == {"20": 4, "127": 2} and s["k"]["rear"]["p95"] == 127
    assert s["t_up_s"]["frames"] == 12
    assert s["t_up_s"]["mean"] == pytest.approx((8 * 0.010 + 4 * 0.030) / 12)
    assert 0.02 < s["t_up_s"]["p95"] < 0.04
    assert s["frames"] == {
        "late": 0,
        "duplicate": 0,
        "invalid": 0,
        "out_of_order": 0,
        "dropped_late": 0,
    }
    sa = httpx.get(f"{api}/v1/stats", params={"pair": "pa"}).json()
    assert sa["episodes"] == 1 and sa["k"]["front"]["histogram"] == {"10": 4}
    assert httpx.get(f"{api}/v1/stats", params={"strategy": "drl"}).json()["episodes"] == 0
    future = httpx.get(f"{api}/v1/stats", params={"since": "2999-01-01T00:00:00"}).json()
    assert future["episodes"] == 0 and future["k"]["front"]["frames"] == 0
    assert httpx.get(f"{api}/v1/stats", params={"since": "yesterday"}).status_code == 422
    eps = httpx.get(f"{api}/v1/episodes", params={"pair": "pa"}).json()["episodes"]
    assert len(eps) == 1
    e = eps[0]
    assert (e["seed"], e["outcome"], e["reason"], e["slots"], e["edge_slots"]) == (
        7,
        "success",
        "success",
        4,
        4,
    )
    assert (e["mean_k_front"], e["mean_k_rear"]) == (10.0, 20.0)
    assert e["mean_t_up_s"] == pytest.approx(0.010) and e["strategy"] == "fixed:5"
    assert set(e["policy_versions"]) == {"pi1", "pi2", "pi3"}
    assert httpx.get(f"{api}/v1/episodes", params={"limit": 0}).status_code == 422
    m = httpx.get(f"{api}/metrics")
    assert m.headers["content-type"].startswith("text/plain")
    text = m.text
    assert 'ugvedge_edge_frames_received_total{role="front"} 6.0' in text
    assert 'ugvedge_edge_downlinks_sent_total{role="rear"} 6.0' in text
    assert 'ugvedge_edge_slots_processed_total{path="complete"} 6.0' in text
    assert "ugvedge_edge_slot_latency_seconds_count 6.0" in text
    assert 'ugvedge_edge_episodes_total{outcome="success"} 1.0' in text
    assert 'ugvedge_edge_t_up_seconds_count{role="front"} 6.0' in text
    lat = httpx.get(f"{api}/v1/latency").json()
    assert lat["count"] == 6 and 0 < lat["p50_s"] <= lat["p99_s"] <= lat["max_s"]
    h = httpx.get(f"{api}/healthz").json()
    assert h["status"] == "ok" and h["pairs"] == 2 and h["policies_trained"] is False
    assert httpx.get(f"{api}/openapi.json").json()["paths"]["/v1/stats"]
    assert httpx.get(f"{api}/docs").status_code == 200


def test_report_retry_is_not_counted_twice(start_edge, connect, report_episode):
    edge = start_edge(default_strategy="fixed:5")
    pair = connect(edge, "rt")
    run_slots(pair, range(3), 5, 5)
    first = report_episode(pair["front"], 1, "failure", "timeout", 3)
    again = report_episode(pair["front"], 1, "failure", "timeout", 3)  # client retry
    assert first == again
    assert httpx.get(f"{edge.admin_url}/v1/stats").json()["episodes"] == 1
    run_slots(pair, range(3), 5, 5)  # the same seed played again is a new episode
    assert report_episode(pair["front"], 1, "failure", "timeout", 3) != first
    assert httpx.get(f"{edge.admin_url}/v1/stats").json()["episodes"] == 2


def test_store_survives_restart(start_edge, connect, report_episode, admin_auth):
    edge = start_edge(default_strategy="fixed:5")
    pair = connect(edge, "keep")
    run_slots(pair, range(5), 12, 24, gain_db=0.0, t_up_s=0.02)
    report_episode(pair["front"], 42, "success", "success", 5)
    r = httpx.put(
        f"{edge.admin_url}/v1/pairs/keep/strategy",
        json={"strategy": "fixed:33"},
        headers=admin_auth,
    )
    assert r.status_code == 200
    before = httpx.get(f"{edge.admin_url}/v1/stats").json()
    settings = edge.settings
    edge.stop()
    again = start_edge(settings=settings)
    after = httpx.get(f"{again.admin_url}/v1/stats").json()
    assert after == before and after["episodes"] == 1 and after["k"]["front"]["frames"] == 5
    eps = httpx.get(f"{again.admin_url}/v1/episodes").json()["episodes"]
    assert [e["seed"] for e in eps] == [42]
    pair2 = connect(again, "keep")  # the stored strategy is back for the pair
    assert pair2["front"].join_reply.strategy == "fixed:33"


def test_generated_admin_token_is_private_and_stable(start_edge, make_settings, caplog):
    settings = make_settings(default_strategy="fixed:5", admin_token=None)
    with caplog.at_level("WARNING", logger="edge_service.admin_token"):
        edge = start_edge(settings=settings)
    path = token_path(settings.paths.db_path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    token = path.read_text().strip()
    assert len(token) >= 40 and token not in caplog.text
    assert sum("admin token created" in r.message for r in caplog.records) == 1
    url = f"{edge.admin_url}/v1/pairs/x/strategy"
    assert httpx.put(url, json={"strategy": "full"}).status_code == 401
    ok = httpx.put(url, json={"strategy": "full"}, headers={"Authorization": f"Bearer {token}"})
    assert ok.status_code == 200
    edge.stop()
    caplog.clear()
    with caplog.at_level("WARNING", logger="edge_service.admin_token"):
        again = start_edge(settings=settings)
    assert "admin token created" not in caplog.text  # created once, read back afterwards
    ok = httpx.put(
        f"{again.admin_url}/v1/pairs/x/strategy",
        json={"strategy": "fixed:3"},
        headers={"Authorization": f"Bearer {token}"},
    )
    assert ok.status_code == 200
