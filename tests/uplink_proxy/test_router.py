"""Routing by pair over edge replicas (uplink_proxy/router.py), over real loopback gRPC: the proxy
in front of two recording upstreams that serve the standard health service, as the edges do.

What is checked: the rendezvous hash (BLAKE2b, stable, moves only a lost replica's pairs, spreads
pairs), every call of a pair (Join, Control, ReportEpisode) reaching the replica hashing picks,
a replica leaving the healthy set (NOT_SERVING, or its server gone) ending its open streams and
in-flight Joins with UNAVAILABLE within the probe bound while the other replica's streams go
on, pairs staying where they are placed when a replica comes back, the watched replica file,
and idle pairs being placed afresh.
"""

from __future__ import annotations

import asyncio
import hashlib
import secrets
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from ugvedge.config import Settings, load_settings
from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.router import configured_targets, hrw_score, parse_targets, rendezvous
from uplink_proxy.server import SERVICE_NAME, RunningProxy, start_proxy_server
from uplink_proxy.sink import RecordingSink

INTERVAL_S = 0.2
TIMEOUT_S = 0.2
FAILURES = 2
# a replica that stops answering is out of the healthy set within this (docs/SCALING.md)
DETECT_BOUND_S = FAILURES * INTERVAL_S + TIMEOUT_S


def settings(**service: Any) -> Settings:
    return load_settings(
        overrides={
            "service": {
                "proxy_health_interval_s": INTERVAL_S,
                "proxy_health_timeout_s": TIMEOUT_S,
                "proxy_health_failures": FAILURES,
                **service,
            }
        }
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class TaggedSink(RecordingSink):
    """A recording upstream that also records the pair of every Join and ReportEpisode, and
    whose Joins can be made to hang (an edge that accepted the call and stopped answering)."""

    def __init__(self) -> None:
        super().__init__()
        self.joins: list[str] = []
        self.reports: list[str] = []
        self.hang_joins = False

    async def Join(self, request: edge_pb2.JoinRequest, context: grpc.aio.ServicerContext):  # noqa: N802
        self.joins.append(request.pair_id)
        if self.hang_joins:
            await asyncio.Event().wait()
        return await super().Join(request, context)

    async def ReportEpisode(  # noqa: N802
        self, request: edge_pb2.EpisodeReport, context: grpc.aio.ServicerContext
    ):
        self.reports.append(request.pair_id)
        return await super().ReportEpisode(request, context)


class StallingHealth(health.aio.HealthServicer):
    """The standard health service, except that with ``stall`` set its checks never answer
    (an edge whose loop is stuck, or a partition that drops packets)."""

    stall = False

    async def Check(self, request: Any, context: grpc.aio.ServicerContext) -> Any:  # noqa: N802
        if self.stall:
            await asyncio.Event().wait()
        return await super().Check(request, context)


class Upstream:
    """One replica: a TaggedSink and the health service on a fixed loopback port, so that it
    can be stopped and started again at the same target."""

    def __init__(self) -> None:
        self.port = free_port()
        self.target = f"127.0.0.1:{self.port}"
        self.sink = TaggedSink()
        self.health: StallingHealth | None = None
        self.server: grpc.aio.Server | None = None

    async def start(self) -> Upstream:
        self.server = grpc.aio.server()
        edge_pb2_grpc.add_EdgeOffloadServicer_to_server(self.sink, self.server)
        self.health = StallingHealth()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        assert self.server.add_insecure_port(self.target) == self.port
        await self.server.start()
        await self.serving(True)
        return self

    async def serving(self, on: bool) -> None:
        assert self.health is not None
        r = health_pb2.HealthCheckResponse
        status = r.SERVING if on else r.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop(0)
            self.server = None


def binding(pair: str, role: str) -> StreamBinding:
    return StreamBinding(secrets.token_urlsafe(16), pair, role, "lsa", "v", "float32")


def frame(role: str, slot: int) -> edge_pb2.UplinkFrame:
    return build_uplink_frame(
        role=role,
        slot=slot,
        latent_z=np.linspace(-1, 1, 8, dtype=np.float32),
        dtype="float32",
        goal=(5.0, 0.2, -0.1) if role == "front" else None,
    )


def pairs_on(targets: list[str], target: str, n: int, prefix: str = "pair") -> list[str]:
    """``n`` pair ids that rendezvous hashing over ``targets`` puts on ``target``."""
    out = [p for p in (f"{prefix}-{i}" for i in range(10_000)) if rendezvous(p, targets) == target]
    return out[:n]


async def eventually(pred: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Seconds until ``pred()`` held (polled every 10 ms); fails after ``timeout_s``."""
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, what
        await asyncio.sleep(0.01)
    return time.monotonic() - t0


class Client:
    """A client of the proxy: Join, open a Control stream, exchange a frame, report."""

    def __init__(self, proxy: RunningProxy) -> None:
        self.channel = grpc.aio.insecure_channel(f"127.0.0.1:{proxy.port}")
        self.stub = edge_pb2_grpc.EdgeOffloadStub(self.channel)

    async def join(self, pair: str, role: str = "front", timeout: float = 5) -> Any:
        return await self.stub.Join(
            edge_pb2.JoinRequest(pair_id=pair, role=role_to_proto(role)), timeout=timeout
        )

    async def stream(self, pair: str, role: str = "front") -> Any:
        """An open Control stream that has had one frame answered."""
        call = self.stub.Control(metadata=binding(pair, role).metadata())
        await call.write(frame(role, 0))
        down = await asyncio.wait_for(call.read(), 5)
        assert down.slot == 0
        return call

    async def report(self, pair: str) -> Any:
        return await self.stub.ReportEpisode(
            edge_pb2.EpisodeReport(pair_id=pair, seed=1, outcome="success"), timeout=5
        )

    async def close(self) -> None:
        await self.channel.close()


async def with_proxy(
    s: Settings,
    n_upstreams: int,
    body: Callable[[RunningProxy, list[Upstream], Client], Awaitable[None]],
    **proxy_kw: Any,
) -> None:
    ups = [await Upstream().start() for _ in range(n_upstreams)]
    if "upstream_targets" not in proxy_kw:
        proxy_kw["upstream_targets"] = [u.target for u in ups]
    proxy = await start_proxy_server(s, host="127.0.0.1", port=0, serve_metrics=False, **proxy_kw)
    client = Client(proxy)
    try:
        await body(proxy, ups, client)
    finally:
        await client.close()
        await proxy.stop(0)
        for u in ups:
            await u.stop()


def run(coro: Awaitable[None]) -> None:
    asyncio.run(asyncio.wait_for(coro, timeout=60))  # type: ignore[arg-type]


# -- the hash ---------------------------------------------------------------------------------
def test_hrw_score_is_blake2b_of_replica_and_pair() -> None:
    expect = hashlib.blake2b(b"edge-0.edge-replicas:50051\x00pair-7", digest_size=8).digest()
    assert hrw_score("edge-0.edge-replicas:50051", "pair-7") == int.from_bytes(expect, "big")
    # not the same bytes for a different split of the same characters
    assert hrw_score("a:1", "2x") != hrw_score("a:12", "x")


def test_rendezvous_is_order_free_spreads_and_moves_only_the_lost_replicas_pairs() -> None:
    replicas = [f"edge-{i}.edge-replicas:50051" for i in range(3)]
    pairs = [f"pair-{i}" for i in range(600)]
    placed = {p: rendezvous(p, replicas) for p in pairs}
    assert placed == {p: rendezvous(p, list(reversed(replicas))) for p in pairs}
    counts = {r: sum(v == r for v in placed.values()) for r in replicas}
    assert all(150 <= n <= 250 for n in counts.values()), counts  # 200 each expected
    lost = replicas[1]
    after = {p: rendezvous(p, [r for r in replicas if r != lost]) for p in pairs}
    moved = {p for p in pairs if after[p] != placed[p]}
    assert moved == {p for p in pairs if placed[p] == lost}


def test_replica_lists_from_settings_and_files(tmp_path: Path) -> None:
    assert configured_targets(settings()) == ["127.0.0.1:50051"]  # the one edge, as before
    s = settings(edge_targets=["a:1", "b:2", "a:1"])
    assert configured_targets(s) == ["a:1", "b:2"]
    f = tmp_path / "replicas"
    f.write_text("# the fleet\nedge-0.edge-replicas:50051\n\n edge-1.edge-replicas:50051 # b\n")
    s = settings(edge_targets=["ignored:1"], edge_targets_file=str(f))
    assert configured_targets(s) == ["edge-0.edge-replicas:50051", "edge-1.edge-replicas:50051"]
    with pytest.raises(ValueError, match="line 2"):
        parse_targets("a:1\nno-port\n", "f")
    with pytest.raises(ValueError, match="not host:port"):
        configured_targets(settings(edge_targets=["a:99999"]))
    with pytest.raises(ValueError, match="cannot read"):
        configured_targets(settings(edge_targets_file=str(tmp_path / "missing")))
    with pytest.raises(ValueError, match="must not exceed"):
        settings(proxy_health_interval_s=0.5, proxy_health_timeout_s=1.0)


# -- routing ------------------------------------------------------------------------------------
def test_join_control_and_report_of_a_pair_reach_the_replica_hashing_picks() -> None:
    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        targets = [u.target for u in ups]
        pairs = pairs_on(targets, ups[0].target, 3) + pairs_on(targets, ups[1].target, 3)
        for p in pairs:
            for role in ("front", "rear"):
                await client.join(p, role)
                call = await client.stream(p, role)
                call.cancel()
            await client.report(p)
        for u in ups:
            mine = {p for p in pairs if rendezvous(p, targets) == u.target}
            assert len(mine) == 3
            assert set(u.sink.joins) == mine and len(u.sink.joins) == 6  # both roles
            assert {r.pair_id for r in u.sink.received} == mine
            assert {(r.pair_id, r.role) for r in u.sink.received} == {
                (p, role) for p in mine for role in ("front", "rear")
            }
            assert sorted(u.sink.reports) == sorted(mine)
        for p in pairs:
            assert proxy.router.placement(p) == rendezvous(p, targets)

    run(with_proxy(settings(), 2, body))


@pytest.mark.parametrize("how", ["not_serving", "server_gone", "hung"])
def test_a_replica_leaving_the_healthy_set_ends_its_streams_and_its_pairs_move(how: str) -> None:
    """Replica A goes NOT_SERVING (an edge draining), its server goes away (a killed edge) or
    its health checks stop answering (a stuck edge, a partition: the probes time out):
    within the probe bound A's open streams end with UNAVAILABLE, B's streams go on, A's
    pairs join B; when A is healthy again the moved pairs stay on B and new pairs that hash
    to A go to A."""

    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        a, b = ups
        targets = [a.target, b.target]
        on_a, on_b = pairs_on(targets, a.target, 2), pairs_on(targets, b.target, 2)
        for p in on_a + on_b:
            await client.join(p)
        streams = {p: await client.stream(p) for p in on_a + on_b}
        ended: dict[str, grpc.aio.AioRpcError] = {}

        async def watch(p: str) -> None:
            try:
                await streams[p].read()
            except grpc.aio.AioRpcError as exc:
                ended[p] = exc

        watchers = [asyncio.create_task(watch(p)) for p in on_a]
        t0 = time.monotonic()
        if how == "not_serving":
            await a.serving(False)
        elif how == "hung":
            assert a.health is not None
            a.health.stall = True
        else:
            await a.stop()
        took = await eventually(lambda: len(ended) == len(on_a), DETECT_BOUND_S + 2.0,
                                "A's streams were not ended")  # fmt: skip
        for exc in ended.values():
            if how != "server_gone":  # the proxy ends them: A itself still serves the calls
                assert exc.code() == grpc.StatusCode.UNAVAILABLE
                assert "unhealthy" in (exc.details() or "")
                why = "DEADLINE_EXCEEDED" if how == "hung" else "NOT_SERVING"
                assert why in (exc.details() or "")
        await eventually(lambda: proxy.router.healthy_targets() == [b.target],
                         DETECT_BOUND_S + 2.0, "A still counted healthy")  # fmt: skip
        detected = time.monotonic() - t0
        assert detected <= DETECT_BOUND_S + 1.0, detected  # slack: a loaded machine's loop
        value = proxy.metrics.value
        assert value("ugvedge_proxy_replica_healthy", {"replica": a.target}) == 0.0
        assert value("ugvedge_proxy_replica_healthy", {"replica": b.target}) == 1.0
        if how != "server_gone":
            assert value("ugvedge_proxy_replica_evicted_calls_total", {"replica": a.target}) == 2
        # B's pairs never noticed
        for slot, p in enumerate(on_b, 1):
            await streams[p].write(frame("front", slot))
            assert (await asyncio.wait_for(streams[p].read(), 5)).slot == slot
        # A's pairs rejoin: on B, and their frames go there
        for p in on_a:
            await client.join(p)
            (await client.stream(p)).cancel()
            assert proxy.router.placement(p) == b.target
        assert {r.pair_id for r in b.sink.received} == set(on_a + on_b)
        # A is back: moved pairs stay on B (sticky), a new pair that hashes to A goes to A
        if how == "server_gone":
            await a.start()
        elif how == "hung":
            assert a.health is not None
            a.health.stall = False
        else:
            await a.serving(True)
        await eventually(lambda: sorted(proxy.router.healthy_targets()) == sorted(targets),
                         5.0, "A not healthy again")  # fmt: skip
        a_joins = len(a.sink.joins)
        for p in on_a:
            await client.join(p)
            assert proxy.router.placement(p) == b.target
        (new,) = pairs_on(targets, a.target, 1, prefix="new")
        await client.join(new)
        assert proxy.router.placement(new) == a.target
        assert a.sink.joins[a_joins:] == [new]
        for t in watchers:
            t.cancel()
        for call in streams.values():
            call.cancel()
        print(f"{how}: A's streams ended after {took * 1e3:.0f} ms, A out of the healthy set "
              f"after {detected * 1e3:.0f} ms (bound {DETECT_BOUND_S * 1e3:.0f} ms)")  # fmt: skip

    run(with_proxy(settings(), 2, body))


def test_a_join_in_flight_to_a_replica_that_fails_is_ended() -> None:
    """A's Joins hang, then A turns NOT_SERVING: the Join in flight ends with UNAVAILABLE at
    detection (not at the client's 30 s deadline), and the retry lands on B."""

    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        a, b = ups
        (p,) = pairs_on([a.target, b.target], a.target, 1)
        a.sink.hang_joins = True
        pending = asyncio.create_task(client.join(p, timeout=30))
        await eventually(lambda: a.sink.joins == [p], 5.0, "the Join did not reach A")
        t0 = time.monotonic()
        await a.serving(False)
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await pending
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert time.monotonic() - t0 <= DETECT_BOUND_S + 1.0
        await client.join(p)
        assert b.sink.joins == [p] and proxy.router.placement(p) == b.target

    run(with_proxy(settings(), 2, body))


def test_one_replica_is_not_probed_and_always_routed_to() -> None:
    """One edge, as before routing existed: no health probes (a NOT_SERVING edge still gets
    the calls, and ends its streams itself when it drains)."""

    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        (a,) = ups
        assert not proxy.router.probing
        await a.serving(False)
        await asyncio.sleep(3 * INTERVAL_S)
        call = await client.stream("solo")  # still forwarded
        await client.join("solo")
        assert a.sink.joins == ["solo"] and proxy.router.healthy_targets() == [a.target]
        call.cancel()

    run(with_proxy(settings(), 1, body))


def test_the_replica_file_is_watched(tmp_path: Path) -> None:
    """Start with A alone in the file; add B: new pairs that hash to B go there, pairs placed
    on A stay; remove A: its open streams end and its pairs go to B."""
    listing = tmp_path / "replicas"

    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        a, b = ups
        both = [a.target, b.target]
        early = pairs_on(both, b.target, 1, prefix="early")[0]  # hashes to B, placed on A
        await client.join(early)
        held = await client.stream(early)
        assert proxy.router.placement(early) == a.target
        listing.write_text(f"{a.target}\n{b.target}\n")
        await eventually(lambda: sorted(proxy.router.healthy_targets()) == sorted(both),
                         5.0, "B not taken up")  # fmt: skip
        (late,) = pairs_on(both, b.target, 1, prefix="late")
        await client.join(late)
        await client.join(early)
        assert proxy.router.placement(late) == b.target
        assert proxy.router.placement(early) == a.target  # sticky: its stream is open on A
        listing.write_text(f"{b.target}\n")
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await asyncio.wait_for(held.read(), 5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "removed from the replica list" in (err.value.details() or "")
        assert proxy.router.targets == [b.target]
        await client.join(early)
        assert proxy.router.placement(early) == b.target
        listing.write_text("not a target\n")  # a broken edit keeps the list
        await asyncio.sleep(3 * INTERVAL_S)
        assert proxy.router.targets == [b.target]

    async def main() -> None:
        # the file names A only at the start; B runs beside it, not yet listed
        ups = [await Upstream().start() for _ in range(2)]
        listing.write_text(f"{ups[0].target}\n")
        s = settings(edge_targets_file=str(listing))
        proxy = await start_proxy_server(s, host="127.0.0.1", port=0, serve_metrics=False)
        client = Client(proxy)
        try:
            await body(proxy, ups, client)
        finally:
            await client.close()
            await proxy.stop(0)
            for u in ups:
                await u.stop()

    run(main())


def test_an_idle_pair_is_placed_afresh() -> None:
    """A pair moved to B by a failure goes back to its hashed replica A only after it made no
    call for proxy_pair_forget_s."""

    async def body(proxy: RunningProxy, ups: list[Upstream], client: Client) -> None:
        a, b = ups
        (p,) = pairs_on([a.target, b.target], a.target, 1)
        await a.serving(False)
        await eventually(lambda: proxy.router.healthy_targets() == [b.target], 5.0, "A healthy")
        await client.join(p)
        assert proxy.router.placement(p) == b.target
        await a.serving(True)
        await eventually(lambda: len(proxy.router.healthy_targets()) == 2, 5.0, "A unhealthy")
        await client.join(p)
        assert proxy.router.placement(p) == b.target  # used again at once: stays
        await eventually(lambda: proxy.router.placement(p) is None, 5.0, "never forgotten")
        await client.join(p)
        assert proxy.router.placement(p) == a.target

    run(with_proxy(settings(proxy_pair_forget_s=0.6), 2, body))
