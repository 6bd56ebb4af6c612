"""The UGV client's view of its robot: a control clock, a LiDAR and a drive (DESIGN.md section 1e).

``Robot`` is what the on-board loop needs, so a real Jackal driver can replace the simulator
later: ``begin_slot()`` (wait for the next control slot), ``scan()`` (the slot's LiDAR points and,
for the front UGV, its localization's goal vector), ``drive(command, apply_delay_s)`` and
``stop()`` (zero velocity now: the fail-safe). ``SimRobot`` implements it against the World
service: the slot clock is the world's lock-step clock, the drive is World.Drive, and the LiDAR is
either World.Scan over gRPC or the UGV's own rays cast through PyBullet shared memory.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import grpc
import numpy as np

from simulator.client import WorldClient, WorldState
from ugvedge.config import ROLES, SimSettings

log = logging.getLogger(__name__)

ScanSource = Literal["grpc", "shm"]


@dataclass(frozen=True)
class Command:
    """A velocity command in the robot's frame."""

    linear_mps: float
    angular_radps: float


ZERO = Command(0.0, 0.0)


@dataclass(frozen=True)
class SlotInfo:
    """Where the robot's control clock stands at the start of a slot."""

    episode: int
    seed: int
    slot: int
    sim_time_s: float
    done: bool
    outcome: str  # "", "success", "failure"
    reason: str

    @classmethod
    def from_world(cls, st: WorldState) -> SlotInfo:
        return cls(st.episode, st.seed, st.slot, st.sim_time_s, st.done, st.outcome, st.reason)


@dataclass(frozen=True)
class RobotScan:
    points: np.ndarray  # (N, 3) float32, robot frame
    goal: tuple[float, float, float] | None  # front UGV only
    scan_time_s: float
    # The robot's true position, where the robot knows it (the simulator does): emulator
    # bookkeeping for the proxy's rayleigh channel, never a policy's observation.
    position_xy: tuple[float, float] | None = None


class RobotError(RuntimeError):
    """The robot (or its driver service) cannot be reached or refused a request."""


class Robot(Protocol):
    role: str

    async def begin_slot(self, timeout_s: float) -> SlotInfo:
        """Block until the next control slot begins (or the episode is over); TimeoutError."""
        ...

    async def scan(self) -> RobotScan: ...

    async def drive(self, command: Command, apply_delay_s: float) -> None:
        """Command for the current slot; it takes effect ``apply_delay_s`` after the scan."""
        ...

    async def stop(self) -> None:
        """Zero velocity at once (fail-safe); never raises."""
        ...

    async def close(self) -> None: ...


class SimRobot:
    """A robot of the simulated pair, driven through the World gRPC service.

    ``begin_slot`` keeps the slot the robot is in: after a Drive for slot t it waits for t + 1;
    when the world was reset (a new episode) it starts at that episode's current slot.
    """

    def __init__(
        self,
        role: str,
        world: WorldClient,
        sim: SimSettings,
        *,
        scan_source: ScanSource = "grpc",
        lidar_preset: str | None = None,
    ) -> None:
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        if scan_source not in ("grpc", "shm"):
            raise ValueError(f"scan_source must be 'grpc' or 'shm', got {scan_source!r}")
        self.role = role
        self.world = world
        self.sim = sim
        self.scan_source: ScanSource = scan_source
        self.lidar_preset = lidar_preset
        self._lidar: Any = None  # SharedMemoryLidar, opened on first shm scan
        self._episode = -1
        self._slot = -1  # slot currently open for this robot (-1: none)
        self._driven = True  # whether the open slot got its Drive
        self.current: SlotInfo | None = None

    async def begin_slot(self, timeout_s: float) -> SlotInfo:
        if not self._driven and self.current is not None:
            return self.current  # the open slot (e.g. right after reset) has not been driven
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while True:
            left = end - loop.time()
            if left <= 0:
                raise TimeoutError(f"{self.role}: slot {self._slot + 1} did not begin in time")
            target = self._slot + 1
            wait = min(left, 5.0)
            if self._episode < 0:
                st = await self._call(self.world.status())  # first look: take what is there
                if st.episode == 0:
                    # no episode yet: wait for the front UGV's reset; naming episode 0 makes a
                    # reset that lands before this request end the wait too
                    st = await self._call(
                        self.world.status(wait_for_slot=1, timeout_s=wait, episode=0)
                    )
            elif self.current is not None and self.current.done:
                # over: poll for the front UGV's reset (a slot wait would skip the new slot 0)
                st = await self._call(self.world.status())
            else:
                st = await self._call(
                    self.world.status(
                        wait_for_slot=max(target, 1), timeout_s=wait, episode=self._episode
                    )
                )
            if st.episode == 0:
                continue  # no episode yet: the front UGV resets the world
            if st.episode != self._episode:
                self._episode, self._slot, self._driven = st.episode, st.slot, False
            elif st.slot > self._slot:
                # our slot closed (Drive sent, or the world's deadline passed without us)
                self._slot, self._driven = st.slot, False
            elif st.done:
                if self.current is not None and self.current.done:
                    await asyncio.sleep(0.05)  # over and already reported: wait for a reset
                    continue
            else:
                continue  # still waiting for the slot to begin
            self.current = SlotInfo.from_world(st)
            if self.current.done:
                self._driven = True  # an episode that is over takes no drive
            return self.current

    async def scan(self) -> RobotScan:
        if self._slot < 0:
            raise RobotError("scan() before begin_slot()")
        if self.scan_source == "shm":
            lidar = await self._shm_lidar()
            points = await asyncio.to_thread(lidar.scan)
            goal = position = None
            if self.role == "front":  # the goal vector is the localization's, via the world
                ws = await self._call(self.world.scan(self.role, self._slot))
                goal, position = ws.goal, ws.position_xy
            sim_time = self.current.sim_time_s if self.current else 0.0
            return RobotScan(points, goal, sim_time, position)
        ws = await self._call(self.world.scan(self.role, self._slot))
        return RobotScan(ws.points, ws.goal, ws.sim_time_s, ws.position_xy)

    async def drive(self, command: Command, apply_delay_s: float) -> None:
        if self._slot < 0 or self._driven:
            return
        try:
            await self.world.drive(
                self.role,
                self._slot,
                command.linear_mps,
                command.angular_radps,
                max(0.0, float(apply_delay_s)),
            )
        except grpc.aio.AioRpcError as exc:
            if exc.code() in (grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.OUT_OF_RANGE):
                # the slot closed without us (world deadline) or the episode ended: move on
                log.info("%s: drive for slot %d refused: %s", self.role, self._slot, exc.details())
            else:
                raise RobotError(f"world drive failed: {exc.code().name}: {exc.details()}") from exc
        self._driven = True

    async def stop(self) -> None:
        try:
            await self.drive(ZERO, 0.0)
        except Exception as exc:  # noqa: BLE001 - fail-safe must not raise
            log.warning("%s: zero-velocity command failed: %s", self.role, exc)

    async def reset(self, seed: int) -> SlotInfo:
        """Start a new episode (the front UGV's episode driver)."""
        st = await self._call(self.world.reset(seed))
        self._episode, self._slot, self._driven = st.episode, st.slot, False
        self.current = SlotInfo.from_world(st)
        return self.current

    async def close(self) -> None:
        if self._lidar is not None:
            self._lidar.close()
            self._lidar = None

    async def _shm_lidar(self):
        if self._lidar is None:
            from simulator.quiet import quiet_stdout
            from simulator.shm_lidar import SharedMemoryLidar

            st = await self._call(self.world.status())
            if not st.shm_key:
                raise RobotError("the world runs without shared memory (--no-shm); use grpc scans")
            with quiet_stdout():
                self._lidar = SharedMemoryLidar(st.shm_key, self.role, self.sim, self.lidar_preset)
        return self._lidar

    async def _call(self, coro):
        try:
            return await coro
        except grpc.aio.AioRpcError as exc:
            raise RobotError(f"world: {exc.code().name}: {exc.details()}") from exc
