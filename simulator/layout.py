"""Seeded warehouse layouts: walls, shelf rows, aisles, a loading zone and the pair's start pose.

Pure geometry (no PyBullet), so tests, the expert and the renderer can use it directly.

The generator (one ``numpy`` PCG64 stream per seed, so a seed always gives the same layout):

* A rectangular hall with 0.2 m walls. ``n_rows`` (2-4) double-sided shelf rows run along x,
  each 0.9-1.2 m deep, split into 1.8-3.2 m units with small (non-passable) gaps; every row is
  flanked by row aisles 2.8-3.4 m wide (also along the side walls). Cross aisles 3.0-3.6 m wide
  run along y at both ends and, for about half the seeds, through the middle.
* The start is a point on one aisle's centreline, the zone centre a point on another's; the
  reference route runs along centrelines (one turn if the aisles cross, two via the best cross
  aisle if they are parallel). The pair starts facing along the route's first leg. A draw is kept
  only if the route is ``route_length_m`` long (default 8-20 m), its first and last legs are long
  enough to start and finish straight, and the whole train fits behind the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ugvedge.config import SimSettings

WALL_THICKNESS_M = 0.2
WALL_HEIGHT_M = 2.5
TRAIN_BEHIND_FRONT_M = 1.61  # front UGV centre -> back of the rear UGV when straight
MIN_FIRST_LEG_M = 2.6
MIN_LAST_LEG_M = 2.6
MIN_ROOM_PAST_ZONE_M = 1.8  # zone centre -> wall ahead (front UGV's nose is 0.93 m ahead)
MIN_ROOM_BEHIND_M = TRAIN_BEHIND_FRONT_M + 0.5


@dataclass(frozen=True)
class Rect:
    """Axis-aligned box footprint: centre, size (x, y) and height."""

    cx: float
    cy: float
    sx: float
    sy: float
    height: float

    def distance(self, x: float, y: float) -> float:
        """Distance from a point to this footprint (0 inside)."""
        dx = max(abs(x - self.cx) - self.sx / 2.0, 0.0)
        dy = max(abs(y - self.cy) - self.sy / 2.0, 0.0)
        return math.hypot(dx, dy)


@dataclass(frozen=True)
class Aisle:
    """A straight corridor: ``axis`` "x" (row aisle, centre y = coord) or "y" (cross aisle)."""

    name: str
    axis: str
    coord: float
    lo: float
    hi: float
    width: float

    def point(self, s: float) -> tuple[float, float]:
        return (s, self.coord) if self.axis == "x" else (self.coord, s)

    def along(self, x: float, y: float) -> float:
        return x if self.axis == "x" else y


@dataclass(frozen=True)
class Zone:
    """Square loading zone (visual only) and the heading the pair arrives with."""

    cx: float
    cy: float
    size: float
    yaw: float

    def contains(self, x: float, y: float) -> bool:
        h = self.size / 2.0
        return abs(x - self.cx) <= h and abs(y - self.cy) <= h


@dataclass(frozen=True)
class Layout:
    """One warehouse: everything the world builds and the expert plans on."""

    seed: int
    size: tuple[float, float]
    walls: tuple[Rect, ...]
    shelves: tuple[Rect, ...]
    aisles: tuple[Aisle, ...]
    zone: Zone
    start: tuple[float, float, float]  # front UGV centre x, y and heading
    route: tuple[tuple[float, float], ...]  # centreline waypoints: start, corners, zone centre
    turns: int = field(default=0)

    @property
    def obstacles(self) -> tuple[Rect, ...]:
        return self.walls + self.shelves

    @property
    def route_length(self) -> float:
        pts = np.asarray(self.route)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def clearance(self, x: float, y: float) -> float:
        """Distance from a point to the nearest wall or shelf."""
        return min(r.distance(x, y) for r in self.obstacles)


def generate_layout(seed: int, sim: SimSettings) -> Layout:
    """The layout of ``seed`` (deterministic); see the module docstring for the rules."""
    rng = np.random.default_rng([int(seed), 0x5EED])
    lo_len, hi_len = sim.route_length_m
    for _ in range(50):
        hall = _sample_hall(rng)
        for _ in range(200):
            found = _sample_task(rng, hall, lo_len, hi_len)
            if found is not None:
                start, route = found
                zone_yaw = _heading(route[-2], route[-1])
                zone = Zone(route[-1][0], route[-1][1], sim.zone_size_m, zone_yaw)
                return Layout(
                    seed=int(seed),
                    size=hall.size,
                    walls=hall.walls,
                    shelves=hall.shelves,
                    aisles=hall.aisles,
                    zone=zone,
                    start=start,
                    route=tuple(route),
                    turns=len(route) - 2,
                )
    raise RuntimeError(f"no feasible layout found for seed {seed} with routes {sim.route_length_m}")


@dataclass(frozen=True)
class _Hall:
    size: tuple[float, float]
    walls: tuple[Rect, ...]
    shelves: tuple[Rect, ...]
    aisles: tuple[Aisle, ...]


def _sample_hall(rng: np.random.Generator) -> _Hall:
    n_rows = int(rng.integers(2, 5))
    depths = rng.uniform(0.9, 1.2, n_rows)
    row_aisle_w = rng.uniform(2.8, 3.4, n_rows + 1)
    cross_w = rng.uniform(3.0, 3.6, 3)
    mid = bool(rng.random() < 0.5)
    block_len = rng.uniform(4.5, 7.5, 2) if mid else rng.uniform(9.0, 15.0, 1)
    # x layout: cross aisle, block, (cross aisle, block), cross aisle
    xs: list[tuple[str, float]] = [("cross", float(cross_w[0])), ("block", float(block_len[0]))]
    if mid:
        xs += [("cross", float(cross_w[1])), ("block", float(block_len[1]))]
    xs += [("cross", float(cross_w[2]))]
    lx = float(sum(w for _, w in xs))
    ly = float(row_aisle_w.sum() + depths.sum())
    aisles: list[Aisle] = []
    shelves: list[Rect] = []
    # row aisles and shelf rows along y
    y = 0.0
    rows_y: list[tuple[float, float]] = []
    for i in range(n_rows + 1):
        w = float(row_aisle_w[i])
        aisles.append(Aisle(f"row{i}", "x", float(y + w / 2.0), 0.0, float(lx), w))
        y += w
        if i < n_rows:
            rows_y.append((y, float(depths[i])))
            y += float(depths[i])
    x = 0.0
    k = 0
    for kind, w in xs:
        if kind == "cross":
            aisles.append(Aisle(f"cross{k}", "y", float(x + w / 2.0), 0.0, float(ly), float(w)))
            k += 1
        else:
            for y0, d in rows_y:
                shelves.extend(_shelf_units(rng, x, x + w, y0, d))
        x += w
    t = WALL_THICKNESS_M
    h = WALL_HEIGHT_M
    walls = (
        Rect(lx / 2.0, -t / 2.0, lx + 2 * t, t, h),
        Rect(lx / 2.0, ly + t / 2.0, lx + 2 * t, t, h),
        Rect(-t / 2.0, ly / 2.0, t, ly, h),
        Rect(lx + t / 2.0, ly / 2.0, t, ly, h),
    )
    return _Hall((float(lx), ly), walls, tuple(shelves), tuple(aisles))


def _shelf_units(
    rng: np.random.Generator, x0: float, x1: float, y0: float, depth: float
) -> list[Rect]:
    """One shelf row between x0 and x1 as units of random length with small gaps."""
    units: list[Rect] = []
    height = float(rng.uniform(1.8, 2.4))
    x = x0
    while x1 - x > 0.5:
        length = float(min(rng.uniform(1.8, 3.2), x1 - x))
        if x1 - (x + length) < 1.0:  # do not leave a stub
            length = x1 - x
        units.append(Rect(x + length / 2.0, y0 + depth / 2.0, length, depth, height))
        x += length + float(rng.uniform(0.05, 0.2))
    return units


def _sample_task(
    rng: np.random.Generator, hall: _Hall, lo_len: float, hi_len: float
) -> tuple[tuple[float, float, float], list[tuple[float, float]]] | None:
    """Draw a start point and a zone centre on two different aisles; None if they don't fit."""
    a_i, b_i = rng.choice(len(hall.aisles), size=2, replace=False)
    a, b = hall.aisles[int(a_i)], hall.aisles[int(b_i)]
    sa = float(rng.uniform(a.lo + 0.5, a.hi - 0.5))
    sb = float(rng.uniform(b.lo + 0.5, b.hi - 0.5))
    s, g = a.point(sa), b.point(sb)
    route = _route(hall, a, s, b, g)
    if route is None:
        return None
    legs = [math.dist(p0, p1) for p0, p1 in zip(route, route[1:], strict=False)]
    total = sum(legs)
    if not lo_len <= total <= hi_len:
        return None
    if legs[0] < MIN_FIRST_LEG_M or legs[-1] < MIN_LAST_LEG_M:
        return None
    if any(leg < 3.4 for leg in legs[1:-1]):
        return None
    yaw = _heading(route[0], route[1])
    # room behind the start (the train extends backwards along aisle a) and past the zone
    back = sa - a.lo if _sign_along(a, yaw) > 0 else a.hi - sa
    ahead_yaw = _heading(route[-2], route[-1])
    ahead = b.hi - sb if _sign_along(b, ahead_yaw) > 0 else sb - b.lo
    if back < MIN_ROOM_BEHIND_M or ahead < MIN_ROOM_PAST_ZONE_M:
        return None
    return (s[0], s[1], yaw), route


def _route(
    hall: _Hall, a: Aisle, s: tuple[float, float], b: Aisle, g: tuple[float, float]
) -> list[tuple[float, float]] | None:
    """Shortest centreline route with at most two turns from s (on a) to g (on b)."""
    if a.axis != b.axis:
        corner = (b.coord, a.coord) if a.axis == "x" else (a.coord, b.coord)
        return [s, corner, g]
    best: list[tuple[float, float]] | None = None
    best_len = math.inf
    for c in hall.aisles:
        if c.axis == a.axis:
            continue
        if a.axis == "x":
            c1, c2 = (c.coord, a.coord), (c.coord, b.coord)
        else:
            c1, c2 = (a.coord, c.coord), (b.coord, c.coord)
        length = math.dist(s, c1) + math.dist(c1, c2) + math.dist(c2, g)
        if length < best_len:
            best, best_len = [s, c1, c2, g], length
    return best


def _heading(p0: tuple[float, float], p1: tuple[float, float]) -> float:
    return math.atan2(p1[1] - p0[1], p1[0] - p0[0])


def _sign_along(aisle: Aisle, yaw: float) -> float:
    return math.cos(yaw) if aisle.axis == "x" else math.sin(yaw)
