"""The World gRPC service (proto/ugvedge/v1/world.proto) over the lock-step clock.

One process serves one pair's world. The PyBullet world is opened as a shared-memory server
(key per pair) so UGV processes on this host can cast their own LiDAR rays; ``Scan`` over gRPC
returns the same points for clients elsewhere. Every bad request is answered with a gRPC status
and a message; the server never dies of a request.

Requests are registered with lenient deserializers (``ugvedge.lenient_rpc``): bytes that are no
message of the method's type are answered INVALID_ARGUMENT, as by the edge and the proxy, not
UNKNOWN. The other refusals: INVALID_ARGUMENT for a bad role, a missing Drive command or a
non-finite / out-of-range value; FAILED_PRECONDITION for no episode yet, a slot already past or
closed, or a Drive after the episode ended; OUT_OF_RANGE for a slot that has not begun.

``Status(wait_for_slot, timeout_s, episode)`` returns at once unless ``wait_for_slot`` names a
later slot of the episode the caller counts in (``episode``, default the current one); then it
waits until that slot began, the episode ended or another episode started, but never longer
than the least of ``timeout_s`` (0 = none given), ``service.world_status_max_wait_s`` (the
server's cap, whatever the request asks) and the caller's own gRPC deadline less
``STATUS_REPLY_MARGIN_S`` (so the reply, the state at that moment, reaches it in time). A
non-finite or negative ``timeout_s`` is INVALID_ARGUMENT. A slot beyond the episode's end is
waited for like any other: the wait ends when the episode does. docs/SIMULATOR.md, "World
service", has the same rules.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2
from grpc_reflection.v1alpha import reflection

from simulator.lockstep import LockStepWorld, SteppableWorld, WorldRequestError, WorldSnapshot
from ugvedge.config import Settings
from ugvedge.frames import FrameError, role_from_proto
from ugvedge.lenient_rpc import add_lenient_service
from ugvedge.rpc_options import message_options
from ugvedge.v1 import common_pb2, world_pb2, world_pb2_grpc

log = logging.getLogger(__name__)

SERVICE_NAME = world_pb2.DESCRIPTOR.services_by_name["World"].full_name  # "ugvedge.v1.World"
_WORLD = world_pb2.DESCRIPTOR.services_by_name["World"]
_HEALTH = health_pb2.DESCRIPTOR.services_by_name["Health"]
# a Status wait ends this long before the caller's deadline, so its reply still reaches it
STATUS_REPLY_MARGIN_S = 0.1


grpc_options = message_options  # the world's channel and server: message limits only


def status_proto(s: WorldSnapshot) -> world_pb2.WorldStatus:
    return world_pb2.WorldStatus(
        episode=s.episode,
        seed=s.seed,
        slot=s.slot,
        sim_time_s=s.sim_time_s,
        done=s.done,
        outcome=s.outcome,
        reason=s.reason,
        shm_key=s.shm_key,
        stale_commands=s.stale_commands,
    )


class WorldServicer(world_pb2_grpc.WorldServicer):
    """Maps World RPCs onto LockStepWorld; WorldRequestError -> its gRPC status."""

    def __init__(self, clock: LockStepWorld) -> None:
        self.clock = clock

    async def Reset(self, request, context):  # noqa: N802 (gRPC method name)
        return await self._call(context, lambda: self._reset(request))

    async def Scan(self, request, context):  # noqa: N802
        return await self._call(context, lambda: self._scan(request))

    async def Drive(self, request, context):  # noqa: N802
        return await self._call(context, lambda: self._drive(request))

    async def Status(self, request, context):  # noqa: N802
        return await self._call(context, lambda: self._status(request, context.time_remaining()))

    async def _reset(self, request: world_pb2.ResetRequest) -> world_pb2.WorldStatus:
        return status_proto(await self.clock.reset(int(request.seed)))

    async def _scan(self, request: world_pb2.ScanRequest) -> world_pb2.ScanReply:
        result = await self.clock.scan(_role(request.role), int(request.slot))
        reply = world_pb2.ScanReply(
            slot=result.slot,
            sim_time_s=result.sim_time_s,
            num_points=len(result.points),
            points=result.points.astype("<f4", copy=False).tobytes(),
        )
        if result.goal is not None:
            d, b, h = result.goal
            reply.goal.CopyFrom(
                common_pb2.GoalVector(distance_m=d, bearing_rad=b, heading_error_rad=h)
            )
        if result.position_xy is not None:
            reply.position.x_m, reply.position.y_m = result.position_xy
        return reply

    async def _drive(self, request: world_pb2.DriveRequest) -> world_pb2.WorldStatus:
        role = _role(request.role)
        if not request.HasField("command"):
            raise WorldRequestError("INVALID_ARGUMENT", "Drive needs a command")
        snap = await self.clock.drive(
            role,
            int(request.slot),
            request.command.linear_mps,
            request.command.angular_radps,
            request.apply_delay_s,
        )
        return status_proto(snap)

    async def _status(
        self, request: world_pb2.StatusRequest, time_remaining: float | None
    ) -> world_pb2.WorldStatus:
        """The module docstring's Status rules; ``time_remaining``: seconds to the caller's
        deadline (None: it set none). The clock caps the wait at max_wait_s."""
        wait = int(request.wait_for_slot) or None
        episode = int(request.episode) if request.HasField("episode") else None
        timeout = float(request.timeout_s)
        if not (math.isfinite(timeout) and timeout >= 0):
            raise WorldRequestError(
                "INVALID_ARGUMENT", f"timeout_s must be finite and >= 0, got {timeout}"
            )
        if wait is not None and time_remaining is not None:
            budget = time_remaining - STATUS_REPLY_MARGIN_S
            if budget <= 0:
                wait = None  # no time to wait: the state now
            else:
                timeout = min(timeout, budget) if timeout > 0 else budget
        snap = await self.clock.status(wait, timeout, episode=episode)
        return status_proto(snap)

    async def _call(self, context: grpc.aio.ServicerContext, fn: Callable):
        """``fn()``'s reply; its WorldRequestError as that status, any other failure INTERNAL.
        Undecodable requests never get here (answered by the lenient handlers)."""
        try:
            return await fn()
        except WorldRequestError as exc:
            await context.abort(grpc.StatusCode[exc.code], exc.message)
        except Exception as exc:  # the server must outlive any bug behind one request
            log.exception("World request failed")
            await context.abort(grpc.StatusCode.INTERNAL, f"world error: {exc}")


def _role(value: int) -> str:
    try:
        return role_from_proto(value)
    except FrameError as exc:
        raise WorldRequestError("INVALID_ARGUMENT", exc.message) from None


@dataclass
class RunningWorldServer:
    server: grpc.aio.Server
    clock: LockStepWorld
    port: int
    health: health.aio.HealthServicer

    async def stop(self, grace_s: float = 1.0) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
        await self.clock.close()


async def start_world_server(
    settings: Settings,
    world_factory: Callable[[], SteppableWorld],
    *,
    host: str,
    port: int,
    shm_key: int = 0,
    realtime: bool = False,
) -> RunningWorldServer:
    """Build the world (on its physics thread), then serve World + health + reflection.

    ``port`` 0 binds a free port; the bound one is in the result.
    """
    clock = LockStepWorld(
        world_factory,
        settings.sim,
        deadline_s=settings.service.world_slot_deadline_s,
        max_wait_s=settings.service.world_status_max_wait_s,
        realtime=realtime,
        shm_key=shm_key,
    )
    await clock.start()
    server = grpc.aio.server(options=grpc_options(settings.service.max_message_bytes))
    # lenient deserializers: bytes that are no message get INVALID_ARGUMENT (module docstring)
    add_lenient_service(WorldServicer(clock), server, _WORLD, answer=True)
    health_servicer = health.aio.HealthServicer()
    add_lenient_service(health_servicer, server, _HEALTH, answer=True)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
    )
    try:
        bound = server.add_insecure_port(f"{host}:{port}")
    except RuntimeError as exc:
        await clock.close()
        raise OSError(f"cannot bind the world service to {host}:{port}: {exc}") from exc
    if bound == 0:
        await clock.close()
        raise OSError(f"cannot bind the world service to {host}:{port}")
    await server.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    log.info(
        "world service on %s:%d (shm key %s, %s clock)",
        host,
        bound,
        shm_key or "none",
        "real-time" if realtime else "lock-step",
    )
    return RunningWorldServer(server=server, clock=clock, port=bound, health=health_servicer)


async def serve_forever(running: RunningWorldServer) -> None:
    """Serve until cancelled (Ctrl-C / SIGTERM in the CLI), then shut down cleanly."""
    try:
        await running.server.wait_for_termination()
    except asyncio.CancelledError:
        pass
    finally:
        await running.stop()
