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
) -> None:
    """Serve EdgeOffload (gRPC) and the admin API until SIGTERM/SIGINT, then drain gracefully."""
    settings = settings_from(
        ctx,
        service={"host": host, "edge_port": port, "admin_port": admin_port},
        paths={
            "models_dir": str(models_dir) if models_dir else None,
            "db_path": str(db) if db else None,
        },
        edge={"default_strategy": strategy, "batched": False if unbatched else None},
    )
    import torch

    torch.set_num_threads(settings.edge.torch_threads)

    from edge_service.loading import ModelLoadError, load_models
    from edge_service.server import EdgeServer, serve
    from edge_service.strategies import StrategyError, parse_strategy

    try:
        parse_strategy(
            settings.edge.default_strategy, k_min=settings.codec.k_min, k_max=settings.codec.k_max
        )
    except StrategyError as exc:
        fail(f"--strategy: {exc}")
    try:
        codecs, policies = load_models(settings)
    except ModelLoadError as exc:
        fail(str(exc))

    def _ready(server: EdgeServer) -> None:
        if ready_file is None:
            return
        info = {"grpc_port": server.grpc_port, "admin_port": server.admin_port, "pid": os.getpid()}
        tmp = ready_file.with_name(ready_file.name + ".tmp")
        tmp.write_text(json.dumps(info))
        tmp.replace(ready_file)

    try:
        asyncio.run(serve(settings, codecs=codecs, policies=policies, on_started=_ready))
    except OSError as exc:
        fail(str(exc))
