"""`ugvedge proxy`: the emulated wireless uplink between the UGV clients and the edge."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal

import typer

from ugvedge_cli.common import fail, settings_from

log = logging.getLogger("ugvedge.proxy")


def proxy(
    ctx: typer.Context,
    host: str | None = typer.Option(None, "--host", help="bind address (default: service.host)"),
    port: int | None = typer.Option(
        None, "--port", help="gRPC port (default: service.proxy_port); 0 = any free port"
    ),
    edge_host: str | None = typer.Option(
        None, "--edge-host", help="upstream edge host (default: service.edge_host)"
    ),
    edge_port: int | None = typer.Option(
        None, "--edge-port", help="upstream edge port (default: service.edge_port)"
    ),
    edge_targets: list[str] | None = typer.Option(
        None,
        "--edge-target",
        help="an edge replica host:port (repeat for each; pairs are routed over them by "
        "rendezvous hashing; default: service.edge_targets, else --edge-host:--edge-port)",
    ),
    edge_targets_file: str | None = typer.Option(
        None,
        "--edge-targets-file",
        help="file naming the edge replicas, one host:port per line, re-read when it changes "
        "(service.edge_targets_file)",
    ),
    metrics_port: int | None = typer.Option(
        None,
        "--metrics-port",
        help="Prometheus /metrics HTTP port (default: service.proxy_metrics_port); 0 = free port",
    ),
    no_metrics: bool = typer.Option(False, "--no-metrics", help="do not serve /metrics"),
    loss_prob: float | None = typer.Option(
        None, "--loss-prob", help="uplink frame loss probability (default: channel.loss_prob)"
    ),
    mode: str | None = typer.Option(
        None, "--channel-mode", help="markov, levels or rayleigh (default: channel.mode)"
    ),
    seed: int | None = typer.Option(None, "--channel-seed", help="default: channel.seed"),
    tls_cert: str | None = typer.Option(
        None, "--tls-cert", help="PEM certificate the proxy presents (service.tls_cert_file)"
    ),
    tls_key: str | None = typer.Option(None, "--tls-key", help="its key (service.tls_key_file)"),
    tls_ca: str | None = typer.Option(
        None, "--tls-ca", help="CA to verify the edge with: TLS upstream (service.tls_ca_file)"
    ),
) -> None:
    """Hold every uplink frame T_up = bits / rate of wall time, stamp g(t) and T_up, forward."""
    s = settings_from(
        ctx,
        service={
            "host": host,
            "proxy_port": port,
            "edge_host": edge_host,
            "edge_port": edge_port,
            "edge_targets": edge_targets or None,
            "edge_targets_file": edge_targets_file,
            "proxy_metrics_port": metrics_port,
            "tls_cert_file": tls_cert,
            "tls_key_file": tls_key,
            "tls_ca_file": tls_ca,
        },
        channel={"loss_prob": loss_prob, "mode": mode, "seed": seed},
    )
    for name, value in (
        ("--port", s.service.proxy_port),
        ("--edge-port", s.service.edge_port),
        ("--metrics-port", s.service.proxy_metrics_port),
    ):
        if not 0 <= value <= 65535:
            fail(f"{name} must be in 0..65535, got {value}")
    single = not s.service.edge_targets and s.service.edge_targets_file is None
    if single and s.service.edge_port == 0:
        fail("--edge-port must name the edge's port, not 0")
    try:
        asyncio.run(_serve(s, not no_metrics))
    except (OSError, ValueError) as exc:  # a port taken, a replica list that cannot be read
        fail(str(exc))


async def _serve(s, serve_metrics: bool) -> None:
    from uplink_proxy.server import serve_until, start_proxy_server

    running = await start_proxy_server(s, serve_metrics=serve_metrics)
    typer.echo(
        f"proxy: serving on {s.service.host}:{running.port} -> edge {running.upstream_target}"
        + (f", metrics on :{running.metrics_port}" if running.metrics_port is not None else "")
        + "; Ctrl-C to stop",
        err=True,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    await serve_until(running, stop)
    log.info("proxy stopped")
