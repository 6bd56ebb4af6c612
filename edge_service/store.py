"""The edge's store of episodes, per-slot aggregates, per-pair strategies and (in a fleet) the
pairs each replica serves; SQLite (embedded default) or PostgreSQL (shared by replicas).

Writes never block the slot path: the event loop only adds to in-memory accumulators (a dict
update under an uncontended lock); a background writer thread swaps them out every
``flush_s`` and merges them into time buckets of ``bucket_s`` seconds in one transaction.
Episodes go through the same thread (their id comes back through an asyncio future). Reads open
their own connection and are meant to be called from a worker thread (``asyncio.to_thread``).
Everything needed by ``/v1/stats`` is in the database, so statistics survive a restart.

The logic is written once; ``edge_service.store_backends`` says how each database is reached
and spelled, ``edge_service.store_migrations`` how its schema is versioned. Several writers
(edge replicas sharing a PostgreSQL database, or processes sharing an SQLite file) neither lose
nor double-count: a bucket merge reads the row locked for update and writes the sum back, a
new bucket row is inserted with ``ON CONFLICT DO NOTHING`` and merged if another writer created
it first, and the retry check of an episode runs in the insert's transaction under a per-pair
lock. A failed flush (disk full, database down) puts its counts back for the next one, and the
writer reconnects when its connection is gone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_service.stats import (
    K_BINS,
    T_UP_BINS,
    k_percentile,
    t_up_bin,
    t_up_percentile,
    wilson_interval,
)
from edge_service.store_backends import Backend, backend_for
from edge_service.store_migrations import migrate

log = logging.getLogger(__name__)

EVENT_KINDS = ("late", "duplicate", "invalid", "out_of_order", "dropped_late")

_EPISODE_COLUMNS = (
    "id",
    "pair_id",
    "seed",
    "strategy",
    "weights",
    "policy_versions",
    "outcome",
    "reason",
    "slots",
    "edge_slots",
    "mean_k_front",
    "mean_k_rear",
    "mean_t_up_s",
    "sim_time_s",
    "started_at",
    "ended_at",
    "replica",
)
_SLOT_COLUMNS = (
    "pair_id, strategy, role, bucket_start, slots, k_sum, k_hist, t_up_count, t_up_sum, "
    "t_up_hist, late, duplicate, invalid, out_of_order, dropped_late"
)
_KEY_WHERE = "pair_id=? AND strategy=? AND role=? AND bucket_start=?"


class StoreUnavailable(OSError):
    """The store's database cannot be opened (a missing PostgreSQL server, an unwritable
    file): an edge does not start without its store."""


@dataclass
class EpisodeRecord:
    """One finished episode as the edge saw it plus the world's reported ground truth."""

    pair_id: str
    seed: int
    strategy: str
    weights: dict[str, float]
    policy_versions: dict[str, str]
    outcome: str
    reason: str
    slots: int
    edge_slots: int
    mean_k_front: float | None
    mean_k_rear: float | None
    mean_t_up_s: float | None
    sim_time_s: float
    started_at: float
    ended_at: float
    id: int | None = None
    replica: str | None = None  # the edge replica that stored it (set by the store)


@dataclass(frozen=True)
class PairViewRow:
    """One pair's /v1/pairs view as the replica that serves it last published it."""

    pair_id: str
    replica: str
    last_seen: float | None
    view: dict[str, Any]
    updated_at: float


@dataclass(frozen=True)
class FleetSnapshot:
    """What ``publish_pairs`` read back: every replica's pair views and the stored strategies
    (pair -> (spec, updated_at))."""

    views: list[PairViewRow]
    strategies: dict[str, tuple[str, float]]
    taken_at: float


@dataclass
class _Bucket:
    """Running sums of one (pair, strategy, role, time bucket)."""

    slots: int = 0
    k_sum: int = 0
    k_hist: list[int] = field(default_factory=lambda: [0] * K_BINS)
    t_up_count: int = 0
    t_up_sum: float = 0.0
    t_up_hist: list[int] = field(default_factory=lambda: [0] * T_UP_BINS)
    late: int = 0
    duplicate: int = 0
    invalid: int = 0
    out_of_order: int = 0
    dropped_late: int = 0


_Key = tuple[str, str, str, float]


class EdgeStore:
    """The edge's persistent statistics; see the module docstring for the threading model.

    ``location`` is an SQLite file path or a ``Backend`` (``backend_for`` builds one from
    settings). ``replica`` names this edge in the rows it writes (episodes, pair views)."""

    def __init__(
        self,
        location: str | Path | Backend,
        *,
        bucket_s: float = 60.0,
        flush_s: float = 0.5,
        replica: str = "",
    ) -> None:
        self.backend = location if isinstance(location, Backend) else backend_for(location)
        self.bucket_s = float(bucket_s)
        self.flush_s = float(flush_s)
        self.replica = replica
        self._lock = threading.Lock()
        self._buckets: dict[_Key, _Bucket] = {}
        self._requests: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._flush_failing = False  # writer thread only
        try:
            conn = self.backend.connect()
        except Exception as exc:  # sqlite3 / psycopg errors: one kind for the caller
            raise StoreUnavailable(
                f"cannot open the store {self.backend.describe()}: {exc}"
            ) from exc
        try:
            applied = migrate(conn, self.backend)
        finally:
            conn.close()
        if applied:
            log.info("store %s: schema migrations %s applied", self.backend.describe(), applied)

    @classmethod
    def from_settings(cls, settings: Any, *, replica: str = "") -> EdgeStore:
        """The store ``settings.paths`` names (``db_url`` if set, else the ``db_path`` file)."""
        return cls(
            backend_for(settings.paths.db_path, settings.paths.db_url),
            bucket_s=settings.edge.stats_bucket_s,
            flush_s=settings.edge.store_flush_s,
            replica=replica,
        )

    @property
    def shared(self) -> bool:
        """Several replicas are expected to write here (the fleet view is published)."""
        return self.backend.shared

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._writer, name="edge-store", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Flush what is pending and stop the writer thread."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._requests.put(("stop",))
            self._thread.join(timeout=10.0)
            self._thread = None
        else:  # never started: write synchronously
            conn = self.backend.connect()
            try:
                self._flush_buckets(conn)
            finally:
                conn.close()

    # -- hot path (event loop) -----------------------------------------------------------------
    def _bucket(self, pair_id: str, strategy: str, role: str) -> _Bucket:
        start = (time.time() // self.bucket_s) * self.bucket_s
        key = (pair_id, strategy, role, start)
        b = self._buckets.get(key)
        if b is None:
            b = self._buckets[key] = _Bucket()
        return b

    def record_slot(
        self, pair_id: str, strategy: str, role: str, k: int, t_up_s: float | None
    ) -> None:
        """One received frame that took part in a processed slot."""
        with self._lock:
            b = self._bucket(pair_id, strategy, role)
            b.slots += 1
            b.k_sum += k
            b.k_hist[k] += 1
            if t_up_s is not None:
                b.t_up_count += 1
                b.t_up_sum += t_up_s
                b.t_up_hist[t_up_bin(t_up_s)] += 1

    def record_event(self, pair_id: str, strategy: str, role: str, kind: str, n: int = 1) -> None:
        """Count a late / duplicate / invalid / out-of-order / dropped-late frame."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown frame event {kind!r}")
        with self._lock:
            b = self._bucket(pair_id, strategy, role)
            setattr(b, kind, getattr(b, kind) + n)

    async def add_episode(self, rec: EpisodeRecord, *, retry_check: bool) -> tuple[int, bool]:
        """Store an episode; returns (id, stored). With ``retry_check`` a report identical to the
        pair's last stored episode is taken for a client retry and not stored twice (whichever
        replica stored the first one)."""
        fut = self._future()
        self._requests.put(("episode", rec, retry_check, fut))
        return await fut

    async def flush(self) -> None:
        """Wait until everything recorded so far is in the database."""
        fut = self._future()
        self._requests.put(("flush", fut))
        await fut

    async def save_strategy(self, pair_id: str, spec: str) -> None:
        fut = self._future()
        self._requests.put(("strategy", pair_id, spec, fut))
        await fut

    async def publish_pairs(self, views: list[tuple[str, float | None, str]]) -> FleetSnapshot:
        """Store this replica's pair views ((pair_id, last_seen, view JSON) each) and read back
        every replica's, with the stored strategies. A pair's row belongs to the replica that
        saw its newest frame: another replica's older view of it does not overwrite it."""
        fut = self._future()
        self._requests.put(("publish", views, fut))
        return await fut

    def _future(self) -> asyncio.Future[Any]:
        if self._thread is None:
            raise RuntimeError("EdgeStore.start() was not called")
        return asyncio.get_running_loop().create_future()

    # -- writer thread -------------------------------------------------------------------------
    def _writer(self) -> None:
        conn: Any = None
        next_flush = time.monotonic() + self.flush_s
        down_since: float | None = None

        def use(fn: Callable[[Any], Any]) -> Any:
            """``fn(conn)`` on a live connection (made anew after the database went away)."""
            nonlocal conn, down_since
            if conn is None:
                conn = self.backend.connect()
                if down_since is not None:
                    log.warning(
                        "store %s reachable again after %.1f s",
                        self.backend.describe(),
                        time.monotonic() - down_since,
                    )
                    down_since = None
            try:
                return fn(conn)
            except Exception:
                if not self.backend.alive(conn):
                    with contextlib.suppress(Exception):
                        conn.close()
                    conn = None
                    if down_since is None:
                        down_since = time.monotonic()
                raise

        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    req = self._requests.get(timeout=timeout)
                except queue.Empty:
                    req = None
                if req is None or time.monotonic() >= next_flush:
                    self._safe(use, self._flush_buckets)
                    next_flush = time.monotonic() + self.flush_s
                if req is None:
                    continue
                if req[0] == "stop":
                    self._safe(use, self._flush_buckets)
                    self._drain_remaining(use)
                    return
                self._handle(use, req)
        finally:
            if conn is not None:
                conn.close()

    def _drain_remaining(self, use: Callable[[Callable[[Any], Any]], Any]) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if req[0] != "stop":
                self._handle(use, req)

    def _handle(self, use: Callable[[Callable[[Any], Any]], Any], req: tuple[Any, ...]) -> None:
        kind, fut = req[0], req[-1]
        try:
            if kind == "flush":
                result: Any = use(self._flush_buckets)
            elif kind == "episode":
                use(self._flush_buckets)
                result = use(lambda c: self._insert_episode(c, req[1], req[2]))
            elif kind == "strategy":
                result = use(lambda c: self._save_strategy(c, req[1], req[2]))
            elif kind == "publish":
                result = use(lambda c: self._publish(c, req[1]))
            else:  # pragma: no cover - programming error
                raise ValueError(f"unknown store request {kind!r}")
        except Exception as exc:  # report to the awaiting coroutine, keep the thread alive
            log.exception("store request %s failed", kind)
            _resolve(fut, exc=exc)
            return
        _resolve(fut, result=result)

    def _safe(self, use: Callable[[Callable[[Any], Any]], Any], fn: Any) -> None:
        try:
            use(fn)
        except Exception as exc:
            if self._flush_failing:  # one traceback per outage, not one per flush interval
                log.debug("store flush failed again: %s", exc)
            else:
                log.exception("store flush failed; will retry with every flush")
            self._flush_failing = True
        else:
            if self._flush_failing:
                log.warning("store flush succeeded again; the held-back counts are written")
            self._flush_failing = False

    @contextlib.contextmanager
    def _transaction(self, conn: Any) -> Iterator[None]:
        self.backend.begin(conn)
        try:
            yield
        except BaseException:
            with contextlib.suppress(Exception):  # a dead connection has nothing to roll back
                conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def _x(self, conn: Any, sql: str, args: Iterable[Any] = ()) -> Any:
        return conn.execute(self.backend.sql(sql), tuple(args))

    def _flush_buckets(self, conn: Any) -> None:
        with self._lock:
            buckets, self._buckets = self._buckets, {}
        if not buckets:
            return
        try:
            with self._transaction(conn):
                # one key order in every writer: two replicas merging overlapping keys (the ""
                # pair of invalid frames) lock their rows in the same order, never deadlock
                for key in sorted(buckets):
                    self._merge_bucket(conn, key, buckets[key])
                    # hand the GIL back between buckets: a flush of 200 pairs is ~12 ms of
                    # mostly GIL-holding work, and without this the event loop's thread gets
                    # the GIL only every switch interval (5 ms) meanwhile
                    time.sleep(0)
        except Exception:
            # Put the counts back so that a transient failure (disk full, locked, database
            # down) loses nothing: the failed transaction wrote nothing.
            with self._lock:
                for key, b in buckets.items():
                    cur = self._buckets.setdefault(key, _Bucket())
                    _add_into(cur, b)
            raise

    def _merge_bucket(self, conn: Any, key: _Key, b: _Bucket) -> None:
        k_hist = np.asarray(b.k_hist, dtype=np.int64)
        t_hist = np.asarray(b.t_up_hist, dtype=np.int64)
        counts = [b.late, b.duplicate, b.invalid, b.out_of_order, b.dropped_late]
        select = (
            "SELECT slots, k_sum, k_hist, t_up_count, t_up_sum, t_up_hist, late, duplicate, "
            f"invalid, out_of_order, dropped_late FROM slot_stats WHERE {_KEY_WHERE}"
            + self.backend.for_update
        )
        row = self._x(conn, select, key).fetchone()
        if row is None:
            cur = self._x(
                conn,
                f"INSERT INTO slot_stats ({_SLOT_COLUMNS}) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) "
                "ON CONFLICT (pair_id, strategy, role, bucket_start) DO NOTHING",
                (
                    *key,
                    b.slots,
                    b.k_sum,
                    k_hist.tobytes(),
                    b.t_up_count,
                    b.t_up_sum,
                    t_hist.tobytes(),
                    *counts,
                ),
            )
            if cur.rowcount == 1:
                return
            # another writer created the row since the SELECT: merge into it (locked now)
            row = self._x(conn, select, key).fetchone()
        k_hist += np.frombuffer(bytes(row[2]), dtype=np.int64)
        t_hist += np.frombuffer(bytes(row[5]), dtype=np.int64)
        self._x(
            conn,
            "UPDATE slot_stats SET slots=?, k_sum=?, k_hist=?, t_up_count=?, t_up_sum=?, "
            f"t_up_hist=?, late=?, duplicate=?, invalid=?, out_of_order=?, dropped_late=? "
            f"WHERE {_KEY_WHERE}",
            (
                row[0] + b.slots,
                row[1] + b.k_sum,
                k_hist.tobytes(),
                row[3] + b.t_up_count,
                row[4] + b.t_up_sum,
                t_hist.tobytes(),
                *(r + c for r, c in zip(row[6:11], counts, strict=True)),
                *key,
            ),
        )

    def _insert_episode(self, conn: Any, rec: EpisodeRecord, retry_check: bool) -> tuple[int, bool]:
        with self._transaction(conn):
            self.backend.lock_pair(conn, rec.pair_id)
            if retry_check:
                last = self._x(
                    conn,
                    "SELECT id, seed, outcome, reason, slots FROM episodes WHERE pair_id=? "
                    "ORDER BY id DESC LIMIT 1",
                    (rec.pair_id,),
                ).fetchone()
                if last is not None and tuple(last[1:]) == (
                    rec.seed,
                    rec.outcome,
                    rec.reason,
                    rec.slots,
                ):
                    return int(last[0]), False
            row = self._x(
                conn,
                "INSERT INTO episodes (pair_id, seed, strategy, weights, policy_versions, "
                "outcome, reason, slots, edge_slots, mean_k_front, mean_k_rear, mean_t_up_s, "
                "sim_time_s, started_at, ended_at, replica) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) RETURNING id",
                (
                    rec.pair_id,
                    rec.seed,
                    rec.strategy,
                    json.dumps(rec.weights, sort_keys=True),
                    json.dumps(rec.policy_versions, sort_keys=True),
                    rec.outcome,
                    rec.reason,
                    rec.slots,
                    rec.edge_slots,
                    rec.mean_k_front,
                    rec.mean_k_rear,
                    rec.mean_t_up_s,
                    rec.sim_time_s,
                    rec.started_at,
                    rec.ended_at,
                    self.replica or None,
                ),
            ).fetchone()
        return int(row[0]), True

    def _save_strategy(self, conn: Any, pair_id: str, spec: str) -> None:
        with self._transaction(conn):
            self._x(
                conn,
                "INSERT INTO pair_strategies (pair_id, strategy, updated_at) VALUES (?, ?, ?) "
                "ON CONFLICT (pair_id) DO UPDATE SET strategy=excluded.strategy, "
                "updated_at=excluded.updated_at",
                (pair_id, spec, time.time()),
            )

    def _publish(self, conn: Any, views: list[tuple[str, float | None, str]]) -> FleetSnapshot:
        now = time.time()
        if views:
            with self._transaction(conn):
                for pair_id, last_seen, view in sorted(views, key=lambda v: v[0]):
                    self._x(
                        conn,
                        "INSERT INTO pair_views (pair_id, replica, last_seen, view, updated_at) "
                        "VALUES (?, ?, ?, ?, ?) ON CONFLICT (pair_id) DO UPDATE SET "
                        "replica=excluded.replica, last_seen=excluded.last_seen, "
                        "view=excluded.view, updated_at=excluded.updated_at "
                        "WHERE pair_views.replica = excluded.replica "
                        "OR COALESCE(excluded.last_seen, -1.0) > "
                        "COALESCE(pair_views.last_seen, -1.0)",
                        (pair_id, self.replica, last_seen, view, now),
                    )
        rows = self._x(
            conn, "SELECT pair_id, replica, last_seen, view, updated_at FROM pair_views"
        ).fetchall()
        strategies = self._x(
            conn, "SELECT pair_id, strategy, updated_at FROM pair_strategies"
        ).fetchall()
        return FleetSnapshot(
            views=[
                PairViewRow(
                    str(p), str(r), None if s is None else float(s), json.loads(v), float(u)
                )
                for p, r, s, v, u in rows
            ],
            strategies={str(p): (str(s), float(u)) for p, s, u in strategies},
            taken_at=now,
        )

    # -- reads (call from a worker thread) -----------------------------------------------------
    @contextlib.contextmanager
    def _reader(self) -> Iterator[Any]:
        conn = self.backend.connect()
        try:
            yield conn
        finally:
            conn.close()

    def load_strategies(self) -> dict[str, str]:
        with self._reader() as conn:
            rows = self._x(conn, "SELECT pair_id, strategy FROM pair_strategies").fetchall()
        return {str(p): str(s) for p, s in rows}

    def episodes(self, pair_id: str | None = None, limit: int = 50) -> list[EpisodeRecord]:
        sql = f"SELECT {', '.join(_EPISODE_COLUMNS)} FROM episodes"
        args: list[Any] = []
        if pair_id is not None:
            sql += " WHERE pair_id=?"
            args.append(pair_id)
        sql += " ORDER BY id DESC LIMIT ?"
        args.append(int(limit))
        with self._reader() as conn:
            rows = self._x(conn, sql, args).fetchall()
        return [_episode_from_row(r) for r in rows]

    def stats(
        self, pair_id: str | None = None, strategy: str | None = None, since: float | None = None
    ) -> dict[str, Any]:
        """Aggregate statistics over the database (every replica's, when it is shared; call
        ``flush`` first for this replica's up-to-the-moment ones).

        ``since`` (unix seconds) filters episodes by end time and slot aggregates by bucket
        (bucket granularity: a bucket counts when it overlaps the window)."""
        where, args = _filters(pair_id, strategy)
        with self._reader() as conn:
            ep_where, ep_args = list(where), list(args)
            if since is not None:
                ep_where.append("ended_at >= ?")
                ep_args.append(float(since))
            rows = self._x(
                conn,
                "SELECT outcome, reason, COUNT(*) FROM episodes"
                + _where_sql(ep_where)
                + " GROUP BY outcome, reason",
                ep_args,
            ).fetchall()
            sl_where, sl_args = list(where), list(args)
            if since is not None:
                sl_where.append("bucket_start + ? > ?")
                sl_args.extend([self.bucket_s, float(since)])
            slot_rows = self._x(
                conn,
                "SELECT role, slots, k_sum, k_hist, t_up_count, t_up_sum, t_up_hist, late, "
                "duplicate, invalid, out_of_order, dropped_late FROM slot_stats"
                + _where_sql(sl_where),
                sl_args,
            ).fetchall()
        return _summarize(rows, slot_rows)


def _resolve(fut: asyncio.Future[Any], *, result: Any = None, exc: BaseException | None = None):
    loop = fut.get_loop()

    def _set() -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(result)

    with contextlib.suppress(RuntimeError):  # loop closed: nobody is waiting any more
        loop.call_soon_threadsafe(_set)


def _add_into(dst: _Bucket, src: _Bucket) -> None:
    for name in ("slots", "k_sum", "t_up_count", "t_up_sum", *EVENT_KINDS):
        setattr(dst, name, getattr(dst, name) + getattr(src, name))
    dst.k_hist = [a + b for a, b in zip(dst.k_hist, src.k_hist, strict=True)]
    dst.t_up_hist = [a + b for a, b in zip(dst.t_up_hist, src.t_up_hist, strict=True)]


def _filters(pair_id: str | None, strategy: str | None) -> tuple[list[str], list[Any]]:
    where: list[str] = []
    args: list[Any] = []
    if pair_id is not None:
        where.append("pair_id = ?")
        args.append(pair_id)
    if strategy is not None:
        where.append("strategy = ?")
        args.append(strategy)
    return where, args


def _where_sql(where: Iterable[str]) -> str:
    w = list(where)
    return (" WHERE " + " AND ".join(w)) if w else ""


def _episode_from_row(r: tuple[Any, ...]) -> EpisodeRecord:
    d = dict(zip(_EPISODE_COLUMNS, r, strict=True))
    d["weights"] = json.loads(d["weights"])
    d["policy_versions"] = json.loads(d["policy_versions"])
    return EpisodeRecord(**d)


def _summarize(ep_rows: list[tuple[Any, ...]], slot_rows: list[tuple[Any, ...]]) -> dict[str, Any]:
    # aborted episodes (a UGV was lost, the world never reported an outcome) are not task
    # outcomes: counted apart, outside the success rate
    aborted: dict[str, int] = {}
    for outcome, reason, n in ep_rows:
        if outcome == "aborted":
            aborted[reason] = aborted.get(reason, 0) + int(n)
    ep_rows = [r for r in ep_rows if r[0] != "aborted"]
    episodes = sum(int(n) for _, _, n in ep_rows)
    successes = sum(int(n) for outcome, _, n in ep_rows if outcome == "success")
    reasons: dict[str, int] = {}
    for outcome, reason, n in ep_rows:
        if outcome != "success":
            reasons[reason] = reasons.get(reason, 0) + int(n)
    lo, hi = wilson_interval(successes, episodes)
    per_role: dict[str, dict[str, Any]] = {}
    frames = dict.fromkeys(EVENT_KINDS, 0)
    t_count, t_sum = 0, 0.0
    t_hist = np.zeros(T_UP_BINS, dtype=np.int64)
    for row in slot_rows:
        role = row[0]
        for name, v in zip(EVENT_KINDS, row[7:12], strict=True):
            frames[name] += int(v)
        if role not in ("front", "rear"):
            continue  # invalid frames from unknown sessions
        acc = per_role.setdefault(
            role, {"slots": 0, "k_sum": 0, "k_hist": np.zeros(K_BINS, dtype=np.int64)}
        )
        acc["slots"] += int(row[1])
        acc["k_sum"] += int(row[2])
        acc["k_hist"] += np.frombuffer(row[3], dtype=np.int64)
        t_count += int(row[4])
        t_sum += float(row[5])
        t_hist += np.frombuffer(row[6], dtype=np.int64)
    k_stats: dict[str, dict[str, Any]] = {}
    for role in ("front", "rear"):
        acc = per_role.get(role)  # type: ignore[assignment]
        if acc is None or acc["slots"] == 0:
            k_stats[role] = {"frames": 0, "mean": None, "p50": None, "p95": None, "histogram": {}}
            continue
        h = acc["k_hist"]
        k_stats[role] = {
            "frames": int(acc["slots"]),
            "mean": acc["k_sum"] / acc["slots"],
            "p50": k_percentile(h, 0.5),
            "p95": k_percentile(h, 0.95),
            "histogram": {str(k): int(c) for k, c in enumerate(h) if c},
        }
    return {
        "episodes": episodes,
        "successes": successes,
        "success_rate": (successes / episodes) if episodes else None,
        "success_rate_ci95": [lo, hi],
        "failure_reasons": reasons,
        "aborted": sum(aborted.values()),
        "aborted_reasons": aborted,
        "k": k_stats,
        "t_up_s": {
            "frames": t_count,
            "mean": (t_sum / t_count) if t_count else None,
            "p95": t_up_percentile(t_hist, 0.95),
        },
        "frames": frames,
    }


def episode_dict(rec: EpisodeRecord) -> dict[str, Any]:
    return asdict(rec)
