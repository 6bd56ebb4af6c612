"""The EdgeOffload servicer of the proxy: the emulated wireless uplink in front of the edge.

Every call goes to the edge replica its pair is placed on (``uplink_proxy/router.py``): Join and
ReportEpisode by the request's ``pair_id``, a Control stream by its binding's pair, so both UGVs
of a pair reach one replica. Join and ReportEpisode are forwarded as they are; an upstream error
comes back to the client with the upstream's status code and details unchanged. A call whose
replica leaves the healthy set while it is open is ended with UNAVAILABLE ("proxy: edge replica
... is unhealthy"): the UGV fails safe and joins again, on a healthy replica.

Each Control stream opens one upstream Control stream and runs three tasks:
- ``_read_uplink``: takes a frame off the client stream, notes its arrival time, asks the
  ``UplinkModel`` for g(t), bits and T_up, drops it (loss / outage) or stamps it and queues it
  with the deadline ``arrival + T_up``. It never waits on a hold, so arrival times are exact.
- ``_send_uplink``: takes queued frames in arrival order, holds each until its deadline (a frame
  whose predecessor was held past that deadline goes right after the predecessor, so order is
  kept per stream) and writes it upstream.
- ``_read_downlink``: puts every upstream downlink straight into the handler's outbound queue
  (no hold: the paper neglects the downlink).
The handler coroutine writes downlinks to the client and ends the stream with the upstream's
final status, or with the proxy's own (INVALID_ARGUMENT for bytes that are no UplinkFrame, see
ugvedge/lenient_rpc.py, a stream whose metadata binds it to no pair/role, or a rayleigh-mode frame
without the UGV's position; the status ``StreamBinding.from_metadata`` gives for a stream without a
session token; RESOURCE_EXHAUSTED for a client that outruns its holds). Streams share nothing
but the event loop, so a long hold on one never delays another. A client cancel cancels the
upstream call.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import grpc

from ugvedge.frames import FrameError, StreamBinding
from ugvedge.lenient_rpc import Undecodable
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.hold import hold_until, now
from uplink_proxy.link import Admission, UplinkModel
from uplink_proxy.metrics import ProxyMetrics
from uplink_proxy.router import ReplicaRouter

log = logging.getLogger(__name__)

Metadata = Sequence[tuple[str, str | bytes]]

# Metadata the gRPC stack sets itself; everything else the client sent is passed upstream.
_TRANSPORT_KEYS = frozenset({"user-agent", "content-type", "te", "host", "authority"})


@dataclass(frozen=True)
class ForwardRecord:
    """One forwarded frame, as the proxy timed it (perf_counter seconds)."""

    admission: Admission
    arrival_s: float
    forwarded_s: float  # just before the upstream write
    waited: bool  # held past its own deadline because its predecessor was still held

    @property
    def hold_s(self) -> float:
        return self.forwarded_s - self.arrival_s

    @property
    def error_s(self) -> float:
        return self.hold_s - self.admission.t_up_s


@dataclass(frozen=True)
class _Held:
    frame: edge_pb2.UplinkFrame
    admission: Admission
    arrival_s: float
    deadline_s: float


@dataclass(frozen=True)
class _End:
    """How the client stream ends: ``code`` None = OK."""

    code: grpc.StatusCode | None = None
    details: str = ""
    trailing: Metadata = ()


_CLIENT_EOF = object()
HALF_CLOSE_GRACE_S = 0.01


def forwardable_metadata(metadata: Metadata | None) -> tuple[tuple[str, str | bytes], ...]:
    """Application metadata only: no pseudo-headers, grpc-* or transport keys."""
    out = []
    for item in metadata or ():
        key, value = item[0], item[1]
        k = key.lower()
        if k.startswith(":") or k.startswith("grpc-") or k in _TRANSPORT_KEYS:
            continue
        out.append((key, value))
    return tuple(out)


class EdgeOffloadProxy(edge_pb2_grpc.EdgeOffloadServicer):
    """Forwards EdgeOffload to the replica ``router`` places each pair on, through the emulated
    uplink."""

    def __init__(
        self,
        router: ReplicaRouter,
        model: UplinkModel,
        metrics: ProxyMetrics,
        *,
        spin_s: float,
        max_queued_frames: int,
        on_forward: Callable[[ForwardRecord], None] | None = None,
        on_drop: Callable[[Admission], None] | None = None,
    ) -> None:
        self.router = router
        self.model = model
        self.metrics = metrics
        self.spin_s = float(spin_s)
        self.max_queued_frames = int(max_queued_frames)
        self.on_forward = on_forward
        self.on_drop = on_drop

    # -- unary pass-through ------------------------------------------------------------------
    async def Join(self, request: edge_pb2.JoinRequest, context: grpc.aio.ServicerContext):  # noqa: N802
        return await self._unary("Join", request, context)

    async def ReportEpisode(  # noqa: N802
        self, request: edge_pb2.EpisodeReport, context: grpc.aio.ServicerContext
    ):
        return await self._unary("ReportEpisode", request, context)

    async def _unary(self, method: str, request: Any, context: grpc.aio.ServicerContext) -> Any:
        if isinstance(request, Undecodable):  # not forwarded: the proxy answers it itself
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"proxy: {request.message}")
        replica = self.router.route(request.pair_id)
        call = getattr(replica.stub, method)(request, **_call_kwargs(context))
        with self.router.track(replica, request.pair_id, lambda _why: call.cancel()) as routed:
            try:
                return await call
            except asyncio.CancelledError:
                if routed.ended is None:
                    raise  # the client's own cancel
            except grpc.aio.AioRpcError as exc:
                log.debug("upstream %s -> %s: %s", type(request).__name__, exc.code(),
                          exc.details())  # fmt: skip
                await context.abort(
                    exc.code(), exc.details() or "", forwardable_metadata(exc.trailing_metadata())
                )
        # the router cancelled the upstream call: its replica left the healthy set
        await context.abort(grpc.StatusCode.UNAVAILABLE, f"proxy: {routed.ended}; try again")

    # -- the uplink ---------------------------------------------------------------------------
    async def Control(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> None:  # noqa: N802
        try:  # whose uplink this stream is: its binding (the edge checks the rest of it)
            binding = StreamBinding.from_metadata(context.invocation_metadata())
        except FrameError as exc:
            self.metrics.frames_invalid.inc()
            await context.abort(grpc.StatusCode[exc.code], f"proxy: {exc.message}")
        replica = self.router.route(binding.pair_id)
        call = replica.stub.Control(**_call_kwargs(context))
        # Bounded: a client that stops reading downlinks back-pressures the upstream stream.
        outbound: asyncio.Queue[Any] = asyncio.Queue(maxsize=self.max_queued_frames)
        held: asyncio.Queue[Any] = asyncio.Queue()
        peer = context.peer()
        tasks = [
            asyncio.create_task(_guarded(job, outbound), name=f"{name} {peer}")
            for name, job in (
                ("uplink-read", self._read_uplink(context, binding, held, outbound)),
                ("uplink-send", self._send_uplink(call, held)),
                ("downlink", self._read_downlink(call, outbound)),
            )
        ]

        def evict(why: str) -> None:
            """The replica left the healthy set: this stream ends now with UNAVAILABLE. The
            stream's tasks stop first (so nothing else is queued), downlinks not yet written
            are dropped (the UGV fails safe anyway), and the end goes in their place."""
            for t in tasks:
                t.cancel()
            while not outbound.empty():
                outbound.get_nowait()
            outbound.put_nowait(_End(grpc.StatusCode.UNAVAILABLE, f"proxy: {why}; join again"))

        self.metrics.streams_open.inc()
        try:
            with self.router.track(replica, binding.pair_id, evict):
                while True:
                    item = await outbound.get()
                    if isinstance(item, edge_pb2.Downlink):
                        await context.write(item)
                        continue
                    assert isinstance(item, _End)
                    if item.code is not None:
                        await context.abort(item.code, item.details, item.trailing)
                    return
        finally:
            self.metrics.streams_open.dec()
            for t in tasks:
                t.cancel()
            call.cancel()  # no-op if the upstream call already ended
            for t in tasks:
                with contextlib.suppress(BaseException):
                    await t

    async def _read_uplink(
        self,
        context: grpc.aio.ServicerContext,
        binding: StreamBinding,
        held: asyncio.Queue[Any],
        out: asyncio.Queue[Any],
    ) -> None:
        try:
            while True:
                frame = await context.read()
                arrival = now()
                if frame is grpc.aio.EOF:
                    # grpc.aio reports a client *cancel* as EOF first and cancels the handler
                    # a moment later (measured: 20 us, up to ~2 ms); wait that out so a cancel
                    # reaches the edge as a cancel, not as a clean half-close.
                    await asyncio.sleep(HALF_CLOSE_GRACE_S)
                    held.put_nowait(_CLIENT_EOF)
                    return
                if isinstance(frame, Undecodable):
                    self.metrics.frames_invalid.inc()
                    await out.put(_End(grpc.StatusCode.INVALID_ARGUMENT, f"proxy: {frame.message}"))
                    return
                try:
                    adm = self.model.admit(frame, binding.pair_id, binding.role)
                except FrameError as exc:
                    await out.put(_End(grpc.StatusCode[exc.code], f"proxy: {exc.message}"))
                    return
                if adm.drop is not None:
                    self.metrics.dropped(adm)
                    if self.on_drop is not None:
                        self.on_drop(adm)
                    log.debug("dropped %s/%s slot %d (%s)", adm.pair_id, adm.role, adm.slot,
                              adm.drop)  # fmt: skip
                    continue
                if held.qsize() >= self.max_queued_frames:
                    await out.put(
                        _End(
                            grpc.StatusCode.RESOURCE_EXHAUSTED,
                            f"proxy: {held.qsize()} frames of this stream are still on the "
                            "uplink; send one frame per slot",
                        )
                    )
                    return
                frame.channel.CopyFrom(adm.stamp())
                held.put_nowait(_Held(frame, adm, arrival, arrival + adm.t_up_s))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the client stream broke; the handler ends the RPC
            log.debug("client stream read ended: %r", exc)
            await out.put(_End(grpc.StatusCode.CANCELLED, "proxy: client stream broke"))

    async def _send_uplink(self, call: Any, held: asyncio.Queue[Any]) -> None:
        last_forwarded = float("-inf")
        while True:
            item = await held.get()
            try:
                if item is _CLIENT_EOF:
                    await call.done_writing()
                    return
                assert isinstance(item, _Held)
                waited = last_forwarded > item.deadline_s
                forwarded = await hold_until(item.deadline_s, self.spin_s)
                await call.write(item.frame)
            except (grpc.aio.AioRpcError, grpc.aio.UsageError, asyncio.InvalidStateError) as exc:
                # The upstream call ended; _read_downlink reports its status to the client.
                log.debug("upstream write stopped: %r", exc)
                return
            last_forwarded = forwarded
            self.metrics.forwarded(item.admission, forwarded - item.arrival_s, waited)
            if self.on_forward is not None:
                self.on_forward(ForwardRecord(item.admission, item.arrival_s, forwarded, waited))

    async def _read_downlink(self, call: Any, out: asyncio.Queue[Any]) -> None:
        try:
            while True:
                downlink = await call.read()
                if downlink is grpc.aio.EOF:
                    break
                await out.put(downlink)
            code = await call.code()
            if code == grpc.StatusCode.OK:
                await out.put(_End())
            else:
                await out.put(_End(code, await call.details() or ""))
        except grpc.aio.AioRpcError as exc:
            log.debug("upstream Control ended: %s %s", exc.code(), exc.details())
            await out.put(
                _End(exc.code(), exc.details() or "", forwardable_metadata(exc.trailing_metadata()))
            )


async def _guarded(job: Any, out: asyncio.Queue[Any]) -> None:
    """A bug in one of a stream's tasks ends that stream with INTERNAL, never hangs it."""
    try:
        await job
    except asyncio.CancelledError:
        raise
    except Exception:
        log.exception("proxy stream task failed")
        await out.put(_End(grpc.StatusCode.INTERNAL, "proxy: internal error on this stream"))


def _call_kwargs(context: grpc.aio.ServicerContext) -> dict[str, Any]:
    """Metadata and the remaining deadline of the client's call, for the upstream call."""
    kwargs: dict[str, Any] = {"metadata": forwardable_metadata(context.invocation_metadata())}
    remaining = context.time_remaining()
    if remaining is not None and remaining < 1e9:  # "no deadline" reads as a huge value
        kwargs["timeout"] = max(0.0, remaining)
    return kwargs
