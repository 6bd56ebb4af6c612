"""`ugvedge ugv --role front|rear --pair I`: one UGV's on-board stack as a process."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TextIO

import typer

from ugvedge_cli.common import fail, settings_from, write_json

log = logging.getLogger("ugvedge.ugv")


def ugv(
    ctx: typer.Context,
    role: str = typer.Option(..., "--role", help="front or rear"),
    pair: int = typer.Option(0, "--pair", min=0, help="pair index: world port offset, pair id"),
    pair_id: str | None = typer.Option(None, "--pair-id", help="default: pair-<index>"),
    world: str | None = typer.Option(
        None, "--world", help="world HOST:PORT (default: service.world_host:world_port + pair)"
    ),
    edge: str | None = typer.Option(
        None,
        "--edge",
        help="EdgeOffload HOST:PORT the frames go to: the proxy (default: service.proxy_host:"
        "proxy_port); pointing it at the edge itself bypasses the emulated uplink",
    ),
    scan: str | None = typer.Option(
        None,
        "--scan",
        help="grpc: World.Scan; shm: cast own rays through PyBullet shared memory "
        "(default: service.ugv_scan_source)",
    ),
    preset: str | None = typer.Option(
        None, "--lidar-preset", help="LiDAR preset of shm scans (default: sim.lidar_preset)"
    ),
    models_dir: Annotated[
        Path | None, typer.Option("--models-dir", help="artifacts directory")
    ] = None,
    allow_untrained_encoder: bool = typer.Option(
        False,
        "--allow-untrained-encoder",
        help="STAND-IN RUNS ONLY: use a seeded untrained encoder when no trained one is shipped",
    ),
    episodes: int | None = typer.Option(
        None,
        "--episodes",
        min=0,
        help="front only: run this many episodes back to back, then exit (0 = forever); "
        "the rear follows the world and needs none",
    ),
    seed_start: int | None = typer.Option(
        None, "--seed-start", help="front: first episode seed (default: first evaluation seed)"
    ),
    seed_offset: int = typer.Option(0, "--seed-offset", min=0, help="front: first seed + this"),
    seed_step: int = typer.Option(1, "--seed-step", min=1, help="front: seed increment"),
    json_path: str | None = typer.Option(None, "--json", help="write client stats here on exit"),
    slot_timings: Annotated[
        Path | None,
        typer.Option(
            "--slot-timings",
            help="append one JSON line per driven slot (stage times and clock stamps; "
            "`ugvedge bench slot` reads them)",
        ),
    ] = None,
    tls_ca: str | None = typer.Option(
        None, "--tls-ca", help="CA to verify the proxy/edge with: TLS (service.tls_ca_file)"
    ),
) -> None:
    """Scan -> encode -> LSA(k) -> uplink frame -> downlink -> drive, every slot; fail-safe stop."""
    s = settings_from(
        ctx,
        sim={"lidar_preset": preset},
        paths={"models_dir": str(models_dir) if models_dir else None},
        service={"ugv_scan_source": scan, "tls_ca_file": tls_ca},
    )
    if role not in ("front", "rear"):
        fail(f"--role must be front or rear, got {role!r}")
    if role == "rear" and episodes is not None:
        fail("--episodes is for the front UGV (it resets the world and reports episodes)")
    pid = pair_id or f"pair-{pair}"
    world_target = world or f"{s.service.world_host}:{s.service.world_port + pair}"
    edge_target = edge or f"{s.service.proxy_host}:{s.service.proxy_port}"
    if logging.getLogger().level <= logging.DEBUG:
        logging.getLogger("grpc").setLevel(logging.INFO)  # keep per-slot debug lines readable
        logging.getLogger("asyncio").setLevel(logging.INFO)
    import torch

    torch.set_num_threads(s.encoder.torch_threads)
    from ugv_client.artifacts_loader import ModelArtifactError
    from ugv_client.onboard import OnboardStack

    try:
        stack = OnboardStack.from_artifacts(
            s, role, allow_untrained_encoder=allow_untrained_encoder
        )
    except ModelArtifactError as exc:
        fail(str(exc))
    plan = None
    if role == "front":
        from ugv_client.client import EpisodePlan

        start = (s.seeds.evaluation[0] if seed_start is None else seed_start) + seed_offset
        plan = EpisodePlan(seed_start=start, seed_step=seed_step, episodes=episodes or 0)
    timings = None
    if slot_timings is not None:
        try:
            slot_timings.parent.mkdir(parents=True, exist_ok=True)
            timings = slot_timings.open("a", buffering=1)  # line-buffered: whole lines on a kill
        except OSError as exc:
            fail(f"--slot-timings {slot_timings}: {exc}")
    try:
        stats = asyncio.run(_run(s, role, pid, world_target, edge_target, stack, plan, timings))
    except ValueError as exc:  # codec mismatch, refused Join/report: configuration, not a link
        fail(str(exc))
    finally:
        if timings is not None:
            timings.close()
    from ugv_client.client import stats_dict

    write_json(stats_dict(stats) if stats else {}, json_path)


def _jsonl_writer(out: TextIO) -> Callable[[dict[str, Any]], None]:
    """The UGV client's slot hook for --slot-timings: one JSON object per line."""

    def write(record: dict[str, Any]) -> None:
        out.write(json.dumps(record) + "\n")

    return write


async def _run(s, role, pair_id, world_target, edge_target, stack, plan, timings=None):
    from simulator.client import WorldClient
    from ugv_client.client import UgvClient
    from ugv_client.link import EdgeLink
    from ugv_client.onboard import CodecMismatchError
    from ugv_client.robot import SimRobot

    world = WorldClient(world_target, max_message_bytes=s.service.max_message_bytes)
    robot = SimRobot(role, world, s.sim, scan_source=s.service.ugv_scan_source)
    link = EdgeLink(edge_target, s, role=role, pair_id=pair_id, stack=stack)
    hook = _jsonl_writer(timings) if timings is not None else None
    client = UgvClient(s, robot=robot, stack=stack, link=link, plan=plan, slot_hook=hook)
    log.info(
        "ugv %s/%s: world %s, edge via %s, scans over %s, encoder %s",
        pair_id,
        role,
        world_target,
        edge_target,
        s.service.ugv_scan_source,
        "trained" if stack.encoder.trained else "UNTRAINED (stand-in)",
    )
    task = asyncio.ensure_future(client.run())
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, task.cancel)
    try:
        return await task
    except asyncio.CancelledError:
        log.info("ugv %s/%s stopped (zero velocity commanded)", pair_id, role)
        return client.stats
    except CodecMismatchError as exc:
        raise ValueError(str(exc)) from exc
    finally:
        await world.close()
        log.info("ugv %s/%s stats: %s", pair_id, role, _short(client.stats))


def _short(stats) -> str:
    return (
        f"slots={stats.slots} frames={stats.frames_sent} failsafe={stats.failsafe_stops} "
        f"reconnects={stats.reconnects} episodes={stats.episodes_reported}"
    )
