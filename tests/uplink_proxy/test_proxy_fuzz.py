"""Fuzz the uplink proxy with bytes that are no message (hypothesis), on its Control stream and
its unary methods: the proxy itself answers each INVALID_ARGUMENT naming the message type (never
UNKNOWN, never forwarded), counts the bad frames, and keeps forwarding the good frames around
them.

Bytes are random or a valid message's bytes damaged; those that still parse are skipped (a
parsed message is the proxy's ordinary business, tests/uplink_proxy/test_proxy.py). Before its
bad bytes a Control stream sometimes carries a valid frame, forwarded and answered first.
"""

from __future__ import annotations

import asyncio
import queue
import threading
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future
from typing import Any

import grpc
import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st

from ugvedge.config import load_settings
from ugvedge.frames import StreamBinding, build_uplink_frame
from ugvedge.v1 import edge_pb2
from uplink_proxy.server import RunningProxy, start_proxy_server
from uplink_proxy.sink import RecordingSink, start_sink

SC = grpc.StatusCode
BINDING = StreamBinding("fuzz-token", "pair-f", "rear", "lsa", "test-basis", "float32")
UNARY: dict[str, tuple[Any, Any]] = {
    "Join": (edge_pb2.JoinRequest, edge_pb2.JoinReply),
    "ReportEpisode": (edge_pb2.EpisodeReport, edge_pb2.EpisodeAck),
}


class ProxyThread:
    """A recording sink and the proxy in front of it, on an event loop in a background thread
    (the test drives them with blocking gRPC clients)."""

    def __init__(self) -> None:
        self.settings = load_settings(overrides={"channel": {"mode": "levels"}})
        self.sink = RecordingSink()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.sink_server, sink_port = self._call(start_sink(self.settings, self.sink))
        self.proxy: RunningProxy = self._call(
            start_proxy_server(
                self.settings, host="127.0.0.1", port=0,
                upstream_target=f"127.0.0.1:{sink_port}", serve_metrics=False,
            )
        )  # fmt: skip
        self.target = f"127.0.0.1:{self.proxy.port}"

    def _call(self, coro: Any) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(30)

    def stop(self) -> None:
        self._call(self.proxy.stop(0))
        self._call(self.sink_server.stop(0))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture
def proxy() -> Iterator[ProxyThread]:
    p = ProxyThread()
    yield p
    p.stop()


def _frame(slot: int) -> edge_pb2.UplinkFrame:
    z = np.linspace(-1, 1, 8, dtype=np.float32)
    return build_uplink_frame(role="rear", slot=slot, latent_z=z, dtype="float32", goal=None)


@st.composite
def no_message(draw: Any, cls: Any, valid: bytes) -> bytes:
    """Bytes that do not parse as ``cls``: random, or ``valid`` damaged."""
    if draw(st.booleans()):
        data = draw(st.binary(min_size=1, max_size=64))
    else:
        buf = bytearray(valid)
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(buf)))
            op = draw(st.sampled_from(["cut", "insert", "flip"]))
            if op == "cut":
                del buf[i:]
            elif op == "insert":
                buf[i:i] = draw(st.sampled_from([b"\xff", b"\x0a\x7f", b"\x80", b"\x0b", b"\x07"]))
            elif buf:
                buf[min(i, len(buf) - 1)] ^= 1 << draw(st.integers(0, 7))
        data = bytes(buf)
    try:
        cls.FromString(data)
    except DecodeError:
        return data
    assume(False)  # it parsed: not this test's case
    raise AssertionError("unreachable")


def test_bytes_that_are_no_message_get_invalid_argument(proxy: ProxyThread) -> None:
    channel = grpc.insecure_channel(proxy.target)
    control = channel.stream_stream(
        "/ugvedge.v1.EdgeOffload/Control",
        request_serializer=lambda b: b,
        response_deserializer=edge_pb2.Downlink.FromString,
    )
    unary = {
        name: channel.unary_unary(
            f"/ugvedge.v1.EdgeOffload/{name}",
            request_serializer=lambda b: b,
            response_deserializer=reply.FromString,
        )
        for name, (_, reply) in UNARY.items()
    }
    seen: Counter[str] = Counter()
    slot = iter(range(10**6))
    good = _frame(0).SerializeToString()

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              # the model's state moves with every example: no shrinking replays
              phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.target),
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        where = data.draw(st.sampled_from(["Control"] * 3 + list(UNARY)))
        if where != "Control":
            req_cls = UNARY[where][0]
            bad = data.draw(no_message(req_cls, req_cls(pair_id="p").SerializeToString()))
            with pytest.raises(grpc.RpcError) as info:
                unary[where](bad, timeout=5)
            assert info.value.code() == SC.INVALID_ARGUMENT, (where, bad, info.value)
            assert f"proxy: request is not a valid {req_cls.DESCRIPTOR.full_name}" in (
                info.value.details() or ""
            )
            seen[where] += 1
            return
        bad = data.draw(no_message(edge_pb2.UplinkFrame, good))
        first = data.draw(st.booleans())  # a valid frame first, forwarded and answered
        outbox: queue.Queue[bytes | None] = queue.Queue()
        replies = control(iter(outbox.get, None), metadata=BINDING.metadata(), timeout=5)
        try:
            if first:
                f = _frame(next(slot))
                outbox.put(f.SerializeToString())
                assert next(replies).slot == f.slot  # its downlink, before the bad bytes go
                seen["forwarded"] += 1
            outbox.put(bad)
            with pytest.raises(grpc.RpcError) as info:
                next(replies)
        finally:
            outbox.put(None)
        assert info.value.code() == SC.INVALID_ARGUMENT, (bad, info.value)
        assert "proxy: request is not a valid ugvedge.v1.UplinkFrame" in (
            info.value.details() or ""
        )
        seen["Control"] += 1

    try:
        fuzz()
    finally:
        channel.close()
    print(f"proxy fuzz: {dict(seen)}")
    assert seen["Control"] >= 30 and seen["Join"] >= 5 and seen["ReportEpisode"] >= 5, seen
    assert seen["forwarded"] > 0, seen
    # only the valid frames reached the upstream; every bad one was counted
    assert len(proxy.sink.received) == seen["forwarded"]
    assert proxy.proxy.metrics.value("ugvedge_proxy_frames_invalid_total") == seen["Control"]
