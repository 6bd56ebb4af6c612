"""Typed asyncio client of the World service, for UGV client processes and tests.

Errors surface as ``grpc.aio.AioRpcError`` with the server's status code and message (e.g.
INVALID_ARGUMENT for an unknown role, FAILED_PRECONDITION for a slot from the past).
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from simulator.service import SERVICE_NAME, grpc_options
from ugvedge.frames import role_to_proto
from ugvedge.v1 import common_pb2, world_pb2, world_pb2_grpc


@dataclass(frozen=True)
class WorldState:
    """A WorldStatus reply as plain Python values."""

    episode: int
    seed: int
    slot: int
    sim_time_s: float
    done: bool
    outcome: str  # "", "success" or "failure"
    reason: str
    shm_key: int
    stale_commands: int = 0  # this episode's commands discarded as older than the one in force

    @classmethod
    def from_proto(cls, m: world_pb2.WorldStatus) -> WorldState:
        return cls(
            episode=m.episode,
            seed=m.seed,
            slot=m.slot,
            sim_time_s=m.sim_time_s,
            done=m.done,
            outcome=m.outcome,
            reason=m.reason,
            shm_key=m.shm_key,
            stale_commands=m.stale_commands,
        )


@dataclass(frozen=True)
class WorldScan:
    slot: int
    sim_time_s: float
    points: np.ndarray  # (N, 3) float32, robot frame (x fwd, y left, z up)
    goal: tuple[float, float, float] | None  # front UGV only
    position_xy: tuple[float, float] | None = None  # true position at scan time (emulator)

    @classmethod
    def from_proto(cls, m: world_pb2.ScanReply) -> WorldScan:
        if len(m.points) != 12 * m.num_points:
            raise ValueError(f"scan payload is {len(m.points)} bytes for {m.num_points} points")
        pts = np.frombuffer(m.points, dtype="<f4").reshape(m.num_points, 3).astype(np.float32)
        goal = None
        if m.HasField("goal"):
            goal = (m.goal.distance_m, m.goal.bearing_rad, m.goal.heading_error_rad)
        position = (m.position.x_m, m.position.y_m) if m.HasField("position") else None
        return cls(
            slot=m.slot, sim_time_s=m.sim_time_s, points=pts, goal=goal, position_xy=position
        )


class WorldClient:
    """``async with WorldClient("127.0.0.1:50053") as w: await w.reset(7); ...``"""

    def __init__(
        self,
        target: str,
        *,
        max_message_bytes: int = 4 * 1024 * 1024,
        timeout_s: float | None = 30.0,
    ) -> None:
        self.target = target
        self.timeout_s = timeout_s
        self._channel = grpc.aio.insecure_channel(target, options=grpc_options(max_message_bytes))
        self._stub = world_pb2_grpc.WorldStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    async def __aenter__(self) -> WorldClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._channel.close()

    async def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Block until the service answers its health check as SERVING."""
        reply = await self._health.Check(
            health_pb2.HealthCheckRequest(service=SERVICE_NAME),
            timeout=timeout_s,
            wait_for_ready=True,
        )
        if reply.status != health_pb2.HealthCheckResponse.SERVING:
            raise ConnectionError(f"world service at {self.target} is not serving")

    async def reset(self, seed: int) -> WorldState:
        reply = await self._stub.Reset(world_pb2.ResetRequest(seed=seed), timeout=self.timeout_s)
        return WorldState.from_proto(reply)

    async def scan(self, role: str, slot: int) -> WorldScan:
        req = world_pb2.ScanRequest(role=role_to_proto(role), slot=slot)  # type: ignore[arg-type]
        return WorldScan.from_proto(await self._stub.Scan(req, timeout=self.timeout_s))

    async def drive(
        self, role: str, slot: int, linear: float, angular: float, apply_delay_s: float = 0.0
    ) -> WorldState:
        req = world_pb2.DriveRequest(
            role=role_to_proto(role),  # type: ignore[arg-type]
            slot=slot,
            command=common_pb2.Command(linear_mps=linear, angular_radps=angular),
            apply_delay_s=apply_delay_s,
        )
        return WorldState.from_proto(await self._stub.Drive(req, timeout=self.timeout_s))

    async def status(
        self,
        wait_for_slot: int | None = None,
        timeout_s: float | None = None,
        *,
        episode: int | None = None,
    ) -> WorldState:
        """Current state; with ``wait_for_slot``, block until that slot began (or episode end,
        or an episode other than ``episode`` — default: the world's current one — is running)."""
        req = world_pb2.StatusRequest(wait_for_slot=wait_for_slot or 0, timeout_s=timeout_s or 0.0)
        if episode is not None:
            req.episode = episode
        if self.timeout_s is None or (wait_for_slot and not timeout_s):
            rpc_timeout = None  # the server caps an open-ended wait (world_status_max_wait_s)
        else:
            rpc_timeout = self.timeout_s + (timeout_s or 0.0)
        return WorldState.from_proto(await self._stub.Status(req, timeout=rpc_timeout))

    async def wait_for_slot(self, slot: int, timeout_s: float = 10.0) -> WorldState:
        """Wait until ``slot`` began; TimeoutError if it did not (and the episode goes on)."""
        state = await self.status(wait_for_slot=slot, timeout_s=timeout_s)
        if state.slot < slot and not state.done:
            raise TimeoutError(f"slot {slot} did not begin within {timeout_s} s (at {state.slot})")
        return state
