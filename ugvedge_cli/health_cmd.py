"""`ugvedge health world|edge|proxy`: exit 0 when the service answers as healthy.

gRPC services are asked through the standard health service; the edge is healthy when its gRPC
health is SERVING *and* its admin API answers /healthz. Used by compose healthchecks and by
`ugvedge up` (which calls ``check`` directly). Probes 127.0.0.1 unless --host says otherwise:
a healthcheck runs inside the service's own container.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import typer

from ugvedge.config import Settings
from ugvedge_cli.common import settings_from

GRPC_SERVICE = {"world": "ugvedge.v1.World", "edge": "ugvedge.v1.EdgeOffload",
                "proxy": "ugvedge.v1.EdgeOffload"}  # fmt: skip


def check(
    service: str, settings: Settings, *, pair: int = 0, host: str = "127.0.0.1", timeout_s: float
) -> tuple[bool, str]:
    """(healthy, one-line reason)."""
    s = settings.service
    ports = {"world": s.world_port + pair, "edge": s.edge_port, "proxy": s.proxy_port}
    if service not in ports:
        return False, f"unknown service {service!r}; one of {sorted(ports)}"
    tls = settings if service != "world" else None  # the world is not behind TLS
    ok, why = _grpc_health(f"{host}:{ports[service]}", GRPC_SERVICE[service], timeout_s, tls)
    if not ok or service != "edge":
        return ok, why
    if settings.edge.admin_https:
        return _http_health(f"https://{host}:{s.admin_port}/healthz", timeout_s, s.tls_ca_file)
    return _http_health(f"http://{host}:{s.admin_port}/healthz", timeout_s)


def _grpc_health(
    target: str, name: str, timeout_s: float, settings: Settings | None = None
) -> tuple[bool, str]:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from ugvedge.tls import sync_channel

    channel = sync_channel(target, settings) if settings else grpc.insecure_channel(target)
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=name), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            return False, f"{target}: {exc.code().name}"  # type: ignore[attr-defined]
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    return reply.status == health_pb2.HealthCheckResponse.SERVING, f"{target}: {status}"


def _http_health(url: str, timeout_s: float, ca_file=None) -> tuple[bool, str]:
    import ssl

    ctx = ssl.create_default_context(cafile=str(ca_file)) if url.startswith("https") else None
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=ctx) as resp:  # noqa: S310
            body = json.loads(resp.read())
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return False, f"{url}: {exc}"
    return body.get("status") == "ok", f"{url}: {body.get('status')}"


def health(
    ctx: typer.Context,
    service: str = typer.Argument(..., help="world, edge or proxy"),
    pair: int = typer.Option(0, "--pair", min=0, help="world: pair index (port offset)"),
    host: str = typer.Option("127.0.0.1", "--host", help="where to probe"),
    timeout_s: float = typer.Option(3.0, "--timeout", min=0.1, help="seconds"),
) -> None:
    """Probe one service's health; exit 0 healthy, 1 not (the reason on stderr)."""
    ok, why = check(service, settings_from(ctx), pair=pair, host=host, timeout_s=timeout_s)
    typer.echo(("healthy: " if ok else "unhealthy: ") + why, err=True)
    raise typer.Exit(0 if ok else 1)
