"""`ugvedge edge`: the edge server (gRPC offloading + admin REST) as one process."""

from __future__ import annotations

import asyncio
import json
import logging
import os
from pathlib import Path
from typing import Annotated

import typer

from ugvedge_cli.common import fail, settings_from

log = logging.getLogger("ugvedge.edge")


def edge(
    ctx: typer.Context,
    host: Annotated[str | None, typer.Option("--host", help="bind address (service.host)")] = None,
    port: Annotated[
        int | None, typer.Option("--port", help="gRPC port (service.edge_port; 0 = any)")
    ] = None,
    admin_port: Annotated[
        int | None,
        typer.Option("--admin-port", help="admin HTTP port (service.admin_port; 0 = any)"),
    ] = None,
    models_dir: Annotated[
        Path | None, typer.Option("--models-dir", help="artifacts directory")
    ] = None,
    db: Annotated[Path | None, typer.Option("--db", help="SQLite file (paths.db_path)")] = None,
    db_url: Annotated[
        str | None,
        typer.Option(
            "--db-url",
            help="shared store of replicas, postgresql://user@host:port/db (paths.db_url)",
        ),
    ] = None,
    strategy: Annotated[
        str | None,
        typer.Option("--strategy", help="default k strategy: drl, fixed:K, random, greedy, full"),
    ] = None,
    unbatched: Annotated[
        bool,
        typer.Option("--unbatched", help="run inference one slot at a time (benchmark comparison)"),
    ] = False,
    ready_file: Annotated[
        Path | None,
        typer.Option("--ready-file", help="write {grpc_port, admin_port, pid} here once serving"),
    ] = None,
    tls_cert: Annotated[
        Path | None,
        typer.Option(
            "--tls-cert", help="PEM server certificate: gRPC over TLS (service.tls_cert_file)"
        ),
    ] = None,  # fmt: skip
    tls_key: Annotated[
        Path | None, typer.Option("--tls-key", help="PEM key of --tls-cert (service.tls_key_file)")
    ] = None,
    admin_https: Annotated[
        bool,
        typer.Option(
            "--admin-https",
            help="admin API over HTTPS with the same certificate (edge.admin_https)",
        ),
    ] = False,  # fmt: skip
) -> None:
    """Serve EdgeOffload (gRPC) and the admin API until SIGTERM/SIGINT, then drain gracefully."""
    settings = settings_from(
        ctx,
        service={
            "host": host,
            "edge_port": port,
            "admin_port": admin_port,
            "tls_cert_file": str(tls_cert) if tls_cert else None,
            "tls_key_file": str(tls_key) if tls_key else None,
        },
        paths={
            "models_dir": str(models_dir) if models_dir else None,
            "db_path": str(db) if db else None,
            "db_url": db_url,
        },
        edge={
            "default_strategy": strategy,
            "batched": False if unbatched else None,
            "admin_https": True if admin_https else None,
        },
    )
    import torch

    torch.set_num_threads(settings.edge.torch_threads)

    from edge_service.loading import ModelLoadError, load_models
    from edge_service.server import EdgeServer, serve
    from edge_service.strategies import StrategyError, strategy_from_settings

    try:
        strategy_from_settings(settings.edge.default_strategy, settings)
    except StrategyError as exc:
        fail(f"--strategy: {exc}")
    try:
        codecs, policies = load_models(settings)
    except ModelLoadError as exc:
        fail(str(exc))

    def _ready(server: EdgeServer) -> None:
        if server.new_admin_token is not None:
            # shown once, to whoever started the edge (not logged; the file keeps it, mode 600)
            typer.echo(f"admin token (new, printed once): {server.new_admin_token}", err=True)
            server.new_admin_token = None
        if ready_file is None:
            return
        info = {"grpc_port": server.grpc_port, "admin_port": server.admin_port, "pid": os.getpid()}
        tmp = ready_file.with_name(ready_file.name + ".tmp")
        tmp.write_text(json.dumps(info))
        tmp.replace(ready_file)

    if settings.edge.gc_freeze:  # before serving: a collection stalls the loop for ~0.5 s
        from ugvedge.gc_tuning import freeze_startup_heap

        freeze_startup_heap()
    try:
        asyncio.run(serve(settings, codecs=codecs, policies=policies, on_started=_ready))
    except (OSError, ValueError) as exc:
        fail(str(exc))
