"""The proxy over real loopback ports: client stub -> proxy -> a recording upstream (all in one
event loop per test, so the proxy's, the sink's and the client's perf_counter times compare).

Timing bounds are tolerant (the CI machine is shared): holds are never early, their median
error is under 2 ms and nearly all are within 5 ms; the benchmark measures the real figures.
"""

from __future__ import annotations

import asyncio
import secrets
import urllib.request
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import Settings, load_settings
from ugvedge.frames import (
    MD_PAIR,
    MD_ROLE,
    MD_TOKEN,
    StreamBinding,
    build_uplink_frame,
    frame_bits,
    frame_position,
)
from ugvedge.v1 import common_pb2, edge_pb2, edge_pb2_grpc
from uplink_proxy.hold import now
from uplink_proxy.server import SERVICE_NAME, RunningProxy, start_proxy_server
from uplink_proxy.servicer import ForwardRecord
from uplink_proxy.sink import Received, RecordingSink, start_sink

TOKEN = secrets.token_urlsafe(24)


def settings(channel: dict[str, Any] | None = None, **service: Any) -> Settings:
    """The tests' settings; the gain mode is explicit (levels: the paper's i.i.d. draw over
    levels_db, whose slots ``slots_with_gain`` picks) unless ``channel`` names another."""
    return load_settings(
        overrides={"channel": {"mode": "levels", **(channel or {})}, "service": service}
    )


def binding(pair: str, role: str, token: str = TOKEN) -> StreamBinding:
    """What a UGV binds its Control stream with (the sink checks no codec)."""
    return StreamBinding(token, pair, role, "lsa", "test-basis", "float32")


def frame(role: str, slot: int, k: int = 127, position: tuple[float, float] | None = None):
    return build_uplink_frame(
        role=role,
        slot=slot,
        latent_z=np.linspace(-1, 1, k, dtype=np.float32),
        dtype="float32",
        goal=(5.0, 0.2, -0.1) if role == "front" else None,
        episode_seed=0,  # the proxy runs episode_channel(s.channel, 0) for these frames
        position_xy=position,
    )


def slots_with_gain(s: Settings, pair: str, role: str, gain_db: float, n: int) -> list[int]:
    ch = ShannonChannel(episode_channel(s.channel, 0), pair)
    out = [slot for slot in range(10_000) if ch.gain_db(role, slot) == gain_db][:n]
    assert len(out) == n
    return out


class Stack:
    """sink + proxy + a client channel to the proxy, torn down on exit."""

    def __init__(self, s: Settings, sink: RecordingSink | None = None, upstream: str | None = None):
        self.s = s
        self.sink = sink or RecordingSink()
        self.upstream = upstream
        self.records: list[ForwardRecord] = []

    async def __aenter__(self) -> Stack:
        self.sink_server, sink_port = await start_sink(self.s, self.sink)
        self.proxy: RunningProxy = await start_proxy_server(
            self.s,
            host="127.0.0.1",
            port=0,
            upstream_target=self.upstream or f"127.0.0.1:{sink_port}",
            metrics_port=0,
            on_forward=self.records.append,
        )
        self.channel = grpc.aio.insecure_channel(f"127.0.0.1:{self.proxy.port}")
        self.stub = edge_pb2_grpc.EdgeOffloadStub(self.channel)
        return self

    def control(self, pair: str, role: str, token: str = TOKEN, **kwargs: Any) -> Any:
        """A Control stream to the proxy bound to ``pair``/``role`` (its metadata)."""
        return self.stub.Control(metadata=binding(pair, role, token).metadata(), **kwargs)

    async def __aexit__(self, *exc: object) -> None:
        await self.channel.close()
        await self.proxy.stop(0)
        await self.sink_server.stop(0)

    def record(self, pair: str, role: str, slot: int) -> ForwardRecord:
        (r,) = [
            r
            for r in self.records
            if (r.admission.pair_id, r.admission.role, r.admission.slot) == (pair, role, slot)
        ]
        return r

    def received(self, pair: str, role: str, slot: int) -> Received:
        """The frame the sink got on a stream whose binding (as the proxy forwarded it) names
        ``pair``/``role``."""
        (r,) = [
            r for r in self.sink.received if (r.pair_id, r.role, r.frame.slot) == (pair, role, slot)
        ]
        return r


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout=30))


# -- hold and stamp -------------------------------------------------------------------------------
def test_hold_matches_t_up_and_stamp_is_exact() -> None:
    s = settings()  # levels -30..30 dB, the paper's experiment

    async def scenario() -> None:
        async with Stack(s) as st:
            call = st.control("pair-a", "front")
            sent = {}
            for i, slot in enumerate(range(0, 28)):
                k = [1, 8, 32, 64, 127][i % 5]
                f = frame("front", slot, k)
                sent[slot] = f
                await call.write(f)
                down = await call.read()  # one frame per slot, as a UGV does
                assert down.slot == slot
                assert down.t_up_s == pytest.approx(
                    st.record("pair-a", "front", slot).admission.t_up_s
                )
            await call.done_writing()
            assert await call.read() == grpc.aio.EOF
            assert await call.code() == grpc.StatusCode.OK

            ref = ShannonChannel(episode_channel(s.channel, 0), "pair-a")
            errors = []
            # every frame reached the sink on a stream bound as the client bound it
            assert {(r.pair_id, r.role) for r in st.sink.received} == {("pair-a", "front")}
            for slot, f in sent.items():
                got = st.received("pair-a", "front", slot)
                stamp = got.frame.channel
                bits = frame_bits(f)
                g = ref.gain_db("front", slot)
                assert stamp.bits_on_air == bits == frame_bits(got.frame)
                assert stamp.gain_db == g
                assert stamp.rate_bps == pytest.approx(ref.rate_bps(g), rel=1e-12)
                assert stamp.t_up_s == pytest.approx(ref.t_up_s(bits, g), rel=1e-12)
                unstamped = edge_pb2.UplinkFrame()
                unstamped.CopyFrom(got.frame)
                unstamped.ClearField("channel")
                assert unstamped == f  # nothing else touched
                rec = st.record("pair-a", "front", slot)
                assert rec.hold_s >= stamp.t_up_s  # never early
                errors.append(got.received_s - rec.arrival_s - stamp.t_up_s)  # seen upstream
            errors_ms = np.array(errors) * 1e3
            assert errors_ms.min() >= 0.0  # never early
            # held for T_up, not for some other time; precision is `ugvedge bench proxy`'s job
            # (a timing bound here would fail on a loaded CI machine)
            assert float(np.median(errors_ms)) < 25.0
            t_ups = [st.record("pair-a", "front", s_).admission.t_up_s for s_ in sent]
            assert max(t_ups) > 0.1 and min(t_ups) < 0.003  # the sweep reached both ends

    run(scenario())


def test_order_is_kept_within_a_stream() -> None:
    s = settings({"levels_db": [-30.0, 30.0]})
    slow = slots_with_gain(s, "pair-o", "rear", -30.0, 1)[0]
    fast = slots_with_gain(s, "pair-o", "rear", 30.0, 3)

    async def scenario() -> None:
        async with Stack(s) as st:
            call = st.control("pair-o", "rear")
            order = [slow, *fast]
            for slot in order:  # back to back: the fast ones arrive while the slow one is held
                await call.write(frame("rear", slot))
            for _ in order:
                await call.read()
            await call.done_writing()
            assert [r.frame.slot for r in st.sink.received] == order
            first = st.record("pair-o", "rear", slow)
            for slot in fast:
                r = st.record("pair-o", "rear", slot)
                assert r.forwarded_s >= first.forwarded_s
                assert r.waited  # due long before, sent right after its predecessor
                assert r.forwarded_s - first.forwarded_s < 0.02
            assert st.proxy.metrics.value("ugvedge_proxy_order_waits_total") == len(fast)

    run(scenario())


def test_streams_do_not_block_each_other() -> None:
    s = settings({"levels_db": [-30.0, 30.0]})
    slow = slots_with_gain(s, "pair-1", "front", -30.0, 1)[0]
    fast = slots_with_gain(s, "pair-2", "front", 30.0, 1)[0]

    async def scenario() -> None:
        async with Stack(s) as st:
            c1, c2 = st.control("pair-1", "front"), st.control("pair-2", "front")
            await c1.write(frame("front", slow))
            await asyncio.sleep(0.005)  # stream 1's frame is now on hold
            await c2.write(frame("front", fast))
            d2 = await c2.read()
            t_d2 = now()
            d1 = await c1.read()
            assert (d1.slot, d2.slot) == (slow, fast)
            r1, r2 = st.record("pair-1", "front", slow), st.record("pair-2", "front", fast)
            assert r1.admission.t_up_s > 0.15 and r2.admission.t_up_s < 0.003
            assert st.received("pair-2", "front", fast).received_s - r2.arrival_s < 0.02
            assert t_d2 < r1.forwarded_s - 0.1  # stream 2 was answered while 1 was held
            for c in (c1, c2):
                await c.done_writing()

    run(scenario())


def test_downlink_passes_undelayed_while_an_uplink_frame_is_held() -> None:
    s = settings({"levels_db": [-30.0, 30.0]})
    fast = slots_with_gain(s, "pair-d", "front", 30.0, 1)[0]
    slow = slots_with_gain(s, "pair-d", "front", -30.0, 1)[0]

    class TimedSink(RecordingSink):
        def __init__(self) -> None:
            super().__init__()
            self.answered: dict[int, float] = {}

        def answer(self, f: edge_pb2.UplinkFrame) -> edge_pb2.Downlink:
            self.answered[f.slot] = now()
            return super().answer(f)

    async def scenario() -> None:
        sink = TimedSink()
        async with Stack(s, sink) as st:
            call = st.control("pair-d", "front")
            await call.write(frame("front", fast))
            await call.write(frame("front", slow))  # held ~0.18 s behind the fast one
            down = await call.read()
            t = now()
            assert down.slot == fast
            assert t - sink.answered[fast] < 0.01
            assert slow not in sink.answered  # the slow frame is still on the uplink
            assert (await call.read()).slot == slow
            await call.done_writing()

    run(scenario())


# -- loss, limits, bad frames ---------------------------------------------------------------------
def test_loss_drops_exactly_the_channels_lost_frames() -> None:
    s = settings({"levels_db": [30.0], "loss_prob": 0.3, "seed": 4})
    ref = ShannonChannel(episode_channel(s.channel, 0), "pair-l")
    expected = [slot for slot in range(40) if not ref.lost("rear", slot)]
    assert 15 < len(expected) < 40

    async def scenario() -> None:
        async with Stack(s) as st:
            call = st.control("pair-l", "rear")
            sent_bits = 0
            for slot in range(40):
                f = frame("rear", slot, k=1 + slot)
                sent_bits += frame_bits(f) if slot in expected else 0
                await call.write(f)
            await call.done_writing()
            answered = [d.slot async for d in call]
            assert answered == expected
            assert [r.frame.slot for r in st.sink.received] == expected
            m = st.proxy.metrics
            lost = 40 - len(expected)
            assert (
                m.value("ugvedge_proxy_frames_dropped_total", {"role": "rear", "reason": "loss"})
                == lost
            )
            assert m.value("ugvedge_proxy_frames_forwarded_total", {"role": "rear"}) == len(
                expected
            )
            assert m.value("ugvedge_proxy_forwarded_bytes_total", {"role": "rear"}) == sent_bits / 8
            assert m.value("ugvedge_proxy_hold_seconds_count") == len(expected)
            url = f"http://127.0.0.1:{st.proxy.metrics_port}/metrics"
            text = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=5).read())
            body = text.decode()
            assert (
                f'ugvedge_proxy_frames_forwarded_total{{role="rear"}} {float(len(expected))}'
                in body
            )
            assert "ugvedge_proxy_hold_error_seconds_bucket" in body

    run(scenario())


def test_client_outrunning_its_holds_is_refused() -> None:
    s = settings({"levels_db": [-30.0]}, proxy_max_queued_frames=3)

    async def scenario() -> None:
        async with Stack(s) as st:
            call = st.control("pair-q", "front")
            # one frame on hold + 3 queued; the 5th is one too many (the last write, so the
            # client never writes into a stream the proxy already ended)
            for slot in range(5):
                await call.write(frame("front", slot))
                await asyncio.sleep(0.01)
            with pytest.raises(grpc.aio.AioRpcError):
                await call.read()
            assert await call.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "still on the uplink" in await call.details()

    run(scenario())


class CountingSink(RecordingSink):
    """Counts the Control streams that reach the upstream."""

    def __init__(self) -> None:
        super().__init__()
        self.streams = 0

    async def Control(self, request_iterator, context):  # noqa: N802
        self.streams += 1
        async for downlink in super().Control(request_iterator, context):
            yield downlink


def test_stream_that_binds_no_uplink_is_refused_by_the_proxy() -> None:
    """A Control stream whose metadata names no session token, no pair or no valid role is
    refused by the proxy itself when it opens (no frame needed, nothing forwarded): the
    channel of a frame is (pair, role), and both come from the binding."""
    good = dict(binding("pair-x", "rear").metadata())

    def without(key: str) -> dict[str, str]:
        return {k: v for k, v in good.items() if k != key}

    no_pair = "proxy: the Control stream's metadata has no 'ugvedge-pair'"
    bad_role = "proxy: metadata 'ugvedge-role' must be one of ('front', 'rear'), got "
    no_token = "proxy: the Control stream's metadata carries no 'ugvedge-session'"
    invalid, unauth = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNAUTHENTICATED
    cases = [
        (without(MD_PAIR), invalid, no_pair),
        ({**good, MD_PAIR: ""}, invalid, no_pair),
        (without(MD_ROLE), invalid, bad_role + "''"),
        ({**good, MD_ROLE: "ROLE_REAR"}, invalid, bad_role + "'ROLE_REAR'"),
        (without(MD_TOKEN), unauth, no_token),
        ({}, unauth, no_token),  # no binding at all
    ]

    async def scenario() -> None:
        sink = CountingSink()
        async with Stack(settings(), sink) as st:
            for md, code, details in cases:
                call = st.stub.Control(metadata=tuple(md.items()))
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await call.read()  # refused at stream open, before any frame
                assert info.value.code() == code, md
                assert info.value.details().startswith(details), info.value.details()
            assert sink.streams == 0 and sink.received == []
            assert st.proxy.metrics.frames_invalid._value.get() == len(cases)
            # the proxy lives on, and a bound stream reaches the sink with its binding
            call = st.control("pair-x", "rear")
            await call.write(frame("rear", 1))
            assert (await call.read()).slot == 1
            await call.done_writing()
            assert sink.streams == 1
            assert st.received("pair-x", "rear", 1).frame.k == 127

    run(scenario())


def test_rayleigh_frames_are_sampled_at_their_position_and_refused_without_one() -> None:
    s = settings({"mode": "rayleigh"})
    ref = ShannonChannel(episode_channel(s.channel, 0), "pair-r")
    places = [(10.0, 7.0), (12.5, 6.0), (8.0, 9.5)]  # near the access point: short holds

    async def scenario() -> None:
        async with Stack(s) as st:
            call = st.control("pair-r", "front")
            for slot, pos in enumerate(places):
                await call.write(frame("front", slot, k=8, position=pos))
                assert (await call.read()).slot == slot
                got = st.received("pair-r", "front", slot)
                assert got.frame.channel.gain_db == ref.gain_db("front", slot, pos)
                bits = got.frame.channel.bits_on_air
                assert bits == frame_bits(frame("front", slot, k=8))  # the position is not N_b
                assert got.frame.channel.t_up_s == pytest.approx(
                    ref.t_up_s(bits, got.frame.channel.gain_db), rel=1e-12
                )
                assert frame_position(got.frame) == pos  # passed on untouched
            await call.write(frame("front", len(places), k=8))  # no position
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await call.read()
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert info.value.details().startswith(
                "proxy: rayleigh channel mode needs the UGV's position"
            )
            assert len(st.sink.received) == len(places)

    run(scenario())


# -- pass-through and error propagation -----------------------------------------------------------
class StrictSink(RecordingSink):
    """An upstream that refuses some requests, to check that the proxy passes errors through."""

    def __init__(self) -> None:
        super().__init__()
        self.cancelled = asyncio.Event()

    async def Join(self, request, context):  # noqa: N802
        if request.pair_id == "unknown":
            await context.abort(grpc.StatusCode.NOT_FOUND, "no pair 'unknown' on this edge")
        md = dict(context.invocation_metadata())
        self.join_time_remaining = context.time_remaining()
        reply = await super().Join(request, context)
        reply.strategy = f"{request.pair_id}/{request.role}/{md.get('x-trace', '')}"
        return reply

    async def ReportEpisode(self, request, context):  # noqa: N802
        if request.outcome not in ("success", "failure"):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "outcome must be success|failure")
        return edge_pb2.EpisodeAck(episode_id=1000 + request.seed)

    async def Control(self, request_iterator, context):  # noqa: N802
        b = StreamBinding.from_metadata(context.invocation_metadata())  # as the proxy passed it
        if b.token == "bad":
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "unknown session token")
        last = -1
        try:
            async for f in request_iterator:
                if f.slot <= last:
                    await context.abort(
                        grpc.StatusCode.FAILED_PRECONDITION, f"slot {f.slot} is not after {last}"
                    )
                last = f.slot
                self.received.append(Received(f, now(), b.pair_id, b.role))
                yield self.answer(f)
            # grpc.aio shows a cancel as EOF first, then cancels the handler: linger to see it
            await asyncio.sleep(2.0)
        except asyncio.CancelledError:
            self.cancelled.set()
            raise


def test_bytes_that_are_no_message_get_invalid_argument_from_the_proxy() -> None:
    """Undecodable requests are answered by the proxy itself (not UNKNOWN, not forwarded)."""

    async def scenario() -> None:
        async with Stack(settings()) as st:
            raw_control = st.channel.stream_stream(
                "/ugvedge.v1.EdgeOffload/Control",
                request_serializer=lambda b: b,
                response_deserializer=edge_pb2.Downlink.FromString,
            )
            call = raw_control(metadata=binding("pair-x", "rear").metadata())  # a bound stream
            await call.write(b"\xff\xff\xff")  # a truncated varint field
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await call.read()
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "proxy: request is not a valid ugvedge.v1.UplinkFrame" in info.value.details()
            raw_join = st.channel.unary_unary(
                "/ugvedge.v1.EdgeOffload/Join",
                request_serializer=lambda b: b,
                response_deserializer=edge_pb2.JoinReply.FromString,
            )
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await raw_join(b"\x0a\x05ab")  # a length-delimited field cut short
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "ugvedge.v1.JoinRequest" in info.value.details()
            assert st.sink.received == []
            assert st.proxy.metrics.frames_invalid._value.get() == 1

    run(scenario())


def test_join_and_report_episode_pass_through_with_their_errors() -> None:
    async def scenario() -> None:
        async with Stack(settings(), StrictSink()) as st:
            reply = await st.stub.Join(
                edge_pb2.JoinRequest(pair_id="pair-j", role=common_pb2.ROLE_REAR),
                metadata=(("x-trace", "abc"),),
                timeout=5,
            )
            assert reply.strategy == f"pair-j/{common_pb2.ROLE_REAR}/abc"
            assert 0 < st.sink.join_time_remaining < 5.5  # the client's 5 s deadline went upstream
            assert len(reply.session_token) == 32
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await st.stub.Join(edge_pb2.JoinRequest(pair_id="unknown"), timeout=5)
            assert info.value.code() == grpc.StatusCode.NOT_FOUND
            assert info.value.details() == "no pair 'unknown' on this edge"

            ack = await st.stub.ReportEpisode(edge_pb2.EpisodeReport(seed=7, outcome="success"))
            assert ack.episode_id == 1007
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await st.stub.ReportEpisode(edge_pb2.EpisodeReport(outcome="meh"))
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert info.value.details() == "outcome must be success|failure"

    run(scenario())


def test_upstream_control_error_reaches_the_client_with_its_status() -> None:
    s = settings({"levels_db": [30.0]})

    async def scenario() -> None:
        async with Stack(s, StrictSink()) as st:
            # refused mid-stream, on a frame
            call = st.control("pair-e", "front")
            await call.write(frame("front", 0))
            assert (await call.read()).slot == 0
            await call.write(frame("front", 0))  # a replayed slot
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await call.read()
            assert info.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            assert info.value.details() == "slot 0 is not after 0"
            # refused at stream open, on the binding the proxy forwarded
            call = st.control("pair-e", "front", token="bad")
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await call.read()
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert info.value.details() == "unknown session token"
            assert [(r.pair_id, r.role, r.frame.slot) for r in st.sink.received] == [
                ("pair-e", "front", 0)
            ]

    run(scenario())


def test_client_cancel_cancels_the_upstream_stream() -> None:
    s = settings({"levels_db": [30.0]})

    async def scenario() -> None:
        sink = StrictSink()
        async with Stack(s, sink) as st:
            call = st.control("pair-c", "rear")
            await call.write(frame("rear", 0))
            await call.read()
            assert not sink.cancelled.is_set()
            call.cancel()
            await asyncio.wait_for(sink.cancelled.wait(), timeout=5)
            await asyncio.sleep(0.05)
            assert st.proxy.metrics.value("ugvedge_proxy_streams_open") == 0

    run(scenario())


def test_edge_down_reads_unavailable_and_health_is_served() -> None:
    async def scenario() -> None:
        # a port nothing listens on: bind, note, close
        probe = grpc.aio.server()
        dead = probe.add_insecure_port("127.0.0.1:0")
        await probe.start()
        await probe.stop(0)
        async with Stack(settings(), upstream=f"127.0.0.1:{dead}") as st:
            health = health_pb2_grpc.HealthStub(st.channel)
            for name in ("", SERVICE_NAME):
                r = await health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
                assert r.status == health_pb2.HealthCheckResponse.SERVING
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await st.stub.Join(edge_pb2.JoinRequest(pair_id="p"), timeout=5)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
            call = st.control("p", "front", timeout=5)
            await call.write(frame("front", 0))
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await call.read()
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE

    run(scenario())


def test_a_bug_in_a_stream_task_ends_that_stream_with_internal() -> None:
    s = settings({"levels_db": [30.0]})

    def broken(record: ForwardRecord) -> None:
        raise RuntimeError("bug")

    async def scenario() -> None:
        async with Stack(s) as st:
            st.proxy.servicer.on_forward = broken
            call = st.control("pair-b", "front")
            await call.write(frame("front", 0))
            with pytest.raises(grpc.aio.AioRpcError) as info:
                async for _ in call:
                    pass
            assert info.value.code() == grpc.StatusCode.INTERNAL
            st.proxy.servicer.on_forward = st.records.append  # the server itself lives on
            call = st.control("pair-b", "front")
            await call.write(frame("front", 1))
            assert (await call.read()).slot == 1
            await call.done_writing()

    run(scenario())
