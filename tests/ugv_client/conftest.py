"""Fixtures and harness: a real distributed pair on loopback ports inside one asyncio loop.

The world service (with a recording world: every command the world receives is kept), the proxy
and the two UGV clients run in the test's loop; the edge runs in its own thread (EdgeInThread) or
as a real `ugvedge edge` process (to be killed). Nothing is mocked: frames go UGV -> proxy
(real hold) -> edge (real policies, here untrained stand-ins) -> downlink -> World.Drive.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from simulator.client import WorldClient
from simulator.quiet import quiet_stdout
from simulator.service import RunningWorldServer, start_world_server
from ugv_client.client import EpisodePlan, UgvClient
from ugv_client.link import EdgeLink
from ugv_client.onboard import OnboardStack
from ugv_client.robot import SimRobot
from ugvedge.config import ROLES, Settings, load_settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stack_settings(tmp_path: Path, models_dir: Path, **sections: dict[str, Any]) -> Settings:
    """Settings of one test stack: free ports, tiny LiDAR, the stand-in models, fast flushes."""
    over: dict[str, Any] = {
        "sim": {"lidar_preset": "tiny"},
        "paths": {"models_dir": str(models_dir), "db_path": str(tmp_path / "edge.sqlite3")},
        "service": {
            "host": "127.0.0.1",
            "edge_port": free_port(),
            "proxy_port": free_port(),
            "world_port": free_port(),
            "admin_port": free_port(),
            "proxy_metrics_port": free_port(),
            # lock-step must not depend on how busy the machine is: deadlines out of reach
            "world_slot_deadline_s": 10.0,
            "ugv_downlink_deadline_s": 8.0,
            "ugv_backoff_initial_s": 0.1,
            "ugv_backoff_max_s": 0.5,
        },
        "edge": {"store_flush_s": 0.05, "slot_deadline_s": 5.0},
    }
    for name, values in sections.items():
        over.setdefault(name, {}).update(values)
    return load_settings(overrides=over)


class RecordingWorldFactory:
    """Builds WarehouseWorlds whose set_command calls are recorded: ``commands`` (episode, slot,
    role, v, w), ``apply_times`` (episode, slot, role, apply_at, the slot the command answers),
    and each episode's count of stale commands the world discarded (``episode_stale``)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.commands: list[tuple[int, int, str, float, float]] = []
        self.apply_times: list[tuple[int, int, str, float, int | None]] = []
        self._stale: list[int] = []  # of the episodes before the current one
        self.world: Any = None
        self.episode = 0

    def episode_stale(self) -> list[int]:
        """Stale commands the world discarded, per episode so far (index episode - 1)."""
        current = [sum(self.world.stale_commands.values())] if self.episode else []
        return self._stale + current

    def __call__(self):
        from simulator.world import WarehouseWorld

        rec = self

        class _Recording(WarehouseWorld):
            def reset(self, seed: int) -> None:
                if rec.episode:
                    rec._stale.append(sum(self.stale_commands.values()))
                super().reset(seed)
                rec.episode += 1

            def set_command(self, role, linear, angular, apply_at_sim_time, *, slot=None):
                rec.commands.append((rec.episode, self.slot, role, float(linear), float(angular)))
                rec.apply_times.append(
                    (rec.episode, self.slot, role, float(apply_at_sim_time), slot)
                )
                return super().set_command(role, linear, angular, apply_at_sim_time, slot=slot)

        with quiet_stdout():
            self.world = _Recording(self.settings.sim, mode="direct")
        return self.world


def onboard_stacks(settings: Settings) -> dict[str, OnboardStack]:
    """The models dir's encoders (seeded untrained ones where none is registered: stand-ins)
    and codec bases, loaded as the UGV process loads them."""
    return {
        role: OnboardStack.from_artifacts(settings, role, allow_untrained_encoder=True)
        for role in ROLES
    }


@dataclass
class PairClients:
    front: UgvClient | None
    rear: UgvClient | None
    tasks: list[asyncio.Task]

    async def stop(self) -> None:
        for t in self.tasks:
            t.cancel()
        for t in self.tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t


async def start_world(settings: Settings) -> tuple[RunningWorldServer, RecordingWorldFactory]:
    factory = RecordingWorldFactory(settings)
    running = await start_world_server(
        settings, factory, host="127.0.0.1", port=settings.service.world_port
    )
    return running, factory


def start_clients(
    settings: Settings,
    *,
    episodes: int,
    seed_start: int,
    pair_id: str = "pair-0",
    roles: tuple[str, ...] = ROLES,
) -> PairClients:
    """In-process UGV clients of ``roles`` (the others may run as processes)."""
    stacks = onboard_stacks(settings)
    proxy = f"127.0.0.1:{settings.service.proxy_port}"
    world = f"127.0.0.1:{settings.service.world_port}"
    clients: dict[str, UgvClient] = {}
    for role in roles:
        robot = SimRobot(role, WorldClient(world), settings.sim, scan_source="grpc")
        link = EdgeLink(proxy, settings, role=role, pair_id=pair_id, stack=stacks[role])
        plan = EpisodePlan(seed_start=seed_start, episodes=episodes) if role == "front" else None
        clients[role] = UgvClient(settings, robot=robot, stack=stacks[role], link=link, plan=plan)
    tasks = [asyncio.create_task(clients[r].run()) for r in roles]
    return PairClients(clients.get("front"), clients.get("rear"), tasks)


# -- fixtures -------------------------------------------------------------------------------------
import sys  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def stand_in_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Untrained PPO policies (net_arch [16]) and synthetic codec bases, built once: stand-ins,
    so the tests exercise the pipeline, not the policies' quality."""
    from edge_service.stand_in import build_stand_in_models

    d = tmp_path_factory.mktemp("stand-in-models")
    build_stand_in_models(d, load_settings(), seed=0, net_arch=[16])
    return d


@pytest.fixture
def dist() -> SimpleNamespace:
    """The harness helpers of this conftest (tests cannot import a conftest by name)."""
    mod = sys.modules[__name__]
    names = ("free_port", "stack_settings", "start_world", "start_clients", "onboard_stacks")
    return SimpleNamespace(**{n: getattr(mod, n) for n in names})
