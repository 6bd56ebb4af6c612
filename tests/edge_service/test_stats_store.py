"""Statistics math and the store (off-thread writer, buckets, restart, retries), on both back
ends: the embedded SQLite file and a real PostgreSQL server (tests/conftest.py starts one)."""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from edge_service.stats import k_percentile, t_up_bin, t_up_percentile, wilson_interval
from edge_service.store import EdgeStore, EpisodeRecord
from edge_service.store_backends import Backend, PostgresBackend, SqliteBackend

Location = Callable[[], Backend]


@pytest.fixture(params=["sqlite", "postgresql"])
def location(request: pytest.FixtureRequest, tmp_path: Path) -> Location:
    """``location()`` -> the back end of one database for this test (the same on every call,
    so a second store "reopens" it)."""
    if request.param == "sqlite":
        return lambda: SqliteBackend(tmp_path / "s.sqlite3")
    url = request.getfixturevalue("pg_url")
    return lambda: PostgresBackend(url)


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(9, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.5958, 0.9821)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(100, 100)
    assert hi == 1.0 and 0.96 < lo < 0.97
    assert wilson_interval(0, 5)[0] == 0.0


def test_k_percentiles_exact_and_t_up_binned() -> None:
    h = np.zeros(128, dtype=np.int64)
    h[[5, 10, 100]] = [50, 45, 5]
    assert k_percentile(h, 0.5) == 5 and k_percentile(h, 0.95) == 10 and k_percentile(h, 1) == 100
    assert k_percentile(np.zeros(128), 0.5) is None
    samples = np.random.default_rng(0).uniform(0.001, 0.1, 5000)
    th = np.zeros(62, dtype=np.int64)
    for v in samples:
        th[t_up_bin(v)] += 1
    p95 = t_up_percentile(th, 0.95)
    assert abs(p95 - np.percentile(samples, 95)) / np.percentile(samples, 95) < 0.26


def _episode(pair: str, seed: int, outcome: str, reason: str) -> EpisodeRecord:
    return EpisodeRecord(
        pair_id=pair,
        seed=seed,
        strategy="drl",
        weights={"w6": 0.8},
        policy_versions={"pi1": "a"},
        outcome=outcome,
        reason=reason,
        slots=10,
        edge_slots=10,
        mean_k_front=5.0,
        mean_k_rear=6.0,
        mean_t_up_s=0.01,
        sim_time_s=1.0,
        started_at=1.0,
        ended_at=2.0,
    )


def test_store_aggregates_persist_across_reopen(location: Location) -> None:
    async def first() -> None:
        st = EdgeStore(location(), bucket_s=60, flush_s=0.05)
        st.start()
        for k in (3, 3, 7):
            st.record_slot("p", "drl", "front", k, 0.02)
        st.record_slot("p", "drl", "rear", 9, None)
        st.record_event("p", "drl", "rear", "late")
        st.record_event("", "", "", "invalid")
        eid, stored = await st.add_episode(
            _episode("p", 1, "success", "success"), retry_check=False
        )
        assert stored and eid == 1
        assert await st.add_episode(_episode("p", 1, "success", "success"), retry_check=True) == (
            1,
            False,
        )
        await st.flush()
        st.close()

    asyncio.run(first())
    backend = location()
    if isinstance(backend, SqliteBackend):
        assert sqlite3.connect(backend.path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    st = EdgeStore(backend)
    s = st.stats()
    assert s["episodes"] == 1 and s["success_rate"] == 1.0
    assert s["k"]["front"]["histogram"] == {"3": 2, "7": 1} and s["k"]["front"]["p50"] == 3
    assert s["k"]["rear"]["frames"] == 1 and s["t_up_s"]["frames"] == 3
    assert s["t_up_s"]["mean"] == pytest.approx(0.02)
    assert s["frames"]["late"] == 1 and s["frames"]["invalid"] == 1
    assert st.stats(pair_id="q")["k"]["front"]["frames"] == 0
    assert [e.seed for e in st.episodes("p")] == [1]
    st.close()  # never started: flushes synchronously, no thread


def test_recording_is_cheap_and_off_thread(location: Location) -> None:
    """The hot path only touches memory: nothing is in the database until the writer flushes."""
    st = EdgeStore(location(), flush_s=3600)
    st.record_slot("p", "drl", "front", 4, None)
    assert st.stats()["k"]["front"]["frames"] == 0
    st.close()
    assert EdgeStore(location()).stats()["k"]["front"]["frames"] == 1
