"""`ugvedge world`: serve one pair's PyBullet world over gRPC (the World contract)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal

import typer

from ugvedge_cli.common import fail, settings_from

log = logging.getLogger("ugvedge.world")

MAX_SHM_KEY = 2**31 - 1


def world(
    ctx: typer.Context,
    host: str | None = typer.Option(None, "--host", help="bind address (default: service.host)"),
    port: int | None = typer.Option(
        None,
        "--port",
        help="gRPC port (default: service.world_port + pair index); 0 = any free port",
    ),
    pair: int = typer.Option(0, "--pair", min=0, help="pair index: picks default port and key"),
    shm_key: int | None = typer.Option(
        None,
        "--shm-key",
        help="PyBullet shared-memory key (default: sim.shm_key_base + pair index)",
    ),
    shm: bool = typer.Option(
        True,
        "--shm/--no-shm",
        help="open the world as a shared-memory server (UGVs on this host cast their own rays); "
        "--no-shm serves Scan over gRPC only and spares the core PyBullet's server thread spins",
    ),
    realtime: bool = typer.Option(
        False, "--realtime", help="pace slots at wall-clock speed instead of lock-step sim time"
    ),
    deadline_s: float | None = typer.Option(
        None,
        "--deadline-s",
        help="close a slot this long after its first Drive "
        "(default: service.world_slot_deadline_s)",
    ),
    preset: str | None = typer.Option(
        None, "--lidar-preset", help="LiDAR preset name (default: sim.lidar_preset)"
    ),
    seed: int | None = typer.Option(None, "--seed", help="reset to this seed before serving"),
) -> None:
    """Serve the World gRPC contract for one pair (lock-step slot clock, health service)."""
    s = settings_from(
        ctx, service={"world_slot_deadline_s": deadline_s}, sim={"lidar_preset": preset}
    )
    try:
        s.sim.preset()
    except ValueError as exc:
        fail(str(exc))
    bind_host = host or s.service.host
    bind_port = s.service.world_port + pair if port is None else port
    if not 0 <= bind_port <= 65535:
        fail(f"--port must be in 0..65535, got {bind_port}")
    key = (s.sim.shm_key_base + pair if shm_key is None else shm_key) if shm else 0
    if shm and not 0 < key <= MAX_SHM_KEY:
        fail(f"--shm-key must be in 1..{MAX_SHM_KEY}, got {key}")
    if shm and _shm_key_in_use(key):
        fail(f"a PyBullet shared-memory server already uses key {key}; pick another --shm-key")
    try:
        asyncio.run(_serve(s, bind_host, bind_port, key, shm, realtime, seed))
    except OSError as exc:
        fail(str(exc))


def _shm_key_in_use(key: int) -> bool:
    from simulator.quiet import quiet_stdout

    with quiet_stdout():
        import pybullet as p

        cid = p.connect(p.SHARED_MEMORY, key=key)
        if cid >= 0:
            p.disconnect(physicsClientId=cid)
    return cid >= 0


async def _serve(s, host: str, port: int, key: int, shm: bool, realtime: bool, seed: int | None):
    from simulator.quiet import quiet_stdout
    from simulator.service import serve_forever, start_world_server
    from simulator.world import WarehouseWorld

    def make_world() -> WarehouseWorld:
        with quiet_stdout():
            if shm:
                return WarehouseWorld(s.sim, mode="shared_memory_server", shm_key=key)
            return WarehouseWorld(s.sim, mode="direct")

    running = await start_world_server(
        s, make_world, host=host, port=port, shm_key=key, realtime=realtime
    )
    if seed is not None:
        await running.clock.reset(seed)
    typer.echo(
        f"world: serving on {host}:{running.port} (shm key {key or 'none'}, "
        f"{'real-time' if realtime else 'lock-step'} clock); Ctrl-C to stop",
        err=True,
    )
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, task.cancel)  # type: ignore[union-attr]
    with contextlib.suppress(asyncio.CancelledError):
        await serve_forever(running)
    log.info("world service stopped")
