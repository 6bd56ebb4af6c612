"""The privileged expert: a smooth planned path, and it delivers the box (also under delay)."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.episodes import run_episode
from simulator.expert import ExpertController
from simulator.layout import generate_layout
from simulator.route import smooth_route
from simulator.world import WarehouseWorld
from ugvedge.config import SimSettings


def test_smooth_route_rounds_corners_and_hits_the_zone() -> None:
    sim = SimSettings()
    lay = generate_layout(200_001, sim)  # a two-turn route
    assert lay.turns == 2
    path = smooth_route(
        lay.route, sim.route_fillet_radius_m, sim.route_extend_past_zone_m, sim.route_step_m
    )
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(steps < sim.route_step_m * 1.01)
    assert np.allclose(path[0], lay.route[0])
    to_zone = np.linalg.norm(path - (lay.zone.cx, lay.zone.cy), axis=1)
    assert to_zone.min() < 0.05
    # heading changes no faster than a fillet of fillet_radius_m allows
    heading = np.unwrap(np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0])))
    curvature = np.abs(np.diff(heading)) / sim.route_step_m
    assert curvature.max() <= 1.0 / sim.route_fillet_radius_m * 1.15
    assert np.abs(np.diff(heading)).sum() == pytest.approx(lay.turns * np.pi / 2, rel=0.05)
    for x, y in path[: int(np.argmin(to_zone)) : 10]:  # up to the zone, clear of everything
        assert lay.clearance(float(x), float(y)) > 1.0


@pytest.mark.parametrize("seed,delay_s", [(200_000, 0.0), (200_001, 0.0), (200_004, 0.2)])
def test_expert_delivers_the_box(seed: int, delay_s: float) -> None:
    sim = SimSettings()
    w = WarehouseWorld(sim)
    try:
        res = run_episode(w, ExpertController(sim), seed, delay_s=delay_s)
    finally:
        w.close()
    assert res.success and res.reason == "success"
    assert res.max_hinge_deg < sim.hinge_limit_deg
    assert res.min_plate_force_n > 20.0  # the clamp never opened
    assert res.slots < sim.max_slots
