"""SQLite (WAL) store of episodes, per-slot aggregates and per-pair strategies.

Writes never block the slot path: the event loop only adds to in-memory accumulators (a dict
update under an uncontended lock); a background writer thread swaps them out every
``flush_s`` and merges them into time buckets of ``bucket_s`` seconds in one transaction.
Episodes go through the same thread (their id comes back through an asyncio future). Reads open
their own connection (WAL lets them run beside the writer) and are meant to be called from a
worker thread (``asyncio.to_thread``). Everything needed by ``/v1/stats`` is in the file, so
statistics survive a restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Iterable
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

log = logging.getLogger(__name__)

EVENT_KINDS = ("late", "duplicate", "invalid", "out_of_order", "dropped_late")

_SCHEMA = """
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
    """The edge's persistent statistics; see the module docstring for the threading model."""

    def __init__(self, db_path: str | Path, *, bucket_s: float = 60.0, flush_s: float = 0.5):
        self.db_path = Path(db_path)
        self.bucket_s = float(bucket_s)
        self.flush_s = float(flush_s)
        self._lock = threading.Lock()
        self._buckets: dict[_Key, _Bucket] = {}
        self._requests: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as conn:
            conn.executescript(_SCHEMA)

    # -- lifecycle -----------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.db_path, timeout=10.0, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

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
            conn = self._connect()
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
        pair's last stored episode is taken for a client retry and not stored twice."""
        fut = self._future()
        self._requests.put(("episode", rec, retry_check, fut))
        return await fut

    async def flush(self) -> None:
        """Wait until everything recorded so far is in the file."""
        fut = self._future()
        self._requests.put(("flush", fut))
        await fut

    async def save_strategy(self, pair_id: str, spec: str) -> None:
        fut = self._future()
        self._requests.put(("strategy", pair_id, spec, fut))
        await fut

    def _future(self) -> asyncio.Future[Any]:
        if self._thread is None:
            raise RuntimeError("EdgeStore.start() was not called")
        return asyncio.get_running_loop().create_future()

    # -- writer thread -------------------------------------------------------------------------
    def _writer(self) -> None:
        conn = self._connect()
        next_flush = time.monotonic() + self.flush_s
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    req = self._requests.get(timeout=timeout)
                except queue.Empty:
                    req = None
                if req is None or time.monotonic() >= next_flush:
                    self._safe(conn, self._flush_buckets)
                    next_flush = time.monotonic() + self.flush_s
                if req is None:
                    continue
                kind = req[0]
                if kind == "stop":
                    self._safe(conn, self._flush_buckets)
                    self._drain_remaining(conn)
                    return
                self._handle(conn, req)
        finally:
            conn.close()

    def _drain_remaining(self, conn: sqlite3.Connection) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if req[0] != "stop":
                self._handle(conn, req)

    def _handle(self, conn: sqlite3.Connection, req: tuple[Any, ...]) -> None:
        kind, fut = req[0], req[-1]
        try:
            if kind == "flush":
                self._flush_buckets(conn)
                result: Any = None
            elif kind == "episode":
                self._flush_buckets(conn)
                result = self._insert_episode(conn, req[1], req[2])
            elif kind == "strategy":
                with conn:
                    conn.execute(
                        "INSERT INTO pair_strategies (pair_id, strategy, updated_at) "
                        "VALUES (?, ?, ?) ON CONFLICT(pair_id) DO UPDATE SET "
                        "strategy=excluded.strategy, updated_at=excluded.updated_at",
                        (req[1], req[2], time.time()),
                    )
                result = None
            else:  # pragma: no cover - programming error
                raise ValueError(f"unknown store request {kind!r}")
        except Exception as exc:  # report to the awaiting coroutine, keep the thread alive
            log.exception("store request %s failed", kind)
            _resolve(fut, exc=exc)
            return
        _resolve(fut, result=result)

    def _safe(self, conn: sqlite3.Connection, fn: Any) -> None:
        try:
            fn(conn)
        except Exception:
            log.exception("store flush failed; will retry with the next flush")

    def _flush_buckets(self, conn: sqlite3.Connection) -> None:
        with self._lock:
            buckets, self._buckets = self._buckets, {}
        if not buckets:
            return
        try:
            with conn:
                for key, b in buckets.items():
                    self._merge_bucket(conn, key, b)
                    # hand the GIL back between buckets: a flush of 200 pairs is ~12 ms of
                    # mostly GIL-holding work, and without this the event loop's thread gets
                    # the GIL only every switch interval (5 ms) meanwhile
                    time.sleep(0)
        except Exception:
            # Put the counts back so that a transient failure (disk full, locked) loses nothing.
            with self._lock:
                for key, b in buckets.items():
                    cur = self._buckets.setdefault(key, _Bucket())
                    _add_into(cur, b)
            raise

    def _merge_bucket(self, conn: sqlite3.Connection, key: _Key, b: _Bucket) -> None:
        row = conn.execute(
            "SELECT slots, k_sum, k_hist, t_up_count, t_up_sum, t_up_hist, late, duplicate, "
            "invalid, out_of_order, dropped_late FROM slot_stats "
            "WHERE pair_id=? AND strategy=? AND role=? AND bucket_start=?",
            key,
        ).fetchone()
        k_hist = np.asarray(b.k_hist, dtype=np.int64)
        t_hist = np.asarray(b.t_up_hist, dtype=np.int64)
        counts = [b.late, b.duplicate, b.invalid, b.out_of_order, b.dropped_late]
        if row is None:
            conn.execute(
                "INSERT INTO slot_stats VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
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
            return
        k_hist += np.frombuffer(row[2], dtype=np.int64)
        t_hist += np.frombuffer(row[5], dtype=np.int64)
        conn.execute(
            "UPDATE slot_stats SET slots=?, k_sum=?, k_hist=?, t_up_count=?, t_up_sum=?, "
            "t_up_hist=?, late=?, duplicate=?, invalid=?, out_of_order=?, dropped_late=? "
            "WHERE pair_id=? AND strategy=? AND role=? AND bucket_start=?",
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

    def _insert_episode(
        self, conn: sqlite3.Connection, rec: EpisodeRecord, retry_check: bool
    ) -> tuple[int, bool]:
        if retry_check:
            last = conn.execute(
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
        with conn:
            cur = conn.execute(
                "INSERT INTO episodes (pair_id, seed, strategy, weights, policy_versions, "
                "outcome, reason, slots, edge_slots, mean_k_front, mean_k_rear, mean_t_up_s, "
                "sim_time_s, started_at, ended_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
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
                ),
            )
        return int(cur.lastrowid or 0), True

    # -- reads (call from a worker thread) -----------------------------------------------------
    def load_strategies(self) -> dict[str, str]:
        with self._connect() as conn:
            return dict(conn.execute("SELECT pair_id, strategy FROM pair_strategies").fetchall())

    def episodes(self, pair_id: str | None = None, limit: int = 50) -> list[EpisodeRecord]:
        sql = "SELECT * FROM episodes"
        args: list[Any] = []
        if pair_id is not None:
            sql += " WHERE pair_id=?"
            args.append(pair_id)
        sql += " ORDER BY id DESC LIMIT ?"
        args.append(int(limit))
        conn = self._connect()
        try:
            conn.row_factory = sqlite3.Row
            return [_episode_from_row(r) for r in conn.execute(sql, args)]
        finally:
            conn.close()

    def stats(
        self, pair_id: str | None = None, strategy: str | None = None, since: float | None = None
    ) -> dict[str, Any]:
        """Aggregate statistics over the file (call ``flush`` first for up-to-the-moment ones).

        ``since`` (unix seconds) filters episodes by end time and slot aggregates by bucket
        (bucket granularity: a bucket counts when it overlaps the window)."""
        where, args = _filters(pair_id, strategy)
        conn = self._connect()
        try:
            ep_where, ep_args = list(where), list(args)
            if since is not None:
                ep_where.append("ended_at >= ?")
                ep_args.append(since)
            rows = conn.execute(
                "SELECT outcome, reason, COUNT(*) FROM episodes"
                + _where_sql(ep_where)
                + " GROUP BY outcome, reason",
                ep_args,
            ).fetchall()
            sl_where, sl_args = list(where), list(args)
            if since is not None:
                sl_where.append("bucket_start + ? > ?")
                sl_args.extend([self.bucket_s, since])
            slot_rows = conn.execute(
                "SELECT role, slots, k_sum, k_hist, t_up_count, t_up_sum, t_up_hist, late, "
                "duplicate, invalid, out_of_order, dropped_late FROM slot_stats"
                + _where_sql(sl_where),
                sl_args,
            ).fetchall()
        finally:
            conn.close()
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


def _episode_from_row(r: sqlite3.Row) -> EpisodeRecord:
    d = dict(r)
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
