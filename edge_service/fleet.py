"""/v1/pairs for a fleet: every edge replica answers for every pair when they share a store.

``/v1/stats`` and ``/v1/episodes`` read the store, so on a shared (PostgreSQL) store they
already cover every replica. A pair's *live* state does not live there: its sessions, streams,
pending slot, next k and running episode sums exist only in the memory of the replica that
serves it, on the slot path, where nothing may wait for a database. So each replica publishes
its pairs' views (exactly what its own /v1/pairs shows) into the store's ``pair_views`` table
every ``edge.store_flush_s``, through the store's writer thread, and reads every replica's back
in the same round trip. ``/v1/pairs`` on any replica is then its own pairs, live, plus the
other replicas' pairs as they last published them (at most about two intervals old).

Which replica a pair belongs to: the one that received its newest frame (``last_seen``, wall
clock), both in the table (another replica's older view of the pair does not overwrite the
row) and here (a replica that still holds an old, disconnected state of a pair that moved shows
the new replica's view of it). A row not refreshed for ``STALE_INTERVALS`` intervals belongs to
a replica that stopped publishing (it died, or lost the store): the pair is shown with its
last published counters but no session, no stream and no pending slot, since those went with
that replica.

Strategy switches: ``PUT /v1/pairs/{id}/strategy`` on any replica stores the spec; each replica
adopts the specs that changed in the store at its next sync, so the replica serving the pair
uses it from about one interval later, and a pair that moves keeps its strategy.

Aborts of pairs that moved: when the proxy takes a replica that is still alive out of its
healthy set (probes timing out, a partition), it ends that replica's streams and the pairs go
on at another replica, where the world reports their episodes. The replica they left still
sees its UGVs as lost and, ``edge.ugv_lost_abort_s`` later, would store the episode as
aborted: counted twice. So before storing an abort the service asks ``served_elsewhere``: a
fresh sync, then whether another replica, still publishing, received a newer frame of the pair
than this one; if so the abort is not stored.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import json
import logging
import time
from typing import TYPE_CHECKING, Any

from edge_service.store import FleetSnapshot, PairViewRow

if TYPE_CHECKING:
    from edge_service.service import EdgeService

log = logging.getLogger(__name__)

STALE_INTERVALS = 3  # a replica's rows older than this many sync intervals: it stopped
_VIEWS_PER_TURN = 64  # pair views built per event-loop turn while publishing


def _seen(last_seen: float | None) -> float:
    return -1.0 if last_seen is None else last_seen


class FleetPairs:
    """Publishes this replica's pairs and merges every replica's into one /v1/pairs view."""

    def __init__(self, service: EdgeService, *, interval_s: float, replica: str) -> None:
        self.service = service
        self.interval_s = float(interval_s)
        self.replica = replica
        self.snapshot: FleetSnapshot | None = None
        self._strategy_seen: dict[str, float] = {}  # pair -> updated_at of the spec adopted
        self._task: asyncio.Task[None] | None = None
        self._failing = False

    @property
    def stale_after_s(self) -> float:
        return STALE_INTERVALS * self.interval_s

    async def start(self) -> None:
        """First sync now (a replica that just started lists the fleet at once), then every
        interval in the background."""
        await self.sync()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="edge-fleet")
        self.service.served_elsewhere = self.served_elsewhere

    async def stop(self) -> None:
        self.service.served_elsewhere = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self.interval_s)
            try:
                await self.sync()
            except Exception as exc:  # the store is down: keep serving, show the last snapshot
                if not self._failing:
                    log.warning("fleet view not published (store: %s); retrying", exc)
                self._failing = True
            else:
                if self._failing:
                    log.info("fleet view published again")
                self._failing = False

    async def sync(self) -> None:
        """Publish this replica's pair views, read back every replica's, adopt changed
        strategies."""
        views: list[tuple[str, float | None, str]] = []
        for i, p in enumerate(list(self.service.pairs.pairs.values())):
            views.append((p.pair_id, p.last_seen, json.dumps(self.service.pair_view(p))))
            if i % _VIEWS_PER_TURN == _VIEWS_PER_TURN - 1:
                await asyncio.sleep(0)  # a few hundred pairs must not hold up a slot
        snap = await self.service.store.publish_pairs(views)
        self.snapshot = snap
        for pair_id, (spec, updated_at) in snap.strategies.items():
            if self._strategy_seen.get(pair_id) != updated_at:
                self._strategy_seen[pair_id] = updated_at
                self.service.adopt_strategy(pair_id, spec)

    async def served_elsewhere(self, pair_id: str, last_seen: float | None) -> str | None:
        """The replica that received a newer frame of ``pair_id`` than this one's last
        (``last_seen``, wall clock) and is still publishing, read fresh from the store; None if
        there is none, or if the store cannot be read (then the caller does what a lone replica
        does)."""
        try:
            await self.sync()
        except Exception as exc:  # the store is down: no fleet view to decide by
            log.warning("fleet view not read for pair %s (store: %s)", pair_id, exc)
            return None
        now = time.time()
        for row in self.snapshot.views if self.snapshot is not None else ():
            if (
                row.pair_id == pair_id
                and row.replica != self.replica
                and _seen(row.last_seen) > _seen(last_seen)
                and now - row.updated_at <= self.stale_after_s
            ):
                return row.replica
        return None

    # -- views ---------------------------------------------------------------------------------
    def views(self) -> list[dict[str, Any]]:
        """Every pair of the fleet, by pair id: this replica's live, the others' published."""
        out: dict[str, dict[str, Any]] = {}
        local_seen: dict[str, float | None] = {}
        for pair_id, p in self.service.pairs.pairs.items():
            out[pair_id] = self.service.pair_view(p)
            local_seen[pair_id] = p.last_seen
        now = time.time()
        for row in self.snapshot.views if self.snapshot is not None else ():
            if row.pair_id in local_seen:
                if row.replica == self.replica:
                    continue  # this replica's own row: the live view above is newer
                if _seen(row.last_seen) <= _seen(local_seen[row.pair_id]):
                    continue  # this replica saw the pair last: it is (or was last) here
            out[row.pair_id] = self._published(row, now)
        return [out[k] for k in sorted(out)]

    def view(self, pair_id: str) -> dict[str, Any] | None:
        """One pair's view as ``views`` shows it; None if no replica knows it."""
        return next((v for v in self.views() if v["pair_id"] == pair_id), None)

    def _published(self, row: PairViewRow, now: float) -> dict[str, Any]:
        if now - row.updated_at <= self.stale_after_s:
            return row.view
        view = copy.deepcopy(row.view)  # its replica stopped publishing: no live state
        for role in view.get("roles", {}).values():
            role["joined"] = False
            role["connected"] = False
        view["pending_slot"] = None
        return view
