"""A minimal EdgeOffload upstream that records what reaches it: the proxy benchmark's sink.

It is not an edge (no pairing, no policies): Join hands out a token, ReportEpisode acks, and
Control answers every frame at once with a Downlink echoing the stamped T_up and k, recording
the frame and its receive time (``perf_counter``, comparable with the proxy's own timestamps in
the same process). Tests subclass it to inject upstream errors.
"""

from __future__ import annotations

import itertools
import secrets
from dataclasses import dataclass

import grpc

from ugvedge.config import Settings
from ugvedge.frames import StreamBinding
from ugvedge.rpc_options import message_options
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.hold import now


@dataclass(frozen=True)
class Received:
    frame: edge_pb2.UplinkFrame
    received_s: float
    pair_id: str  # from the stream's binding (its metadata, as the proxy passed it on)
    role: str


class RecordingSink(edge_pb2_grpc.EdgeOffloadServicer):
    def __init__(self) -> None:
        self.received: list[Received] = []
        self._episodes = itertools.count(1)

    async def Join(self, request: edge_pb2.JoinRequest, context: grpc.aio.ServicerContext):  # noqa: N802
        return edge_pb2.JoinReply(
            session_token=secrets.token_urlsafe(24),
            codec_id="lsa",
            initial_k=127,
            strategy="sink",
            latent_dim=128,
        )

    async def ReportEpisode(  # noqa: N802
        self, request: edge_pb2.EpisodeReport, context: grpc.aio.ServicerContext
    ):
        return edge_pb2.EpisodeAck(episode_id=next(self._episodes))

    async def Control(self, request_iterator, context: grpc.aio.ServicerContext):  # noqa: N802
        binding = StreamBinding.from_metadata(context.invocation_metadata())
        async for frame in request_iterator:
            self.received.append(Received(frame, now(), binding.pair_id, binding.role))
            yield self.answer(frame)

    def answer(self, frame: edge_pb2.UplinkFrame) -> edge_pb2.Downlink:
        return edge_pb2.Downlink(slot=frame.slot, next_k=frame.k, t_up_s=frame.channel.t_up_s)


async def start_sink(
    settings: Settings, sink: RecordingSink, host: str = "127.0.0.1", port: int = 0
) -> tuple[grpc.aio.Server, int]:
    """Serve ``sink`` on ``host:port`` (0 = free port); returns the server and its port."""
    server = grpc.aio.server(options=message_options(settings.service.max_message_bytes))
    edge_pb2_grpc.add_EdgeOffloadServicer_to_server(sink, server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot bind the sink to {host}:{port}")
    await server.start()
    return server, bound
