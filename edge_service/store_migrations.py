"""Numbered schema migrations of the edge store, for both back ends.

The schema's version lives in the database (``schema_version``: one row per applied
migration), so an edge of a newer release upgrades an older database when it starts, and an
older edge refuses a database a newer one already upgraded (it would not know the columns).
Migrations are applied in one transaction under the back end's migration lock: replicas that
start together against a fresh PostgreSQL database apply each migration once, and a failed
migration leaves the schema as it was (both SQLite and PostgreSQL run DDL in transactions).

Migration 1 is the schema the store had before it was versioned, with ``IF NOT EXISTS``: a file
written by such an edge is adopted as version 1 and upgraded from there. Never edit a shipped
migration; add the next one.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any

from edge_service.store_backends import Backend


@dataclass(frozen=True)
class Migration:
    """One schema step; ``statements`` use the back ends' type names ({int}, {real}, ...)."""

    version: int
    description: str
    statements: tuple[str, ...]


MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        1,
        "episodes, slot_stats, pair_strategies",
        (
            """CREATE TABLE IF NOT EXISTS episodes (
                id {id_pk},
                pair_id TEXT NOT NULL,
                seed {int} NOT NULL,
                strategy TEXT NOT NULL,
                weights TEXT NOT NULL,
                policy_versions TEXT NOT NULL,
                outcome TEXT NOT NULL,
                reason TEXT NOT NULL,
                slots {int} NOT NULL,
                edge_slots {int} NOT NULL,
                mean_k_front {real},
                mean_k_rear {real},
                mean_t_up_s {real},
                sim_time_s {real} NOT NULL,
                started_at {real} NOT NULL,
                ended_at {real} NOT NULL
            )""",
            "CREATE INDEX IF NOT EXISTS episodes_pair ON episodes (pair_id, id)",
            "CREATE INDEX IF NOT EXISTS episodes_ended ON episodes (ended_at)",
            """CREATE TABLE IF NOT EXISTS slot_stats (
                pair_id TEXT NOT NULL,
                strategy TEXT NOT NULL,
                role TEXT NOT NULL,
                bucket_start {real} NOT NULL,
                slots {int} NOT NULL,
                k_sum {int} NOT NULL,
                k_hist {blob} NOT NULL,
                t_up_count {int} NOT NULL,
                t_up_sum {real} NOT NULL,
                t_up_hist {blob} NOT NULL,
                late {int} NOT NULL,
                duplicate {int} NOT NULL,
                invalid {int} NOT NULL,
                out_of_order {int} NOT NULL,
                dropped_late {int} NOT NULL,
                PRIMARY KEY (pair_id, strategy, role, bucket_start)
            )""",
            """CREATE TABLE IF NOT EXISTS pair_strategies (
                pair_id TEXT PRIMARY KEY,
                strategy TEXT NOT NULL,
                updated_at {real} NOT NULL
            )""",
        ),
    ),
    Migration(
        2,
        "fleet: pair_views (each pair's /v1/pairs view as its replica publishes it), "
        "episodes.replica (which replica stored an episode)",
        (
            """CREATE TABLE pair_views (
                pair_id TEXT PRIMARY KEY,
                replica TEXT NOT NULL,
                last_seen {real},
                view TEXT NOT NULL,
                updated_at {real} NOT NULL
            )""",
            "ALTER TABLE episodes ADD COLUMN replica TEXT",
        ),
    ),
)

LATEST = MIGRATIONS[-1].version


class SchemaError(ValueError):
    """The database's schema cannot be used by this edge (newer than it knows)."""


def _ddl(backend: Backend, statement: str) -> str:
    return statement.format(**backend.types)


def schema_version(conn: Any) -> int:
    """The database's applied version (0: none, or no ``schema_version`` table yet)."""
    try:
        row = conn.execute("SELECT MAX(version) FROM schema_version").fetchone()
    except Exception:
        return 0
    return int(row[0]) if row and row[0] is not None else 0


def migrate(
    conn: Any,
    backend: Backend,
    *,
    target: int | None = None,
    migrations: tuple[Migration, ...] = MIGRATIONS,
) -> list[int]:
    """Apply every migration newer than the database's version up to ``target`` (default: the
    latest) and return the versions applied (empty when up to date). ``SchemaError`` if the
    database is at a version this code does not have."""
    latest = migrations[-1].version if migrations else 0
    goal = latest if target is None else target
    backend.begin(conn)
    try:
        backend.lock_migrations(conn)
        conn.execute(
            _ddl(
                backend,
                "CREATE TABLE IF NOT EXISTS schema_version (version {int} PRIMARY KEY, "
                "description TEXT NOT NULL, applied_at {real} NOT NULL)",
            )
        )
        row = conn.execute("SELECT MAX(version) FROM schema_version").fetchone()
        current = int(row[0]) if row and row[0] is not None else 0
        if current > latest:
            raise SchemaError(
                f"the store's schema is at version {current}, newer than this edge knows "
                f"({latest}): run the newer ugvedge release, or restore a backup"
            )
        applied: list[int] = []
        for m in migrations:
            if current < m.version <= goal:
                for statement in m.statements:
                    conn.execute(_ddl(backend, statement))
                conn.execute(
                    backend.sql(
                        "INSERT INTO schema_version (version, description, applied_at) "
                        "VALUES (?, ?, ?)"
                    ),
                    (m.version, m.description, time.time()),
                )
                applied.append(m.version)
        conn.execute("COMMIT")
    except BaseException:
        with contextlib.suppress(Exception):  # a dead connection has nothing to roll back
            conn.execute("ROLLBACK")
        raise
    return applied
