"""EdgeOffload handlers with lenient request deserializers, for every server that serves it.

gRPC's generated ``add_EdgeOffloadServicer_to_server`` parses requests with ``FromString``; bytes
that are not a valid message then end the call with UNKNOWN "Unexpected DecodeError" before the
servicer sees anything. With these handlers such a request reaches the servicer as
``Undecodable``, which answers INVALID_ARGUMENT with the parser's reason. The edge and the uplink
proxy both register through ``add_edge_offload``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from ugvedge.v1 import edge_pb2

SERVICE = "ugvedge.v1.EdgeOffload"


@dataclass(frozen=True)
class Undecodable:
    """A request whose bytes did not parse as the method's message type."""

    type_name: str
    error: str

    @property
    def message(self) -> str:
        return f"request is not a valid {self.type_name} message: {self.error}"


def lenient(cls: Any) -> Callable[[bytes], Any]:
    """``cls.FromString`` that returns ``Undecodable`` instead of raising."""

    def parse(data: bytes) -> Any:
        try:
            return cls.FromString(data)
        except (DecodeError, ValueError, RuntimeError) as exc:
            return Undecodable(cls.DESCRIPTOR.full_name, str(exc) or type(exc).__name__)

    return parse


def add_edge_offload(servicer: Any, server: grpc.aio.Server) -> None:
    """``add_EdgeOffloadServicer_to_server`` with the lenient request deserializers."""
    handlers = {
        "Join": grpc.unary_unary_rpc_method_handler(
            servicer.Join,
            request_deserializer=lenient(edge_pb2.JoinRequest),
            response_serializer=edge_pb2.JoinReply.SerializeToString,
        ),
        "Control": grpc.stream_stream_rpc_method_handler(
            servicer.Control,
            request_deserializer=lenient(edge_pb2.UplinkFrame),
            response_serializer=edge_pb2.Downlink.SerializeToString,
        ),
        "ReportEpisode": grpc.unary_unary_rpc_method_handler(
            servicer.ReportEpisode,
            request_deserializer=lenient(edge_pb2.EpisodeReport),
            response_serializer=edge_pb2.EpisodeAck.SerializeToString,
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    server.add_registered_method_handlers(SERVICE, handlers)
