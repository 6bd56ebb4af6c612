"""Privileged regression targets for encoder pre-training: what one UGV's LiDAR can see.

Pre-training makes the 128-d latent carry what the control tasks need by regressing quantities
the scan actually contains (DESIGN.md section 5, issue 4). All are in the UGV's own robot frame
(x forward, y left, origin at the chassis centre), computed from ``PrivilegedState`` and the
layout geometry. The goal (a floor marking, invisible to a LiDAR) is deliberately not a target.

=================  =====  ===========================================================
target             unit   meaning
=================  =====  ===========================================================
partner_x, _y      m      the other UGV's chassis centre
partner_cos, _sin  -      cos/sin of the other UGV's heading relative to ours
box_x, _y, _z      m      cargo box centre (z: height above the floor)
box_cos2, _sin2    -      cos/sin of TWICE the box's relative yaw (a box looks the same
                          turned by 180 deg, so only the doubled angle is observable)
box_tilt           rad    box tilt from upright
hinge              rad    our plate's hinge angle (seen through the box's pose against us)
clamped            0/1    box held by both plates at its clamped height
contact            0/1    our plate touches the box
free_00.._15       m      free distance from our centre to the nearest wall/shelf footprint
                          per azimuth sector (sector i centred at i * 360/S deg, CCW from
                          forward; minimum over 5 rays across the sector; capped)
aisle_offset       m      signed lateral offset from the current aisle's centreline (left +)
aisle_heading      rad    heading relative to that centreline's direction, in (-pi/2, pi/2]
ahead_m            m      straight-ahead distance until our footprint (0.43 m wide) would
                          touch a wall/shelf, from the nose; capped
=================  =====  ===========================================================

Walls and shelves are taller than the sensor (>= 1.8 m vs ~0.4 m), so "at sensor height" their
footprints are the obstacles; the partner UGV and the box are targets of their own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from simulator.layout import Aisle, Layout, Rect
from simulator.robot import BODY_LENGTH_M, BODY_WIDTH_M
from simulator.world import PrivilegedState

RAYS_PER_SECTOR = 5
AHEAD_RAYS = 5


def target_names(sectors: int) -> tuple[str, ...]:
    """The target vector's layout (column order of the dataset's target arrays)."""
    return (
        "partner_x",
        "partner_y",
        "partner_cos",
        "partner_sin",
        "box_x",
        "box_y",
        "box_z",
        "box_cos2",
        "box_sin2",
        "box_tilt",
        "hinge",
        "clamped",
        "contact",
        *(f"free_{i:02d}" for i in range(sectors)),
        "aisle_offset",
        "aisle_heading",
        "ahead_m",
    )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ray_rect_distances(
    origin: np.ndarray, dirs: np.ndarray, rects: Sequence[Rect], cap: float
) -> np.ndarray:
    """Distance along each unit ray (R, 2) from ``origin`` (R, 2) or (2,) to the first
    axis-aligned footprint it meets (slab method); 0 if the origin is inside one; ``cap`` if
    none within ``cap``."""
    if not rects:
        return np.full(len(dirs), cap)
    c = np.array([(r.cx, r.cy) for r in rects])  # (M, 2)
    h = np.array([(r.sx / 2.0, r.sy / 2.0) for r in rects])
    lo, hi = c - h, c + h
    o = np.broadcast_to(np.asarray(origin, dtype=np.float64), dirs.shape)[:, None, :]  # (R,1,2)
    d = dirs[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo[None] - o) * inv
        t2 = (hi[None] - o) * inv
    # a zero direction component: inside the slab -> no constraint (-inf, inf); outside ->
    # never inside it (both ends +inf makes t_near = +inf > t_far)
    par = d == 0.0
    inside_slab = (o >= lo[None]) & (o <= hi[None])
    t1 = np.where(par, np.where(inside_slab, -np.inf, np.inf), t1)
    t2 = np.where(par, np.inf, t2)
    t_near = np.minimum(t1, t2).max(axis=2)
    t_far = np.maximum(t1, t2).min(axis=2)
    hit = (t_near <= t_far) & (t_far >= 0.0)
    dist = np.where(hit, np.maximum(t_near, 0.0), np.inf).min(axis=1)
    return np.minimum(dist, cap)


def sector_free_distances(
    layout: Layout, x: float, y: float, yaw: float, sectors: int, cap: float
) -> np.ndarray:
    """Free distance per azimuth sector (robot frame), min over ``RAYS_PER_SECTOR`` rays."""
    width = 2.0 * math.pi / sectors
    offs = (np.arange(RAYS_PER_SECTOR) - (RAYS_PER_SECTOR - 1) / 2.0) * width / RAYS_PER_SECTOR
    az = (np.arange(sectors)[:, None] * width + offs[None, :]).reshape(-1) + yaw
    dirs = np.stack([np.cos(az), np.sin(az)], axis=1)
    d = ray_rect_distances(np.array([x, y]), dirs, layout.obstacles, cap)
    return d.reshape(sectors, RAYS_PER_SECTOR).min(axis=1)


def ahead_distance(layout: Layout, x: float, y: float, yaw: float, cap: float) -> float:
    """How far our footprint can move straight ahead before touching a wall/shelf (from the
    nose)."""
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-fwd[1], fwd[0]])
    lat = np.linspace(-BODY_WIDTH_M / 2.0, BODY_WIDTH_M / 2.0, AHEAD_RAYS)
    origins = np.array([x, y]) + fwd * (BODY_LENGTH_M / 2.0) + lat[:, None] * left
    dirs = np.broadcast_to(fwd, (AHEAD_RAYS, 2)).copy()
    return float(ray_rect_distances(origins, dirs, layout.obstacles, cap).min())


def current_aisle(layout: Layout, x: float, y: float, yaw: float) -> Aisle:
    """The aisle we drive in: among the corridors containing us, the one best aligned with our
    heading (crossings belong to two); if none contains us, the nearest centreline."""

    def lateral(a: Aisle) -> float:
        return (y - a.coord) if a.axis == "x" else (x - a.coord)

    def alignment(a: Aisle) -> float:
        return abs(math.cos(yaw)) if a.axis == "x" else abs(math.sin(yaw))

    inside = [
        a
        for a in layout.aisles
        if abs(lateral(a)) <= a.width / 2.0 and a.lo <= a.along(x, y) <= a.hi
    ]
    if inside:
        return max(inside, key=alignment)
    return min(layout.aisles, key=lambda a: abs(lateral(a)))


def aisle_offset_heading(layout: Layout, x: float, y: float, yaw: float) -> tuple[float, float]:
    """(signed lateral offset, left +; relative heading in (-pi/2, pi/2]) to the aisle centreline,
    the centreline's direction taken as the one closer to our heading."""
    a = current_aisle(layout, x, y, yaw)
    direction = 0.0 if a.axis == "x" else math.pi / 2.0
    rel = _wrap(yaw - direction)
    if rel > math.pi / 2.0 or rel <= -math.pi / 2.0:
        direction += math.pi
        rel = _wrap(yaw - direction)
    # the centreline's point level with us, seen from us, lies at -offset along our left
    cx, cy = (x, a.coord) if a.axis == "x" else (a.coord, y)
    ux, uy = math.cos(direction), math.sin(direction)
    offset = -((cx - x) * -uy + (cy - y) * ux)  # our position left of the directed centreline
    return offset, rel


def compute_targets(
    state: PrivilegedState, role: str, *, sectors: int, free_cap_m: float
) -> np.ndarray:
    """The target vector of ``role`` (float32, order of ``target_names(sectors)``)."""
    own = state.robot(role)
    other = state.rear if role == "front" else state.front
    c, s = math.cos(own.yaw), math.sin(own.yaw)

    def to_own(px: float, py: float) -> tuple[float, float]:
        dx, dy = px - own.x, py - own.y
        return c * dx + s * dy, -s * dx + c * dy

    px, py = to_own(other.x, other.y)
    pyaw = _wrap(other.yaw - own.yaw)
    box = state.box
    bx, by = to_own(box.pos[0], box.pos[1])
    byaw = _wrap(box.yaw - own.yaw)
    free = sector_free_distances(state.layout, own.x, own.y, own.yaw, sectors, free_cap_m)
    off, head = aisle_offset_heading(state.layout, own.x, own.y, own.yaw)
    ahead = ahead_distance(state.layout, own.x, own.y, own.yaw, free_cap_m)
    vec = [
        px,
        py,
        math.cos(pyaw),
        math.sin(pyaw),
        bx,
        by,
        box.pos[2],
        math.cos(2.0 * byaw),
        math.sin(2.0 * byaw),
        box.tilt_rad,
        own.hinge_rad,
        1.0 if state.box_clamped else 0.0,
        1.0 if own.plate_force_n > 0.0 else 0.0,
        *free.tolist(),
        off,
        head,
        ahead,
    ]
    return np.asarray(vec, dtype=np.float32)
