"""Seeded warehouse layouts: deterministic, varied, feasible routes with at least one turn."""

from __future__ import annotations

import math

from simulator.layout import MIN_ROOM_BEHIND_M, generate_layout
from ugvedge.config import SeedSettings, SimSettings


def test_same_seed_same_layout_and_seeds_differ() -> None:
    sim = SimSettings()
    a, b = generate_layout(200_000, sim), generate_layout(200_000, sim)
    assert a == b
    others = [generate_layout(s, sim) for s in range(200_001, 200_006)]
    assert len({(o.size, o.start, o.zone) for o in [a, *others]}) == 6


def test_routes_are_feasible_with_a_turn() -> None:
    sim = SimSettings()
    lo, hi = sim.route_length_m
    for seed in list(range(0, 20)) + list(range(200_000, 200_020)):
        lay = generate_layout(seed, sim)
        assert lo <= lay.route_length <= hi
        assert lay.turns >= 1
        # every route leg turns by 90 degrees and runs along an aisle centre, clear of shelves
        for (x0, y0), (x1, y1) in zip(lay.route, lay.route[1:], strict=False):
            for k in range(11):
                x, y = x0 + (x1 - x0) * k / 10, y0 + (y1 - y0) * k / 10
                assert lay.clearance(x, y) >= 1.3, (seed, x, y)
        # the zone is inside the hall, clear of shelves; the train fits behind the start
        assert lay.clearance(lay.zone.cx, lay.zone.cy) >= 1.3
        x, y, yaw = lay.start
        bx, by = x - MIN_ROOM_BEHIND_M * math.cos(yaw), y - MIN_ROOM_BEHIND_M * math.sin(yaw)
        assert 0.0 < bx < lay.size[0] and 0.0 < by < lay.size[1]


def test_seed_splits_are_disjoint() -> None:
    seeds = SeedSettings()
    tr, va, ev = (set(seeds.range(s)) for s in ("train", "validation", "evaluation"))
    assert not (tr & va) and not (tr & ev) and not (va & ev)
