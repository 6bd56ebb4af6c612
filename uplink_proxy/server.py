"""The proxy process: a grpc.aio server (EdgeOffload + health + reflection) in front of the edge,
plus its Prometheus metrics on an HTTP port. Nothing gRPC is created at import time.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from ugvedge.config import Settings
from ugvedge.lenient_rpc import add_edge_offload
from ugvedge.tls import add_port, aio_channel
from ugvedge.v1 import edge_pb2, edge_pb2_grpc
from uplink_proxy.link import Admission, UplinkModel
from uplink_proxy.metrics import ProxyMetrics
from uplink_proxy.servicer import EdgeOffloadProxy, ForwardRecord

log = logging.getLogger(__name__)

SERVICE_NAME = edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"].full_name
HEALTH_SERVICE_NAME = health_pb2.DESCRIPTOR.services_by_name["Health"].full_name


def server_options(settings: Settings) -> list[tuple[str, int]]:
    """Message limits and keepalive as the edge uses them; a taken port fails loudly."""
    s = settings.service
    keepalive_ms = int(s.keepalive_time_s * 1000)
    return [
        ("grpc.max_receive_message_length", s.max_message_bytes),
        ("grpc.max_send_message_length", s.max_message_bytes),
        ("grpc.keepalive_time_ms", keepalive_ms),
        ("grpc.keepalive_timeout_ms", int(s.keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", max(1000, keepalive_ms // 2)),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.so_reuseport", 0),
    ]


def upstream_options(settings: Settings) -> list[tuple[str, int]]:
    s = settings.service
    return [
        ("grpc.max_receive_message_length", s.max_message_bytes),
        ("grpc.max_send_message_length", s.max_message_bytes),
        ("grpc.keepalive_time_ms", int(s.keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(s.keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
    ]


@dataclass
class RunningProxy:
    server: grpc.aio.Server
    upstream: grpc.aio.Channel
    health: health.aio.HealthServicer
    metrics: ProxyMetrics
    servicer: EdgeOffloadProxy
    port: int
    metrics_port: int | None
    upstream_target: str

    async def stop(self, grace_s: float = 1.0) -> None:
        """Health NOT_SERVING, let open streams finish for ``grace_s``, then close everything."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
        await self.upstream.close()
        self.metrics.close()


async def start_proxy_server(
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    upstream_target: str | None = None,
    metrics_host: str | None = None,
    metrics_port: int | None = None,
    serve_metrics: bool = True,
    on_forward: Callable[[ForwardRecord], None] | None = None,
    on_drop: Callable[[Admission], None] | None = None,
) -> RunningProxy:
    """Start the proxy. Defaults come from ``settings.service`` (host, proxy_port, edge_host:
    edge_port, proxy_metrics_port); ports may be 0 (any free port, the bound one is returned).
    OSError if a port cannot be bound."""
    s = settings.service
    host = s.host if host is None else host
    port = s.proxy_port if port is None else port
    target = upstream_target or f"{s.edge_host}:{s.edge_port}"
    metrics = ProxyMetrics()
    bound_metrics: int | None = None
    if serve_metrics:
        mport = s.proxy_metrics_port if metrics_port is None else metrics_port
        try:
            bound_metrics = metrics.serve(metrics_host or host, mport)
        except OSError as exc:
            raise OSError(f"cannot bind the proxy metrics port {host}:{mport}: {exc}") from exc

    upstream = aio_channel(target, settings, upstream_options(settings))
    servicer = EdgeOffloadProxy(
        edge_pb2_grpc.EdgeOffloadStub(upstream),
        UplinkModel(settings.channel, max_hold_s=s.proxy_max_hold_s),
        metrics,
        spin_s=s.proxy_spin_s,
        max_queued_frames=s.proxy_max_queued_frames,
        on_forward=on_forward,
        on_drop=on_drop,
    )
    server = grpc.aio.server(options=server_options(settings))
    add_edge_offload(servicer, server)  # bytes that are no message: INVALID_ARGUMENT, not UNKNOWN
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, HEALTH_SERVICE_NAME, reflection.SERVICE_NAME), server
    )

    async def _cleanup() -> None:
        await upstream.close()
        metrics.close()

    address = f"{host}:{port}"
    try:
        bound = add_port(server, address, settings)
    except (RuntimeError, ValueError) as exc:
        await _cleanup()
        raise OSError(f"cannot bind the proxy gRPC port {address}: {exc}") from exc
    if bound == 0:
        await _cleanup()
        raise OSError(f"cannot bind the proxy gRPC port {address}")
    await server.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    c = settings.channel
    log.info(
        "proxy on %s:%d%s -> edge %s%s (channel %s, seed %d, loss %.3g, spin %.1f ms), metrics %s",
        host, bound, " (TLS)" if s.tls_cert_file else "", target,
        " (TLS)" if s.tls_ca_file else "", c.mode, c.seed, c.loss_prob, s.proxy_spin_s * 1e3,
        f"on :{bound_metrics}" if bound_metrics is not None else "off",
    )  # fmt: skip
    return RunningProxy(
        server=server,
        upstream=upstream,
        health=health_servicer,
        metrics=metrics,
        servicer=servicer,
        port=bound,
        metrics_port=bound_metrics,
        upstream_target=target,
    )


async def serve_until(running: RunningProxy, stop: asyncio.Event, grace_s: float = 1.0) -> None:
    """Serve until ``stop`` is set (SIGINT/SIGTERM in the CLI), then shut down cleanly.

    An event rather than task cancellation: cancelling a task parked in grpc.aio's
    ``wait_for_termination`` also cancels the future its ``stop()`` waits on."""
    waiter = asyncio.create_task(stop.wait())
    done = asyncio.create_task(running.server.wait_for_termination())
    await asyncio.wait({waiter, done}, return_when=asyncio.FIRST_COMPLETED)
    waiter.cancel()
    await running.stop(grace_s)
    done.cancel()
