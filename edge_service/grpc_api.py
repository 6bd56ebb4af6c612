"""The EdgeOffload gRPC servicer: a thin adapter from RPCs to ``EdgeService``.

Control uses the explicit read/write API: a reader task takes frames off the stream and hands
them to the service, the handler coroutine writes whatever lands in the stream's outbound queue.
The stream is bound to its session from its metadata before any frame is read; a refused binding
or frame turns into ``context.abort`` with its precise status (see service.py for why).

Requests are registered with lenient deserializers (``ugvedge.lenient_rpc``): bytes that are not a
valid message of the method's type reach the handler as ``Undecodable`` and are answered
INVALID_ARGUMENT with the parser's reason, instead of gRPC's own UNKNOWN "Unexpected
DecodeError".
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import grpc

from edge_service.service import EdgeService, Rejected
from edge_service.streams import CLOSE, Abort, Outbound, StreamChannel
from ugvedge.lenient_rpc import Undecodable
from ugvedge.v1 import edge_pb2, edge_pb2_grpc

log = logging.getLogger(__name__)


class EdgeOffloadServicer(edge_pb2_grpc.EdgeOffloadServicer):
    def __init__(self, service: EdgeService) -> None:
        self.service = service

    async def Join(self, request: edge_pb2.JoinRequest, context: grpc.aio.ServicerContext):
        if isinstance(request, Undecodable):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        try:
            r = self.service.join(request)
        except Rejected as exc:
            await context.abort(exc.code, exc.message)
        return edge_pb2.JoinReply(
            session_token=r.session.token,
            codec_id=r.codec_id,
            codec_version=r.codec_version,
            initial_k=r.initial_k,
            strategy=r.strategy,
            latent_dim=r.latent_dim,
        )

    async def ReportEpisode(
        self, request: edge_pb2.EpisodeReport, context: grpc.aio.ServicerContext
    ):
        if isinstance(request, Undecodable):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        try:
            episode_id, _stored = await self.service.report_episode(request)
        except Rejected as exc:
            await context.abort(exc.code, exc.message)
        return edge_pb2.EpisodeAck(episode_id=episode_id)

    async def Control(self, request_iterator: Any, context: grpc.aio.ServicerContext) -> None:
        ch = self.service.open_stream(context.peer())
        try:
            self.service.bind_stream(ch, context.invocation_metadata())
        except Rejected as exc:
            self.service.close_stream(ch)
            await context.abort(exc.code, exc.message)
        reader = asyncio.create_task(self._read(context, ch), name=f"edge-read-{ch.id}")
        try:
            while True:
                item = await ch.queue.get()
                if item is CLOSE:
                    return
                if isinstance(item, Abort):
                    await context.abort(item.code, item.message)
                assert isinstance(item, Outbound)
                await context.write(item.downlink)
                if item.on_written is not None:
                    item.on_written()
        finally:
            reader.cancel()
            self.service.close_stream(ch)

    async def _read(self, context: grpc.aio.ServicerContext, ch: StreamChannel) -> None:
        try:
            while not ch.closed:
                frame = await context.read()
                if frame is grpc.aio.EOF:
                    ch.on_eof()
                    if not ch.closed:  # its last frame is still unanswered: bounded wait
                        asyncio.get_running_loop().call_later(
                            self.service.settings.edge.slot_deadline_s + 1.0, ch.close
                        )
                    return
                if isinstance(frame, Undecodable):
                    self.service.count_undecodable(ch)
                    raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, frame.message)
                self.service.handle_frame(ch, frame)
        except Rejected as exc:
            ch.refused = True
            ch.abort(exc.code, exc.message)
        except asyncio.CancelledError:
            raise
        except (grpc.aio.AioRpcError, grpc.aio.AbortError):
            ch.close()  # the RPC ended (the client went, or the handler aborted it)
        except Exception:  # a bug must cost one stream, never the server
            log.exception("Control stream %s failed", ch.id)
            ch.abort(grpc.StatusCode.INTERNAL, "internal error while handling a frame")
