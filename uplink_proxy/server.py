"""The proxy process: a grpc.aio server (EdgeOffload + health + reflection) in front of the edge
replicas (``router``: which replica serves each pair), plus its Prometheus metrics on an HTTP
port. Nothing gRPC is created at import time.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from ugvedge.config import Settings
from ugvedge.lenient_rpc import add_edge_offload
from ugvedge.rpc_options import channel_options, server_options
from ugvedge.tls import add_port
from ugvedge.v1 import edge_pb2
from uplink_proxy.link import Admission, UplinkModel
from uplink_proxy.metrics import ProxyMetrics
from uplink_proxy.router import ReplicaRouter
from uplink_proxy.servicer import EdgeOffloadProxy, ForwardRecord

log = logging.getLogger(__name__)

SERVICE_NAME = edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"].full_name
HEALTH_SERVICE_NAME = health_pb2.DESCRIPTOR.services_by_name["Health"].full_name


@dataclass
class RunningProxy:
    server: grpc.aio.Server
    router: ReplicaRouter  # the edge replicas and their channels
    health: health.aio.HealthServicer
    metrics: ProxyMetrics
    servicer: EdgeOffloadProxy
    port: int
    metrics_port: int | None
    upstream_target: str  # the edge replicas' targets, comma-separated

    async def stop(self, grace_s: float = 1.0) -> None:
        """Health NOT_SERVING, let open streams finish for ``grace_s``, then close everything."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
        await self.router.close()
        self.metrics.close()


async def start_proxy_server(
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    upstream_target: str | None = None,
    upstream_targets: Sequence[str] | None = None,
    metrics_host: str | None = None,
    metrics_port: int | None = None,
    serve_metrics: bool = True,
    on_forward: Callable[[ForwardRecord], None] | None = None,
    on_drop: Callable[[Admission], None] | None = None,
) -> RunningProxy:
    """Start the proxy. Defaults come from ``settings.service`` (host, proxy_port, the edge
    replicas: edge_targets_file, edge_targets or edge_host:edge_port, proxy_metrics_port);
    ``upstream_targets`` (or the one ``upstream_target``) replaces the replica list. Ports may
    be 0 (any free port, the bound one is returned). OSError if a port cannot be bound,
    ValueError for a replica list that cannot be read."""
    s = settings.service
    host = s.host if host is None else host
    port = s.proxy_port if port is None else port
    targets = upstream_targets or ([upstream_target] if upstream_target else None)
    metrics = ProxyMetrics()
    router = ReplicaRouter(settings, targets, options=channel_options(settings), metrics=metrics)
    bound_metrics: int | None = None
    if serve_metrics:
        mport = s.proxy_metrics_port if metrics_port is None else metrics_port
        try:
            bound_metrics = metrics.serve(metrics_host or host, mport)
        except OSError as exc:
            raise OSError(f"cannot bind the proxy metrics port {host}:{mport}: {exc}") from exc

    await router.start()  # the first health probes: routing starts from the replicas' state
    target = ",".join(router.targets)
    servicer = EdgeOffloadProxy(
        router,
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
        await router.close()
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
        router=router,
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
