"""Routing by pair over several edge replicas: rendezvous hashing, health probes, failover.

Why in the proxy: a pair's slot needs both UGVs' frames in one edge process (sessions and pair
state live in its memory), and the proxy already knows, for every call, the pair it belongs to:
Join and ReportEpisode carry ``pair_id`` in the request, a Control stream names it in its
binding (``ugvedge.frames.StreamBinding``).

- **Placement.** A pair goes to the replica with the highest rendezvous (highest-random-weight)
  score ``hrw_score(replica id, pair id)``, the first 8 bytes of BLAKE2b over both, among the
  healthy replicas. The hash is the same in every process and after every restart (Python's
  ``hash`` is salted per process), so proxies with one replica list and one health view agree,
  and a replica that leaves moves only its own pairs: every other pair's highest score is still
  there. A replica's id is its target as configured (``edge-0.edge-replicas:50051``), stable
  over restarts.
- **Sticky.** A placement is kept while its replica stays healthy, even where hashing would now
  choose another replica (one back from a failure, or one added): moving a live pair stops its
  UGVs and splits its episode over two replicas. A pair with no call through the proxy for
  ``service.proxy_pair_forget_s`` is placed afresh at its next call.
- **Health.** With two or more replicas each one is probed every
  ``service.proxy_health_interval_s`` with the standard gRPC health check of
  ``ugvedge.v1.EdgeOffload`` (what the edges serve and the Kubernetes probes ask), within
  ``service.proxy_health_timeout_s``. SERVING is a success; anything else (NOT_SERVING while an
  edge drains, unreachable, no answer in time) a failure. ``service.proxy_health_failures``
  failures in a row take a replica out of the healthy set, one success puts it back; a
  replica's first probe (at start, or when it joins the list) decides at once. A lone replica
  is not probed: there is nowhere else to send its pairs, so it is routed to as before routing
  existed.
- **Failover.** A replica that leaves the healthy set, or the list, loses its placements, and
  every call routed to it that is still open (Control streams; Join and ReportEpisode in
  flight) is ended with UNAVAILABLE. Its UGVs fail safe, back off and Join again; the Join
  lands on the healthy replica hashing picks, which starts them as new sessions. When no
  replica is healthy, pairs are placed over all of them (not stickily): each call then fails or
  succeeds as its channel finds the replica.

The replica list is ``service.edge_targets`` (default: the one ``edge_host:edge_port``), or the
file ``service.edge_targets_file``, re-read whenever it changes (checked once per probe
interval), so a Kubernetes ConfigMap edit reaches a running proxy. Everything runs on the
proxy's event loop: ``route`` and ``track`` do not await, so a call is routed and registered in
one step that no probe result can come between.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ugvedge.config import Settings
from ugvedge.tls import aio_channel
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.metrics import ProxyMetrics

log = logging.getLogger(__name__)

SERVICE_NAME = edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"].full_name
_SERVING = health_pb2.HealthCheckResponse.SERVING


def hrw_score(replica_id: str, pair_id: str) -> int:
    """The rendezvous weight of ``pair_id`` on ``replica_id``: BLAKE2b-64 of both, as an
    unsigned integer. NUL separates the two (no host name or target contains it), so no two
    different (replica, pair) combinations hash the same bytes."""
    digest = hashlib.blake2b(f"{replica_id}\x00{pair_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def rendezvous(pair_id: str, replica_ids: Iterable[str]) -> str:
    """The replica of ``replica_ids`` that ``pair_id`` goes to: the highest weight (ties, which
    a 64-bit hash makes vanishingly rare, go to the larger id, so every proxy agrees)."""
    return max(replica_ids, key=lambda r: (hrw_score(r, pair_id), r))


def parse_targets(text: str, source: str) -> list[str]:
    """``host:port`` targets, one per line (``#`` starts a comment, blank lines skipped),
    duplicates dropped; ValueError naming ``source`` for a line that is not ``host:port``."""
    out: list[str] = []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        _check_target(line, f"{source} line {n}")
        if line not in out:
            out.append(line)
    return out


def _check_target(target: str, where: str) -> None:
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) <= 65535 or " " in target:
        raise ValueError(f"{where}: {target!r} is not host:port")


def configured_targets(settings: Settings) -> list[str]:
    """The replica list the settings name: the file, else ``edge_targets``, else the one edge
    at ``edge_host:edge_port``. ValueError for an unreadable file or a malformed target."""
    s = settings.service
    if s.edge_targets_file is not None:
        path = Path(s.edge_targets_file)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"cannot read service.edge_targets_file {path}: {exc}") from exc
        targets = parse_targets(text, str(path))
        if not targets:
            raise ValueError(f"service.edge_targets_file {path} names no edge replica")
        return targets
    if s.edge_targets:
        out: list[str] = []
        for t in s.edge_targets:
            _check_target(t.strip(), "service.edge_targets")
            if t.strip() not in out:
                out.append(t.strip())
        return out
    return [f"{s.edge_host}:{s.edge_port}"]


class RoutedCall:
    """One call the router sent to ``replica`` and that is still open. ``end(why)`` is how the
    router stops it when the replica leaves the healthy set; ``ended`` says why it did."""

    __slots__ = ("_on_end", "ended", "pair_id", "replica")

    def __init__(self, replica: Replica, pair_id: str, on_end: Callable[[str], None]) -> None:
        self.replica = replica
        self.pair_id = pair_id
        self._on_end = on_end
        self.ended: str | None = None

    def end(self, why: str) -> None:
        if self.ended is None:
            self.ended = why
            self._on_end(why)


@dataclass(eq=False)
class Replica:
    """One edge replica: its channel (shared by every call routed to it and its probes) and
    what the probes found."""

    target: str
    channel: grpc.aio.Channel
    stub: edge_pb2_grpc.EdgeOffloadStub
    health: health_pb2_grpc.HealthStub
    healthy: bool | None = None  # None: not probed yet (never routed to while another is healthy)
    failures: int = 0  # failed probes in a row
    calls: set[RoutedCall] = field(default_factory=set)


class ReplicaRouter:
    """Places pairs on edge replicas, probes the replicas, ends the calls of one that fails.

    ``targets`` overrides the settings' list (tests, the benchmark's sink); ``options`` are the
    upstream channel options (limits, keepalive)."""

    def __init__(
        self,
        settings: Settings,
        targets: Sequence[str] | None = None,
        *,
        options: Sequence[tuple[str, Any]] = (),
        metrics: ProxyMetrics | None = None,
    ) -> None:
        s = settings.service
        self.settings = settings
        self.interval_s = float(s.proxy_health_interval_s)
        self.timeout_s = float(s.proxy_health_timeout_s)
        self.failures_to_fail = int(s.proxy_health_failures)
        self.forget_s = float(s.proxy_pair_forget_s)
        # a replica back after a failure must be reachable at the next probe, not after gRPC's
        # reconnect backoff (up to 120 s by default)
        backoff_ms = max(100, int(self.interval_s * 1000))
        self.options = [
            *options,
            ("grpc.initial_reconnect_backoff_ms", min(100, backoff_ms)),
            ("grpc.max_reconnect_backoff_ms", backoff_ms),
        ]
        self.metrics = metrics
        self.targets_file = None if targets is not None else s.edge_targets_file
        # stamped before it is read: a change after this is seen at the first reload
        self._file_seen = None if self.targets_file is None else _stamp(Path(self.targets_file))
        self._initial = list(targets) if targets is not None else configured_targets(settings)
        if not self._initial:
            raise ValueError("the proxy needs at least one edge replica")
        self._file_error = ""
        self.replicas: dict[str, Replica] = {}
        self._placed: dict[str, Replica] = {}
        self._open: dict[str, int] = {}  # pair -> its calls open now
        self._last_call: dict[str, float] = {}  # pair -> monotonic end of its latest call
        self._task: asyncio.Task[None] | None = None
        self._closing: set[asyncio.Task[None]] = set()

    # -- lifecycle ---------------------------------------------------------------------------
    async def start(self) -> None:
        """Open the replicas' channels, probe them once (so that routing starts from their real
        health), then probe in the background."""
        self._set_targets(self._initial)
        if self.probing:
            await self._probe_round()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="proxy-replicas")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for r in self.replicas.values():
            await r.channel.close()
        for t in list(self._closing):
            with contextlib.suppress(Exception):
                await t

    @property
    def probing(self) -> bool:
        return len(self.replicas) > 1

    @property
    def targets(self) -> list[str]:
        return list(self.replicas)

    def healthy_targets(self) -> list[str]:
        return [t for t, r in self.replicas.items() if r.healthy]

    def placement(self, pair_id: str) -> str | None:
        """The replica ``pair_id`` is held on now (None: it is placed at its next call)."""
        r = self._placed.get(pair_id)
        return r.target if r is not None else None

    # -- routing -----------------------------------------------------------------------------
    def route(self, pair_id: str) -> Replica:
        """The replica for a call of ``pair_id``: its sticky placement while that replica is
        healthy, else the highest rendezvous weight among the healthy replicas (all of them
        when none is healthy)."""
        r = self._placed.get(pair_id)
        if r is not None and r.healthy and self.replicas.get(r.target) is r:
            return r
        pool = [x for x in self.replicas.values() if x.healthy] or list(self.replicas.values())
        chosen = self.replicas[rendezvous(pair_id, (x.target for x in pool))]
        if chosen.healthy:
            if r is not None and r is not chosen:
                log.info("pair %s placed on %s (was %s)", pair_id, chosen.target, r.target)
            self._placed[pair_id] = chosen
        return chosen

    @contextlib.contextmanager
    def track(
        self, replica: Replica, pair_id: str, on_end: Callable[[str], None]
    ) -> Iterator[RoutedCall]:
        """Register a call routed to ``replica`` for as long as the block runs: if the replica
        fails meanwhile, ``on_end(why)`` is called (once) to stop it."""
        call = RoutedCall(replica, pair_id, on_end)
        replica.calls.add(call)
        self._open[pair_id] = self._open.get(pair_id, 0) + 1
        try:
            yield call
        finally:
            replica.calls.discard(call)
            left = self._open.get(pair_id, 1) - 1
            if left:
                self._open[pair_id] = left
            else:
                self._open.pop(pair_id, None)
            self._last_call[pair_id] = time.monotonic()

    # -- health ------------------------------------------------------------------------------
    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while True:
            next_at = max(next_at + self.interval_s, loop.time())
            await asyncio.sleep(next_at - loop.time())
            try:
                self._reload()
                if self.probing:
                    await self._probe_round()
                self._forget_idle()
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug here must not stop the probes of every later round
                log.exception("replica router round failed")

    async def _probe_round(self) -> None:
        """Probe every replica at once; each probe ends within the timeout (<= the interval)."""
        await asyncio.gather(*(self._probe(r) for r in list(self.replicas.values())))

    async def _probe(self, r: Replica) -> None:
        try:
            reply = await r.health.Check(
                health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=self.timeout_s
            )
            ok = reply.status == _SERVING
            why = "health " + health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
        except grpc.aio.AioRpcError as exc:
            ok, why = False, f"health check {exc.code().name}"
        except grpc.aio.UsageError as exc:  # the channel was closed under the probe
            ok, why = False, f"health check: {exc}"
        if self.replicas.get(r.target) is r:  # not removed from the list meanwhile
            self._record(r, ok, why)

    def _record(self, r: Replica, ok: bool, why: str) -> None:
        if ok:
            r.failures = 0
            if r.healthy is not True:
                log.info("edge replica %s is healthy%s", r.target,
                         "" if r.healthy is None else " again")  # fmt: skip
                r.healthy = True
                self._gauge(r)
            return
        r.failures += 1
        if r.healthy is None or (r.healthy and r.failures >= self.failures_to_fail):
            r.healthy = False
            self._gauge(r)
            log.warning("edge replica %s is unhealthy (%s, %d failed probe(s) in a row)",
                        r.target, why, r.failures)  # fmt: skip
            self._lose(r, f"edge replica {r.target} is unhealthy ({why})")

    def _lose(self, r: Replica, why: str) -> None:
        """``r`` can no longer serve: forget its placements, end its open calls."""
        for pair_id in [p for p, placed in self._placed.items() if placed is r]:
            del self._placed[pair_id]
        calls = list(r.calls)
        for c in calls:
            c.end(why)
        if calls:
            log.warning("%s: %d open call(s) ended, their pairs go to the healthy replicas",
                        why, len(calls))  # fmt: skip
            if self.metrics is not None:
                self.metrics.replica_evicted_calls.labels(r.target).inc(len(calls))

    def _gauge(self, r: Replica) -> None:
        if self.metrics is not None:
            self.metrics.replica_healthy.labels(r.target).set(1.0 if r.healthy else 0.0)

    def _forget_idle(self) -> None:
        cutoff = time.monotonic() - self.forget_s
        for pair_id, t in list(self._last_call.items()):
            if t < cutoff and pair_id not in self._open:
                del self._last_call[pair_id]
                self._placed.pop(pair_id, None)

    # -- the replica list --------------------------------------------------------------------
    def _set_targets(self, targets: Sequence[str]) -> None:
        for target in [t for t in self.replicas if t not in targets]:
            r = self.replicas.pop(target)
            log.warning("edge replica %s removed from the replica list", target)
            self._lose(r, f"edge replica {target} was removed from the replica list")
            if self.metrics is not None:
                self.metrics.replica_healthy.remove(target)
            task = asyncio.get_running_loop().create_task(r.channel.close())
            self._closing.add(task)
            task.add_done_callback(self._closing.discard)
        for target in targets:
            if target in self.replicas:
                continue
            channel = aio_channel(target, self.settings, list(self.options))
            self.replicas[target] = Replica(
                target,
                channel,
                edge_pb2_grpc.EdgeOffloadStub(channel),
                health_pb2_grpc.HealthStub(channel),
            )
        if len(self.replicas) == 1:  # alone: routed to whatever its health (nowhere else)
            (lone,) = self.replicas.values()
            lone.healthy, lone.failures = True, 0
        for r in self.replicas.values():
            if r.healthy is not None:
                self._gauge(r)

    def _reload(self) -> None:
        """Re-read the targets file if it changed; a file that cannot be read or parsed keeps
        the current list (logged once per change)."""
        if self.targets_file is None:
            return
        path = Path(self.targets_file)
        stamp = _stamp(path)
        if stamp == self._file_seen:
            return
        self._file_seen = stamp
        try:
            targets = parse_targets(path.read_text(), str(path))
            if not targets:
                raise ValueError(f"{path} names no edge replica")
        except (OSError, ValueError) as exc:
            if str(exc) != self._file_error:
                log.warning("replica list not reloaded, keeping %s: %s", self.targets, exc)
            self._file_error = str(exc)
            return
        self._file_error = ""
        if targets != self.targets:
            log.info("replica list changed: %s -> %s", self.targets, targets)
            self._set_targets(targets)


def _stamp(path: Path) -> tuple[int, int] | None:
    """What tells a changed file (mtime and size; ConfigMap volumes swap a symlink, which
    ``stat`` follows); None while it is missing."""
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size)
