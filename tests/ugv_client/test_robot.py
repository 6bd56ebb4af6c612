"""SimRobot's slot tracking against a real world server on loopback."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from simulator.client import WorldClient
from simulator.service import start_world_server
from ugv_client.robot import SimRobot
from ugvedge.config import load_settings

world_mod = pytest.importorskip("simulator.world")

SEED = 200_123
DEADLINE_S = 0.5


class _ResetAfterFirstLook(WorldClient):
    """The rear's world client; the front's reset lands right after the rear's first look."""

    def __init__(self, target: str, front: WorldClient) -> None:
        super().__init__(target)
        self.front = front
        self.looked = False

    async def status(self, *args: Any, **kwargs: Any) -> Any:
        st = await super().status(*args, **kwargs)
        if not self.looked:
            self.looked = True
            await self.front.reset(SEED)
        return st


def test_rear_that_looked_before_the_reset_still_gets_slot_0() -> None:
    """The rear's first look sees no episode; the front resets before the rear's wait arrives.
    The rear must begin slot 0 of the new episode at once, not wait for slot 1 of the new
    episode, which begins only when slot 0 closes without the rear (by the world's deadline or
    its own 5 s wait), so that its first frame would come later than the edge's slot deadline."""
    s = load_settings(
        overrides={
            "sim": {"lidar_preset": "tiny", "max_slots": 4},
            "service": {"world_slot_deadline_s": DEADLINE_S, "world_status_max_wait_s": 5.0},
        }
    )

    async def scenario() -> tuple[Any, float]:
        world = await start_world_server(
            s, lambda: world_mod.WarehouseWorld(s.sim, mode="direct"), host="127.0.0.1", port=0
        )
        target = f"127.0.0.1:{world.port}"
        try:
            async with WorldClient(target) as front:
                rear_world = _ResetAfterFirstLook(target, front)
                try:
                    rear = SimRobot("rear", rear_world, s.sim, scan_source="grpc")
                    t0 = time.monotonic()
                    info = await rear.begin_slot(timeout_s=10)
                    return info, time.monotonic() - t0
                finally:
                    await rear_world.close()
        finally:
            await world.stop(0.2)

    info, elapsed = asyncio.run(scenario())
    assert (info.episode, info.slot) == (1, 0)
    assert elapsed < DEADLINE_S
