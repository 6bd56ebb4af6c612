"""The edge process: grpc.aio server + admin API (uvicorn) on one asyncio loop.

gRPC: EdgeOffload, the standard health service (``""`` and ``ugvedge.v1.EdgeOffload``) and
server reflection; the server options of ``ugvedge.rpc_options`` (message-size limits and
keepalive from settings.service, SO_REUSEPORT off so a taken port fails loudly).
Graceful shutdown (SIGTERM/SIGINT or ``stop()``): health NOT_SERVING -> the service drains
(pending slots answered, every UGV told to stop) -> ``server.stop(grace)`` -> admin API down ->
store flushed and closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import socket
import sys
from collections.abc import Callable, Iterator

import grpc
import uvicorn
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from edge_service.admin import create_admin_app
from edge_service.admin_token import resolve_admin_token
from edge_service.fleet import FleetPairs
from edge_service.grpc_api import EdgeOffloadServicer
from edge_service.metrics import EdgeMetrics
from edge_service.policies import PolicySet
from edge_service.service import EdgeService
from edge_service.store import EdgeStore
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import Settings
from ugvedge.lenient_rpc import add_edge_offload
from ugvedge.rpc_options import server_options
from ugvedge.tls import add_port
from ugvedge.v1 import edge_pb2

log = logging.getLogger(__name__)

SERVICE_NAME = edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"].full_name


class _EmbeddedUvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: the edge owns SIGTERM/SIGINT for both servers."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def _bind_admin_socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind the admin port {host}:{port}: {exc}") from exc
    sock.listen(128)
    sock.setblocking(False)
    return sock


class EdgeServer:
    """One running edge: ``await start()``, then ``await wait()`` or ``await stop()``."""

    def __init__(
        self,
        settings: Settings,
        *,
        codecs: dict[str, LsaCodec | PrefixCodec],
        policies: PolicySet,
    ) -> None:
        self.settings = settings
        self.codecs = codecs
        self.policies = policies
        self.service: EdgeService | None = None
        self.fleet: FleetPairs | None = None  # a shared store: /v1/pairs for every replica
        self.grpc_port: int | None = None
        self.admin_port: int | None = None
        self._grpc: grpc.aio.Server | None = None
        self._health: health.aio.HealthServicer | None = None
        self._uvicorn: _EmbeddedUvicorn | None = None
        self._uvicorn_task: asyncio.Task[None] | None = None
        self._stopped = asyncio.Event()
        self._stopping = False
        self.admin_token_created = False
        self.new_admin_token: str | None = None

    async def start(self) -> None:
        """Bind both ports first (a taken port fails before anything runs), then start the
        service, gRPC and the admin API; on any failure everything started is undone."""
        s = self.settings
        sock = _bind_admin_socket(s.service.host, s.service.admin_port)
        server = grpc.aio.server(options=server_options(s))
        address = f"{s.service.host}:{s.service.edge_port}"
        try:
            self.grpc_port = add_port(server, address, s)
        except (RuntimeError, ValueError) as exc:
            sock.close()
            raise OSError(f"cannot bind the edge gRPC port {address}: {exc}") from exc
        self.admin_port = sock.getsockname()[1]
        try:
            await self._start_parts(server, sock)
        except BaseException:
            sock.close()
            await server.stop(0)
            if self.fleet is not None:
                await self.fleet.stop()
            if self.service is not None:
                await self.service.close()
            raise

    async def _start_parts(self, server: grpc.aio.Server, sock: socket.socket) -> None:
        s = self.settings
        # this replica's name in the rows it writes: unique per host (a pod's name) and port
        replica = f"{socket.gethostname()}:{self.grpc_port}"
        store = EdgeStore.from_settings(s, replica=replica)
        self.service = EdgeService(
            s, codecs=self.codecs, policies=self.policies, store=store, metrics=EdgeMetrics()
        )
        await self.service.start()
        if store.shared:
            self.fleet = FleetPairs(self.service, interval_s=s.edge.store_flush_s, replica=replica)
            await self.fleet.start()
        add_edge_offload(EdgeOffloadServicer(self.service), server)  # lenient deserializers
        self._health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self._health, server)
        reflection.enable_server_reflection(
            (
                SERVICE_NAME,
                health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                reflection.SERVICE_NAME,
            ),
            server,
        )
        await server.start()
        self._grpc = server

        token, self.admin_token_created = resolve_admin_token(s.edge.admin_token, s.paths.db_path)
        if self.admin_token_created:
            self.new_admin_token = token  # the CLI prints it once; never logged
        app = create_admin_app(self.service, token, fleet=self.fleet)
        tls: dict[str, str] = {}
        if s.edge.admin_https:
            if s.service.tls_cert_file is None or s.service.tls_key_file is None:
                raise ValueError("edge.admin_https needs service.tls_cert_file and tls_key_file")
            tls = {
                "ssl_certfile": str(s.service.tls_cert_file),
                "ssl_keyfile": str(s.service.tls_key_file),
            }
        config = uvicorn.Config(
            app,
            log_config=None,
            access_log=False,
            lifespan="on",
            log_level="warning",
            timeout_graceful_shutdown=2,
            **tls,  # type: ignore[arg-type]
        )
        self._uvicorn = _EmbeddedUvicorn(config)
        self._uvicorn_task = asyncio.create_task(
            self._uvicorn.serve(sockets=[sock]), name="edge-admin"
        )
        while not self._uvicorn.started:
            if self._uvicorn_task.done():
                await self._uvicorn_task  # raises the startup error
                raise RuntimeError("admin API exited during startup")
            await asyncio.sleep(0.01)

        for name in ("", SERVICE_NAME):
            await self._health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info(
            "edge serving gRPC%s on %s:%d, admin on %s://%s:%d (strategy %s, %s, policies %s)",
            " (TLS)" if s.service.tls_cert_file else "",
            s.service.host,
            self.grpc_port,
            "https" if s.edge.admin_https else "http",
            s.service.host,
            self.admin_port,
            s.edge.default_strategy,
            "batched" if s.edge.batched else "unbatched",
            "trained" if self.policies.trained else "UNTRAINED",
        )

    async def stop(self, grace_s: float | None = None) -> None:
        if self._stopping:
            await self._stopped.wait()
            return
        self._stopping = True
        grace = self.settings.edge.shutdown_grace_s if grace_s is None else grace_s
        log.info("edge shutting down (grace %.1f s)", grace)
        try:
            if self._health is not None:
                await self._health.enter_graceful_shutdown()
            if self.service is not None:
                await self.service.drain(timeout_s=grace)
            if self._grpc is not None:
                await self._grpc.stop(grace)
            if self._uvicorn is not None and self._uvicorn_task is not None:
                self._uvicorn.should_exit = True
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self._uvicorn_task, timeout=grace + 3.0)
            if self.fleet is not None:
                await self.fleet.stop()
            if self.service is not None:
                await self.service.close()
        finally:
            self._stopped.set()
            log.info("edge stopped")

    async def wait(self) -> None:
        await self._stopped.wait()


def tune_runtime() -> None:
    """Keep the interpreter's housekeeping off the slot path (process-wide, so only for the
    ``ugvedge edge`` process, not for servers embedded in tests).

    GC: everything alive after startup (torch, SB3, protobuf and FastAPI machinery, ~10^6
    objects) moves to the permanent generation and young collections run less often; without
    this, full collections walk all of it and stall the loop for tens of milliseconds (measured
    up to 186 ms at 200 pairs). Per-slot objects hold no cycles; reference counting frees them.
    GIL: the store's writer thread merges its buckets in Python (~10 ms per flush at 200 pairs);
    a 0.5 ms switch interval (default 5 ms) bounds how long the loop waits for the GIL then."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(20_000, 20, 20)
    sys.setswitchinterval(0.0005)


async def serve(
    settings: Settings,
    *,
    codecs: dict[str, LsaCodec | PrefixCodec],
    policies: PolicySet,
    on_started: Callable[[EdgeServer], None] | None = None,
) -> None:
    """Run an edge until SIGTERM/SIGINT, then shut down gracefully."""
    server = EdgeServer(settings, codecs=codecs, policies=policies)
    await server.start()
    tune_runtime()
    if on_started is not None:
        on_started(server)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, lambda: asyncio.ensure_future(server.stop()))
    try:
        await server.wait()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
