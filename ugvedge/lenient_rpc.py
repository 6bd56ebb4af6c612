"""gRPC services registered with lenient request deserializers, for every server of the project.

gRPC's generated ``add_<Service>Servicer_to_server`` parses requests with ``FromString``; bytes
that are not a valid message then end the call with UNKNOWN "Unexpected DecodeError" before the
servicer sees anything, a status that says "server bug" to the client. With these handlers such
a request reaches the handler as ``Undecodable`` instead, and is answered INVALID_ARGUMENT with
the parser's reason, as any other bad request.

Two ways to answer it: the edge and the uplink proxy register ``EdgeOffload`` with
``add_edge_offload`` and answer ``Undecodable`` in their servicers (they count it in their
metrics); any other service is registered with ``add_lenient_service(..., answer=True)``, whose
handlers answer it before the servicer runs (the world's ``World`` and its health service).
"""

from __future__ import annotations

import inspect
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf import message_factory
from google.protobuf.descriptor import MethodDescriptor, ServiceDescriptor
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


def _refusing(behaviour: Callable[..., Any]) -> Callable[..., Any]:
    """A unary-request handler that answers ``Undecodable`` itself (INVALID_ARGUMENT) and hands
    every other request to ``behaviour``; an async generator stays one (grpc.aio tells a
    response-streaming handler that yields from one that writes by its function kind)."""
    if inspect.isasyncgenfunction(behaviour):

        async def yielding(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            if isinstance(request, Undecodable):
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
            async for response in behaviour(request, context):
                yield response

        return yielding

    async def answering(request: Any, context: grpc.aio.ServicerContext) -> Any:
        if isinstance(request, Undecodable):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        return await behaviour(request, context)

    return answering


def _method_handler(
    method: MethodDescriptor, behaviour: Callable[..., Any], answer: bool
) -> grpc.RpcMethodHandler:
    request_cls = message_factory.GetMessageClass(method.input_type)
    response_cls = message_factory.GetMessageClass(method.output_type)
    kwargs: dict[str, Any] = {
        "request_deserializer": lenient(request_cls),
        "response_serializer": response_cls.SerializeToString,
    }
    if method.client_streaming:
        if answer:  # its servicer reads the stream (iterator or context.read): it answers
            raise ValueError(f"{method.full_name} streams requests: register it with answer=False")
        if method.server_streaming:
            return grpc.stream_stream_rpc_method_handler(behaviour, **kwargs)
        return grpc.stream_unary_rpc_method_handler(behaviour, **kwargs)
    handler = _refusing(behaviour) if answer else behaviour
    if method.server_streaming:
        return grpc.unary_stream_rpc_method_handler(handler, **kwargs)
    return grpc.unary_unary_rpc_method_handler(handler, **kwargs)


def add_lenient_service(
    servicer: Any, server: grpc.aio.Server, service: ServiceDescriptor, *, answer: bool
) -> None:
    """Register ``servicer``'s methods of ``service`` (its descriptor) with lenient request
    deserializers, as the generated ``add_<Service>Servicer_to_server`` would register them.

    ``answer=True``: an ``Undecodable`` request is answered INVALID_ARGUMENT before the servicer
    runs (methods with a single request only); ``answer=False``: the servicer gets it and
    answers it itself."""
    handlers = {
        m.name: _method_handler(m, getattr(servicer, m.name), answer) for m in service.methods
    }
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(service.full_name, handlers),)
    )
    server.add_registered_method_handlers(service.full_name, handlers)


def add_edge_offload(servicer: Any, server: grpc.aio.Server) -> None:
    """``add_EdgeOffloadServicer_to_server`` with lenient request deserializers; the servicer
    answers ``Undecodable`` itself (the edge and the proxy count it)."""
    add_lenient_service(
        servicer, server, edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"], answer=False
    )
