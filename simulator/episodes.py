"""Run episodes of a slot controller in a WarehouseWorld and summarize them.

The loop is the in-process form of DESIGN.md section 3's clock: at the start of slot t the
controller sees the state (its "scan time" is ``world.sim_time``), its commands take effect
``delay_s`` later in sim time, and until then the previous commands hold. Controllers are looked
up by name in ``CONTROLLERS`` so worker processes can build their own (training adds entries).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from simulator.quiet import import_pybullet_quietly, quiet_stdout
from ugvedge.config import SimSettings
from ugvedge.stats import wilson_interval  # re-exported: summarize() and callers use it
from ugvedge.workers import map_in_workers, worker_state

import_pybullet_quietly()
from simulator.world import PrivilegedState, WarehouseWorld  # noqa: E402


class SlotController(Protocol):
    """Anything that maps the slot's state to commands {role: (linear, angular)}."""

    def act(
        self, state: PrivilegedState, delay_s: float | None = None
    ) -> dict[str, tuple[float, float]]: ...


def _expert(sim: SimSettings) -> SlotController:
    from simulator.expert import ExpertController

    return ExpertController(sim)


CONTROLLERS: dict[str, Callable[[SimSettings], SlotController]] = {"expert": _expert}


@dataclass
class Trajectory:
    """Per-slot samples (slot 0 = after reset, then after every slot)."""

    t: list[float] = field(default_factory=list)
    front: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, yaw
    rear: list[tuple[float, float, float]] = field(default_factory=list)
    box: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, z

    def add(self, st: PrivilegedState) -> None:
        self.t.append(st.sim_time)
        self.front.append((st.front.x, st.front.y, st.front.yaw))
        self.rear.append((st.rear.x, st.rear.y, st.rear.yaw))
        self.box.append((st.box.pos[0], st.box.pos[1], st.box.pos[2]))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("t", "front", "rear", "box")}


@dataclass
class EpisodeResult:
    """One episode's outcome and the physical margins it ran with."""

    seed: int
    success: bool
    reason: str
    slots: int
    route_length_m: float
    turns: int
    final_box_to_zone_m: float
    min_plate_force_n: float
    max_hinge_deg: float
    max_box_sink_mm: float  # how far the box slipped down between the plates
    physics_ms_per_slot: float
    trajectory: Trajectory | None = None

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("trajectory")
        return d


def run_episode(
    world: WarehouseWorld,
    controller: SlotController,
    seed: int,
    *,
    delay_s: float = 0.0,
    record: bool = False,
    on_slot: Callable[[WarehouseWorld, PrivilegedState], None] | None = None,
) -> EpisodeResult:
    """Reset ``world`` to ``seed`` and run ``controller`` until the episode's outcome."""
    world.reset(seed)
    traj = Trajectory() if record else None
    min_force = math.inf
    max_hinge = 0.0
    max_sink = 0.0
    physics_s = 0.0
    while world.outcome() is None:
        st = world.state()
        if traj is not None:
            traj.add(st)
        if on_slot is not None:
            on_slot(world, st)
        min_force = min(min_force, st.front.plate_force_n, st.rear.plate_force_n)
        max_hinge = max(max_hinge, abs(st.front.hinge_rad), abs(st.rear.hinge_rad))
        max_sink = max(max_sink, st.box_height_nominal_m - st.box.pos[2])
        commands = controller.act(st, delay_s=delay_s)
        for role, (linear, angular) in commands.items():
            world.set_command(role, linear, angular, st.sim_time + delay_s)
        t0 = time.perf_counter()
        world.step_slot()
        physics_s += time.perf_counter() - t0
    final = world.state()
    if traj is not None:
        traj.add(final)
    outcome = world.outcome()
    assert outcome is not None and world.layout is not None
    return EpisodeResult(
        seed=int(seed),
        success=outcome.success,
        reason=outcome.reason,
        slots=world.slot,
        route_length_m=round(world.layout.route_length, 3),
        turns=world.layout.turns,
        final_box_to_zone_m=round(final.box_to_zone_m, 3),
        min_plate_force_n=round(min_force, 2),
        max_hinge_deg=round(math.degrees(max_hinge), 2),
        max_box_sink_mm=round(1000.0 * max_sink, 2),
        physics_ms_per_slot=round(1000.0 * physics_s / max(world.slot, 1), 3),
        trajectory=traj,
    )


# --------------------------------------------------------------------------- many episodes
def _worker_init(sim_json: str, controller: str) -> dict[str, Any]:
    sim = SimSettings.model_validate_json(sim_json)
    with quiet_stdout():
        world = WarehouseWorld(sim)
    return {"world": world, "controller": controller, "sim": sim}


def _worker_run(args: tuple[int, float]) -> EpisodeResult:
    seed, delay_s = args
    w = worker_state()
    ctrl = CONTROLLERS[w["controller"]](w["sim"])
    return run_episode(w["world"], ctrl, seed, delay_s=delay_s)


def run_episodes(
    sim: SimSettings,
    controller: str,
    seeds: Sequence[int],
    *,
    delay_s: float = 0.0,
    workers: int = 1,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Run one episode per seed (in ``workers`` processes), results in seed order."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; known: {sorted(CONTROLLERS)}")
    from tqdm import tqdm

    bar = tqdm(total=len(seeds), desc=f"eval {controller}", unit="ep", disable=not progress)
    results: list[EpisodeResult] = []
    try:
        for res in map_in_workers(
            _worker_init,
            (sim.model_dump_json(), controller),
            _worker_run,
            [(int(s), delay_s) for s in seeds],
            workers=workers,
            close=lambda w: w["world"].close(),
        ):
            results.append(res)
            _progress(bar, results)
    finally:
        bar.close()
    return results


def _progress(bar: Any, results: list[EpisodeResult]) -> None:
    bar.update(1)
    bar.set_postfix(success=f"{sum(r.success for r in results) / len(results):.0%}")


def summarize(results: Iterable[EpisodeResult]) -> dict[str, Any]:
    """Success rate with its Wilson 95% interval, failure reasons and episode lengths."""
    res = list(results)
    n = len(res)
    wins = sum(r.success for r in res)
    lo, hi = wilson_interval(wins, n)
    ok_slots = [r.slots for r in res if r.success]
    return {
        "episodes": n,
        "successes": wins,
        "success_rate": wins / n if n else 0.0,
        "ci95": [round(lo, 4), round(hi, 4)],
        "reasons": dict(Counter(r.reason for r in res)),
        "mean_slots": float(np.mean([r.slots for r in res])) if n else 0.0,
        "mean_slots_success": float(np.mean(ok_slots)) if ok_slots else None,
        "physics_ms_per_slot_mean": float(np.mean([r.physics_ms_per_slot for r in res]))
        if n
        else 0.0,
        "min_plate_force_n": float(min(r.min_plate_force_n for r in res)) if n else None,
        "max_hinge_deg": float(max(r.max_hinge_deg for r in res)) if n else None,
        "max_box_sink_mm": float(max(r.max_box_sink_mm for r in res)) if n else None,
    }
