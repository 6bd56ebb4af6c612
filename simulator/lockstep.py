"""The world's slot clock (DESIGN.md section 3), independent of gRPC.

``LockStepWorld`` owns one world object (``WarehouseWorld`` in production) and runs *every* call
into it on one dedicated physics thread, so the asyncio event loop stays responsive and PyBullet
is only ever touched from a single thread.

Clock rules:

* Slot ``t`` begins when the world's sim time is ``t * slot_s`` (right after Reset for t = 0, or
  right after the previous slot's physics). A scan for slot ``t`` is taken at that instant.
* Lock-step (default): slot ``t`` closes -> physics runs 0.1 s -> slot ``t + 1`` begins, as soon as
  both roles have sent their Drive for ``t``. If only one has, a deadline of
  ``world_slot_deadline_s`` (wall time) starts with that first Drive; when it passes the slot
  closes anyway and the missing role keeps its previous command (the world simply receives no
  new command for it). No Drive at all -> the world waits (nobody is connected).
* ``--realtime``: slot ``t`` closes at wall time ``t0 + (t + 1) * slot_s`` after Reset whether or
  not both Drives came (a real robot does not wait); if physics is slower than real time the
  clock runs late, never early.
* A Drive's command takes effect at sim time ``t * slot_s + apply_delay_s`` (scan time plus the
  uplink delay, ``ugvedge.slot_rules.command_apply_time``); until then the previous command
  holds. The world applies it inside the slot's physics steps (or a later slot's, if the delay
  is longer than a slot), tagged with slot ``t``: a command whose apply time comes after that of
  a newer slot's command is discarded and counted (``WorldSnapshot.stale_commands``).

Bad requests raise ``WorldRequestError`` with a gRPC status-code *name*; the service maps it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal, Protocol, TypeVar

import numpy as np

from ugvedge.config import ROLES, SimSettings
from ugvedge.slot_rules import command_apply_time

log = logging.getLogger(__name__)

T = TypeVar("T")
StatusName = Literal["INVALID_ARGUMENT", "FAILED_PRECONDITION", "OUT_OF_RANGE", "INTERNAL"]


class WorldRequestError(Exception):
    """A request the world refuses; ``code`` is a grpc.StatusCode name."""

    def __init__(self, code: StatusName, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code: StatusName = code
        self.message = message


class SteppableWorld(Protocol):
    """What the clock needs of a world (WarehouseWorld's public API, COMMON.md)."""

    @property
    def slot(self) -> int: ...
    @property
    def sim_time(self) -> float: ...
    def reset(self, seed: int) -> None: ...
    def scan(self, role: str) -> np.ndarray: ...
    def set_command(
        self,
        role: str,
        linear: float,
        angular: float,
        apply_at_sim_time: float,
        *,
        slot: int | None = None,
    ) -> bool: ...
    @property
    def stale_commands(self) -> dict[str, int]: ...
    def step_slot(self) -> None: ...
    def goal_vector(self) -> tuple[float, float, float]: ...
    def outcome(self) -> Any: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class WorldSnapshot:
    """The clock's public state, as WorldStatus reports it."""

    episode: int
    seed: int
    slot: int
    sim_time_s: float
    done: bool
    outcome: str  # "", "success", "failure"
    reason: str
    shm_key: int
    stale_commands: int = 0  # this episode's commands discarded for answering an older slot


@dataclass(frozen=True)
class ScanResult:
    slot: int
    sim_time_s: float
    points: np.ndarray  # (N, 3) float32, robot frame
    goal: tuple[float, float, float] | None  # front only
    position_xy: tuple[float, float] | None = None  # true position at scan time (emulator)


@dataclass(frozen=True)
class _Drive:
    linear: float
    angular: float
    apply_delay_s: float


class LockStepWorld:
    """The lock-step (or real-time) slot clock over one world, all physics on one thread."""

    def __init__(
        self,
        world_factory: Callable[[], SteppableWorld],
        sim: SimSettings,
        *,
        deadline_s: float,
        max_wait_s: float,
        realtime: bool = False,
        shm_key: int = 0,
    ) -> None:
        if not (deadline_s > 0 and max_wait_s > 0):
            raise ValueError("deadline_s and max_wait_s must be > 0")
        self._factory = world_factory
        self._sim = sim
        self._deadline_s = float(deadline_s)
        self._max_wait_s = float(max_wait_s)
        self.realtime = realtime
        self.shm_key = int(shm_key)
        self._physics = ThreadPoolExecutor(max_workers=1, thread_name_prefix="physics")
        self._world: SteppableWorld | None = None
        self._lock = asyncio.Lock()  # serializes physics calls with the slot checks around them
        self._changed = asyncio.Condition()
        self._episode = 0
        self._seed = 0
        self._slot = 0
        self._sim_time = 0.0
        self._outcome: tuple[str, str] | None = None  # (outcome, reason) once done
        self._stale_commands = 0  # this episode's, as the world counted them after the last slot
        self._pending: dict[str, _Drive] = {}
        self._closing_slot: int | None = None  # slot whose physics is running
        self._scan_cache: dict[tuple[int, int, str], ScanResult] = {}
        self._deadline: asyncio.TimerHandle | None = None
        self._pacer: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self.deadline_advances = 0  # slots closed with a role missing
        self.slots_stepped = 0

    # -- lifecycle ---------------------------------------------------------------------------
    async def start(self) -> None:
        """Build the world on the physics thread (PyBullet is used from that thread only)."""
        self._world = await self._run(self._factory)

    async def close(self) -> None:
        self._cancel_deadline()
        if self._pacer is not None:
            self._pacer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._pacer
        for task in list(self._tasks):
            task.cancel()
        async with self._lock:
            if self._world is not None:
                world, self._world = self._world, None
                await self._run(world.close)
        self._physics.shutdown(wait=True)

    async def _run(self, fn: Callable[[], T]) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._physics, fn)

    # -- requests ----------------------------------------------------------------------------
    def snapshot(self) -> WorldSnapshot:
        outcome, reason = self._outcome or ("", "")
        return WorldSnapshot(
            episode=self._episode,
            seed=self._seed,
            slot=self._slot,
            sim_time_s=self._sim_time,
            done=self._outcome is not None,
            outcome=outcome,
            reason=reason,
            shm_key=self.shm_key,
            stale_commands=self._stale_commands,
        )

    async def reset(self, seed: int) -> WorldSnapshot:
        """Start a new episode from ``seed`` (layout and start pose); slot 0 begins."""
        if seed < 0:
            raise WorldRequestError("INVALID_ARGUMENT", f"seed must be >= 0, got {seed}")
        world = self._require_world()
        self._cancel_deadline()
        if self._pacer is not None:
            self._pacer.cancel()
            self._pacer = None
        async with self._lock:

            def _reset() -> tuple[int, float, Any]:
                world.reset(int(seed))
                return world.slot, world.sim_time, world.outcome()

            try:
                slot, sim_time, outcome = await self._run(_reset)
            except (ValueError, TypeError) as exc:
                raise WorldRequestError(
                    "INVALID_ARGUMENT", f"reset({seed}) refused: {exc}"
                ) from exc
            self._episode += 1
            self._seed = int(seed)
            self._slot, self._sim_time = int(slot), float(sim_time)
            self._outcome = _outcome_pair(outcome)
            self._stale_commands = 0
            self._pending.clear()
            self._closing_slot = None
            self._scan_cache.clear()
            log.info("episode %d: reset(seed=%d)", self._episode, seed)
        await self._notify()
        if self.realtime:
            self._pacer = self._spawn(self._pace(self._episode))
        return self.snapshot()

    async def scan(self, role: str, slot: int) -> ScanResult:
        """The LiDAR scan of ``role`` at the beginning of the current slot (cached per slot)."""
        _check_role(role)
        world = self._require_episode()
        self._check_slot(slot, "Scan")
        async with self._lock:
            self._check_slot(slot, "Scan")  # physics may have advanced while we waited
            key = (self._episode, slot, role)
            cached = self._scan_cache.get(key)
            if cached is not None:
                return cached

            def _scan() -> tuple[Any, ...]:
                pts = np.ascontiguousarray(world.scan(role), dtype=np.float32)
                goal = tuple(float(v) for v in world.goal_vector()) if role == "front" else None
                position = getattr(world, "position_xy", None)
                return pts, goal, (position(role) if position is not None else None)

            points, goal, position = await self._run(_scan)
            result = ScanResult(
                slot=slot, sim_time_s=self._sim_time, points=points, goal=goal, position_xy=position
            )
            self._scan_cache = {k: v for k, v in self._scan_cache.items() if k[1] == slot}
            self._scan_cache[key] = result
            return result

    async def drive(
        self, role: str, slot: int, linear: float, angular: float, apply_delay_s: float
    ) -> WorldSnapshot:
        """Register ``role``'s command for ``slot``; close the slot when both roles are in."""
        _check_role(role)
        for name, value in (
            ("linear", linear),
            ("angular", angular),
            ("apply_delay_s", apply_delay_s),
        ):
            if not math.isfinite(value):
                raise WorldRequestError("INVALID_ARGUMENT", f"{name} must be finite, got {value}")
        if abs(linear) > self._sim.hw_v_max_mps:
            raise WorldRequestError(
                "INVALID_ARGUMENT",
                f"|linear| {linear} m/s exceeds the hardware limit {self._sim.hw_v_max_mps}",
            )
        if abs(angular) > self._sim.hw_w_max_radps:
            raise WorldRequestError(
                "INVALID_ARGUMENT",
                f"|angular| {angular} rad/s exceeds the hardware limit {self._sim.hw_w_max_radps}",
            )
        if apply_delay_s < 0:
            raise WorldRequestError(
                "INVALID_ARGUMENT", f"apply_delay_s must be >= 0, got {apply_delay_s}"
            )
        self._require_episode()
        if self._outcome is not None:
            raise WorldRequestError(
                "FAILED_PRECONDITION",
                f"episode {self._episode} is over ({self._outcome[1]}); call Reset",
            )
        self._check_slot(slot, "Drive")
        if self._closing_slot == slot:
            raise WorldRequestError(
                "FAILED_PRECONDITION", f"slot {slot} is already closed (physics running)"
            )
        if role in self._pending:
            log.debug("slot %d: %s sent Drive again; the latest command wins", slot, role)
        self._pending[role] = _Drive(float(linear), float(angular), float(apply_delay_s))
        if not self.realtime:
            if all(r in self._pending for r in ROLES):
                await self._advance(self._episode, slot, "both")
            elif self._deadline is None:
                episode = self._episode
                self._deadline = asyncio.get_running_loop().call_later(
                    self._deadline_s,
                    lambda: self._spawn(self._advance(episode, slot, "deadline")),
                )
        return self.snapshot()

    async def status(
        self,
        wait_for_slot: int | None = None,
        timeout_s: float | None = None,
        *,
        episode: int | None = None,
    ) -> WorldSnapshot:
        """Current state; with ``wait_for_slot`` block until that slot began, the episode ended
        or a new episode started, at most ``timeout_s`` (capped by ``max_wait_s``).

        ``episode`` is the episode the caller counts ``wait_for_slot`` in (default: the current
        one). A caller that has not seen a reset yet names the episode it saw, so the reset ends
        its wait even when the reset came before its request; waiting for slot 1 of the new
        episode instead would hold it until the partner's slot 0 closed without it."""
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s >= 0):
            raise WorldRequestError(
                "INVALID_ARGUMENT", f"timeout_s must be finite and >= 0, got {timeout_s}"
            )
        if episode is None:
            episode = self._episode
        if wait_for_slot is None or episode != self._episode or wait_for_slot <= self._slot:
            return self.snapshot()
        wait = self._max_wait_s if not timeout_s else min(timeout_s, self._max_wait_s)

        def _ready() -> bool:
            return (
                self._slot >= wait_for_slot or self._outcome is not None or self._episode != episode
            )

        async with self._changed:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait_for(_ready), wait)
        return self.snapshot()

    # -- clock internals ---------------------------------------------------------------------
    async def _advance(self, episode: int, slot: int, cause: str) -> None:
        """Close ``slot``: hand the commands to the world, run one slot of physics."""
        async with self._lock:
            if episode != self._episode or slot != self._slot or self._outcome is not None:
                return  # stale timer or already advanced
            world = self._require_world()
            self._cancel_deadline()
            drives, self._pending = self._pending, {}
            missing = [r for r in ROLES if r not in drives]
            if missing:
                self.deadline_advances += 1
                log.info("slot %d closed by %s; %s kept the previous command", slot, cause, missing)
            self._closing_slot = slot
            scan_time = self._sim_time

            def _step() -> tuple[int, float, Any, int]:
                for role, d in drives.items():
                    apply_at = command_apply_time(scan_time, d.apply_delay_s)
                    world.set_command(role, d.linear, d.angular, apply_at, slot=slot)
                world.step_slot()
                stale = sum(world.stale_commands.values())
                return world.slot, world.sim_time, world.outcome(), stale

            try:
                new_slot, sim_time, outcome, stale = await self._run(_step)
            finally:
                self._closing_slot = None
            self._slot, self._sim_time = int(new_slot), float(sim_time)
            self._stale_commands = int(stale)
            self._outcome = _outcome_pair(outcome)
            self.slots_stepped += 1
            if self._outcome is not None:
                log.info(
                    "episode %d ended at slot %d: %s", self._episode, self._slot, self._outcome
                )
        await self._notify()

    async def _pace(self, episode: int) -> None:
        """Real-time mode: close each slot at its wall-clock end, Drives or not."""
        t0 = time.monotonic()
        while episode == self._episode and self._outcome is None:
            target = t0 + (self._slot + 1) * self._sim.slot_s
            await asyncio.sleep(max(0.0, target - time.monotonic()))
            try:
                await self._advance(episode, self._slot, "realtime")
            except Exception:
                log.exception("real-time pacing stopped: physics failed")
                return

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("world clock task failed", exc_info=task.exception())

    def _cancel_deadline(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _require_world(self) -> SteppableWorld:
        if self._world is None:
            raise WorldRequestError("FAILED_PRECONDITION", "world is not running")
        return self._world

    def _require_episode(self) -> SteppableWorld:
        world = self._require_world()
        if self._episode == 0:
            raise WorldRequestError("FAILED_PRECONDITION", "no episode yet: call Reset first")
        return world

    def _check_slot(self, slot: int, what: str) -> None:
        if slot < self._slot:
            raise WorldRequestError(
                "FAILED_PRECONDITION", f"{what} for slot {slot}, but slot {self._slot} has begun"
            )
        if slot > self._slot:
            raise WorldRequestError(
                "OUT_OF_RANGE",
                f"{what} for slot {slot}, which has not begun (current slot {self._slot}); "
                "wait with Status(wait_for_slot)",
            )


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise WorldRequestError("INVALID_ARGUMENT", f"role must be one of {ROLES}, got {role!r}")


def _outcome_pair(outcome: Any) -> tuple[str, str] | None:
    """WarehouseWorld's Outcome(success, reason) -> ("success"|"failure", reason) or None."""
    if outcome is None:
        return None
    return ("success" if outcome.success else "failure", str(outcome.reason))
