"""The store as several replicas use it: versioned migrations (fresh, idempotent, an old database
upgraded, a newer one refused), two stores writing one database at once (nothing lost or
counted twice, episode ids unique, a retried report stored once whichever replica gets it),
the fleet's pair views, and a PostgreSQL connection lost under the writer. Both back ends,
PostgreSQL on a real server the tests start (tests/conftest.py)."""

from __future__ import annotations

import asyncio
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from edge_service.store import EdgeStore, EpisodeRecord, StoreUnavailable
from edge_service.store_backends import Backend, PostgresBackend, SqliteBackend, backend_for
from edge_service.store_migrations import LATEST, MIGRATIONS, SchemaError, migrate, schema_version

Location = Callable[[], Backend]

# The store's schema as shipped before it was versioned (git history of edge_service/store.py):
# a file such an edge wrote must be adopted as version 1 and upgraded.
UNVERSIONED_SQLITE_SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    pair_id TEXT NOT NULL,
    seed INTEGER NOT NULL,
    strategy TEXT NOT NULL,
    weights TEXT NOT NULL,
    policy_versions TEXT NOT NULL,
    outcome TEXT NOT NULL,
    reason TEXT NOT NULL,
    slots INTEGER NOT NULL,
    edge_slots INTEGER NOT NULL,
    mean_k_front REAL,
    mean_k_rear REAL,
    mean_t_up_s REAL,
    sim_time_s REAL NOT NULL,
    started_at REAL NOT NULL,
    ended_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS episodes_pair ON episodes (pair_id, id);
CREATE INDEX IF NOT EXISTS episodes_ended ON episodes (ended_at);
CREATE TABLE IF NOT EXISTS slot_stats (
    pair_id TEXT NOT NULL,
    strategy TEXT NOT NULL,
    role TEXT NOT NULL,
    bucket_start REAL NOT NULL,
    slots INTEGER NOT NULL,
    k_sum INTEGER NOT NULL,
    k_hist BLOB NOT NULL,
    t_up_count INTEGER NOT NULL,
    t_up_sum REAL NOT NULL,
    t_up_hist BLOB NOT NULL,
    late INTEGER NOT NULL,
    duplicate INTEGER NOT NULL,
    invalid INTEGER NOT NULL,
    out_of_order INTEGER NOT NULL,
    dropped_late INTEGER NOT NULL,
    PRIMARY KEY (pair_id, strategy, role, bucket_start)
);
CREATE TABLE IF NOT EXISTS pair_strategies (
    pair_id TEXT PRIMARY KEY,
    strategy TEXT NOT NULL,
    updated_at REAL NOT NULL
);
"""

OLD_EPISODE = (
    "INSERT INTO episodes (pair_id, seed, strategy, weights, policy_versions, outcome, reason, "
    "slots, edge_slots, mean_k_front, mean_k_rear, mean_t_up_s, sim_time_s, started_at, "
    "ended_at) VALUES ('old', 7, 'drl', '{}', '{}', 'success', 'success', 30, 30, 4.0, 5.0, "
    "NULL, 3.0, 1.0, 2.0)"
)


@pytest.fixture(params=["sqlite", "postgresql"])
def location(request: pytest.FixtureRequest, tmp_path: Path) -> Location:
    if request.param == "sqlite":
        return lambda: SqliteBackend(tmp_path / "shared.sqlite3")
    url = request.getfixturevalue("pg_url")
    return lambda: PostgresBackend(url)


def episode(pair: str, seed: int, outcome: str = "success", slots: int = 10) -> EpisodeRecord:
    return EpisodeRecord(
        pair_id=pair,
        seed=seed,
        strategy="drl",
        weights={},
        policy_versions={"pi1": "a"},
        outcome=outcome,
        reason="success" if outcome == "success" else "box_dropped",
        slots=slots,
        edge_slots=slots,
        mean_k_front=5.0,
        mean_k_rear=6.0,
        mean_t_up_s=None,
        sim_time_s=slots * 0.1,
        started_at=1.0,
        ended_at=2.0,
    )


def versions(backend: Backend) -> list[int]:
    conn = backend.connect()
    try:
        rows = conn.execute("SELECT version FROM schema_version ORDER BY version").fetchall()
    finally:
        conn.close()
    return [int(r[0]) for r in rows]


# -- migrations ------------------------------------------------------------------------------------
def test_fresh_database_gets_every_migration_once(location: Location) -> None:
    EdgeStore(location()).close()
    assert versions(location()) == [m.version for m in MIGRATIONS] and LATEST == 2
    backend = location()
    conn = backend.connect()
    try:
        assert migrate(conn, backend) == []  # up to date: a second start applies nothing
        assert schema_version(conn) == LATEST
    finally:
        conn.close()
    EdgeStore(location()).close()
    assert versions(location()) == [1, 2]


def test_unversioned_sqlite_file_is_adopted_and_upgraded(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite3"
    conn = sqlite3.connect(db)
    conn.executescript(UNVERSIONED_SQLITE_SCHEMA)
    conn.execute(OLD_EPISODE)
    conn.commit()
    conn.close()
    st = EdgeStore(db)
    assert versions(SqliteBackend(db)) == [1, 2]
    (old,) = st.episodes("old")
    assert (old.id, old.seed, old.slots, old.replica) == (1, 7, 30, None)
    assert st.stats()["episodes"] == 1
    st.close()


def test_version_1_database_upgrades_and_keeps_its_data(location: Location) -> None:
    backend = location()
    conn = backend.connect()
    try:
        assert migrate(conn, backend, target=1) == [1]
        conn.execute(OLD_EPISODE)
        conn.execute(
            backend.sql("INSERT INTO pair_strategies VALUES (?, ?, ?)"), ("old", "fixed:9", 1.0)
        )
    finally:
        conn.close()
    assert versions(location()) == [1]

    async def run() -> tuple[int, bool]:
        st = EdgeStore(location(), replica="r1")
        st.start()
        try:
            return await st.add_episode(episode("new", 1), retry_check=False)
        finally:
            st.close()

    new_id, stored = asyncio.run(run())
    assert stored and new_id == 2 and versions(location()) == [1, 2]
    st = EdgeStore(location())
    assert [(e.pair_id, e.replica) for e in st.episodes()] == [("new", "r1"), ("old", None)]
    assert st.load_strategies() == {"old": "fixed:9"}
    st.close()


def test_database_newer_than_the_code_is_refused(location: Location) -> None:
    EdgeStore(location()).close()
    backend = location()
    conn = backend.connect()
    try:
        conn.execute(
            backend.sql("INSERT INTO schema_version VALUES (?, ?, ?)"), (LATEST + 1, "x", 0.0)
        )
    finally:
        conn.close()
    with pytest.raises(SchemaError, match=f"version {LATEST + 1}, newer than this edge"):
        EdgeStore(location())


# -- two replicas on one database -------------------------------------------------------------
def test_two_replicas_count_every_slot_and_episode_once(location: Location) -> None:
    """Both writers merge into the same 60 stats rows at the same time (a pair that moved, and
    the ``""`` row of frames without a session) and store episodes at once."""
    rounds, pairs = 4, 60

    async def run() -> list[tuple[int, bool]]:
        a = EdgeStore(location(), flush_s=3600, replica="a")
        b = EdgeStore(location(), flush_s=3600, replica="b")
        a.start()
        b.start()
        try:
            for _ in range(rounds):
                for st in (a, b):
                    for i in range(pairs):
                        st.record_slot(f"p{i}", "drl", "front", 1 + i, 0.01)
                    st.record_event("", "", "", "invalid")
                await asyncio.gather(a.flush(), b.flush())
            return await asyncio.gather(
                *(
                    st.add_episode(episode(f"p{i}", seed=i), retry_check=False)
                    for i in range(20)
                    for st in (a, b)
                )
            )
        finally:
            a.close()
            b.close()

    results = asyncio.run(run())
    ids = [eid for eid, stored in results if stored]
    assert len(ids) == 40 and len(set(ids)) == 40
    s = EdgeStore(location()).stats()
    assert s["k"]["front"]["frames"] == 2 * rounds * pairs
    assert s["k"]["front"]["histogram"] == {str(1 + i): 2 * rounds for i in range(pairs)}
    assert s["t_up_s"]["frames"] == 2 * rounds * pairs
    assert s["frames"]["invalid"] == 2 * rounds
    assert s["episodes"] == 40 and s["successes"] == 40


def test_a_retried_report_is_stored_once_whichever_replica_gets_it(location: Location) -> None:
    """The UGV's report reached replica a, the answer was lost, and the retry goes to b (its
    pair moved); and two identical reports arriving at both at once are stored once."""

    async def run() -> tuple[tuple[int, bool], tuple[int, bool], list[tuple[int, bool]]]:
        a = EdgeStore(location(), replica="a")
        b = EdgeStore(location(), replica="b")
        a.start()
        b.start()
        try:
            first = await a.add_episode(episode("m", 5), retry_check=True)
            retry = await b.add_episode(episode("m", 5), retry_check=True)
            racing = await asyncio.gather(
                *(
                    st.add_episode(episode(f"r{i}", 3), retry_check=True)
                    for i in range(15)
                    for st in (a, b)
                )
            )
            return first, retry, racing
        finally:
            a.close()
            b.close()

    first, retry, racing = asyncio.run(run())
    assert first[1] and retry == (first[0], False)
    for i in range(15):
        (ida, stored_a), (idb, stored_b) = racing[2 * i], racing[2 * i + 1]
        assert ida == idb and stored_a != stored_b
    st = EdgeStore(location())
    assert st.stats()["episodes"] == 16
    assert [e.replica for e in st.episodes("m")] == ["a"]


def test_a_pairs_view_belongs_to_the_replica_that_saw_it_last(location: Location) -> None:
    async def run() -> list[tuple[str, str, float | None, str]]:
        a = EdgeStore(location(), replica="a")
        b = EdgeStore(location(), replica="b")
        a.start()
        b.start()
        try:
            await a.publish_pairs([("p", 10.0, '{"n": "a10"}'), ("q", None, '{"n": "a-"}')])
            snap = await b.publish_pairs([("p", 5.0, '{"n": "b5"}')])  # older: ignored
            out = [(r.pair_id, r.replica, r.last_seen, r.view["n"]) for r in snap.views]
            await b.publish_pairs([("p", 20.0, '{"n": "b20"}'), ("q", None, '{"n": "b-"}')])
            await a.publish_pairs([("p", 10.0, '{"n": "a10"}')])  # a's stale state: ignored
            await b.save_strategy("p", "fixed:4")
            snap = await a.publish_pairs([])
            out += [(r.pair_id, r.replica, r.last_seen, r.view["n"]) for r in snap.views]
            assert snap.strategies["p"][0] == "fixed:4"
            return out
        finally:
            a.close()
            b.close()

    rows = asyncio.run(run())
    assert sorted(rows[:2]) == [("p", "a", 10.0, "a10"), ("q", "a", None, "a-")]
    # p moved to b (a newer frame); neither saw q's frames: the first publisher keeps it, so
    # a pair's row does not flap between replicas that both hold an empty state of it
    assert sorted(rows[2:]) == [("p", "b", 20.0, "b20"), ("q", "a", None, "a-")]


# -- PostgreSQL connection handling -----------------------------------------------------------
def test_writer_reconnects_after_the_server_drops_it(pg_url: str) -> None:
    """The server ends the writer's connection (as at a PostgreSQL restart or failover): the
    flush that finds it dead fails and keeps its counts, the next reconnects and writes them."""
    import psycopg

    async def run() -> None:
        st = EdgeStore(PostgresBackend(pg_url), flush_s=3600)
        st.start()
        try:
            for k in (1, 2, 3):
                st.record_slot("p", "drl", "front", k, None)
            await st.flush()
            with psycopg.connect(pg_url, autocommit=True) as admin:
                sql = (
                    "SELECT pid FROM pg_stat_activity WHERE datname = current_database() "
                    "AND application_name = 'ugvedge-edge'"
                )
                row = admin.execute(sql).fetchone()
                assert row is not None  # the writer's connection
                (pid,) = row
                admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
                deadline = time.monotonic() + 10
                while admin.execute(sql).fetchone() is not None and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
            st.record_slot("p", "drl", "front", 4, None)
            st.record_slot("p", "drl", "front", 5, None)
            with pytest.raises(psycopg.OperationalError):
                await st.flush()
            await st.flush()
            eid, stored = await st.add_episode(episode("p", 1), retry_check=False)
            assert stored and eid == 1
        finally:
            st.close()

    asyncio.run(run())
    s = EdgeStore(PostgresBackend(pg_url)).stats()
    assert s["k"]["front"]["histogram"] == {str(k): 1 for k in (1, 2, 3, 4, 5)}


def test_an_unreachable_postgresql_fails_the_start_clearly() -> None:
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"postgresql://edge:secret@127.0.0.1:{port}/fleet"
    pytest.importorskip("psycopg")
    with pytest.raises(StoreUnavailable, match=rf"postgresql://edge@127.0.0.1:{port}/fleet") as e:
        EdgeStore(PostgresBackend(url))
    assert "secret" not in str(e.value)


def test_backend_from_settings_values(tmp_path: Path) -> None:
    assert isinstance(backend_for(tmp_path / "a.sqlite3"), SqliteBackend)
    assert isinstance(backend_for(tmp_path / "a.sqlite3", ""), SqliteBackend)
    b = backend_for(tmp_path / "unused", f"sqlite:{tmp_path}/b.sqlite3")
    assert isinstance(b, SqliteBackend) and b.path == tmp_path / "b.sqlite3"
    for url in ("postgresql://u@h/db", "postgres://u@h:5433/db"):
        pg = backend_for(tmp_path / "unused", url)
        assert isinstance(pg, PostgresBackend) and pg.shared and pg.url == url
    assert pg.sql("SELECT ? WHERE a=?") == "SELECT %s WHERE a=%s"
    with pytest.raises(ValueError, match="postgresql://"):
        backend_for(tmp_path / "unused", "mysql://u@h/db")
