"""Pre-training targets on a hand-built state whose answers are known in closed form."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from simulator.layout import Aisle, Layout, Rect, Zone
from simulator.robot import BODY_LENGTH_M
from simulator.world import BoxState, PrivilegedState, RobotState
from training.scan_targets import (
    aisle_offset_heading,
    compute_targets,
    ray_rect_distances,
    sector_free_distances,
    target_names,
)

# A 10 x 4 m corridor along x (walls 0.2 m thick), one row aisle of width 4 along y = 2.
WALLS = (
    Rect(5.0, -0.1, 10.4, 0.2, 2.5),
    Rect(5.0, 4.1, 10.4, 0.2, 2.5),
    Rect(-0.1, 2.0, 0.2, 4.0, 2.5),
    Rect(10.1, 2.0, 0.2, 4.0, 2.5),
)
LAYOUT = Layout(
    seed=0,
    size=(10.0, 4.0),
    walls=WALLS,
    shelves=(),
    aisles=(Aisle("row0", "x", 2.0, 0.0, 10.0, 4.0),),
    zone=Zone(8.0, 2.0, 1.2, 0.0),
    start=(4.0, 2.0, 0.0),
    route=((4.0, 2.0), (8.0, 2.0)),
)


def _make(cls: type, **given: object) -> object:
    """A simulator dataclass from the fields given, any others zero-valued (robust to fields
    the simulator adds later)."""
    zero = {float: 0.0, int: 0, bool: False}
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in given:
            kwargs[f.name] = given[f.name]
        elif "tuple" in str(f.type):
            kwargs[f.name] = (0.0, 0.0, 0.0)
        else:
            kwargs[f.name] = zero.get(f.type if isinstance(f.type, type) else float, 0.0)
    return cls(**kwargs)


def _robot(x: float, y: float, yaw: float, hinge: float = 0.0, force: float = 30.0) -> RobotState:
    return _make(
        RobotState,
        x=x,
        y=y,
        yaw=yaw,
        v=0.5,
        w=0.0,
        hinge_rad=hinge,
        plate_force_n=force,
        command=(0.5, 0.0),
    )  # type: ignore[return-value]


def _state(
    front: RobotState,
    rear: RobotState,
    box_xy: tuple[float, float],
    box_yaw: float,
    clamped: bool = True,
) -> PrivilegedState:
    box = _make(
        BoxState,
        pos=(box_xy[0], box_xy[1], 0.22),
        quat=(0.0, 0.0, 0.0, 1.0),
        yaw=box_yaw,
        tilt_rad=0.0,
        on_floor=False,
    )
    return _make(  # type: ignore[return-value]
        PrivilegedState,
        slot=5,
        sim_time=0.5,
        front=front,
        rear=rear,
        box=box,
        box_clamped=clamped,
        plate_gap_m=0.6,
        clamp_length_m=0.6,
        box_height_nominal_m=0.22,
        front_rear_distance_m=math.hypot(front.x - rear.x, front.y - rear.y),
        box_to_zone_m=4.0,
        front_to_zone_m=4.0,
        box_in_zone=False,
        collided=False,
        goal=(4.0, 0.0, 0.0),
        zone=LAYOUT.zone,
        layout=LAYOUT,
    )


def test_ray_rect_distances_basic_cases() -> None:
    r = (Rect(5.0, 0.0, 2.0, 2.0, 1.0),)
    dirs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    d = ray_rect_distances(np.array([0.0, 0.0]), dirs, r, cap=10.0)
    assert d == pytest.approx([4.0, 10.0, 10.0])
    inside = ray_rect_distances(np.array([5.0, 0.0]), dirs, r, cap=10.0)
    assert inside == pytest.approx([0.0, 0.0, 0.0])
    far = ray_rect_distances(np.array([0.0, 0.0]), dirs[:1], (Rect(50.0, 0.0, 1, 1, 1),), 10.0)
    assert far == pytest.approx([10.0])


def test_targets_of_a_straight_pair_in_the_corridor() -> None:
    # front at (4, 2.3) heading +x; rear 1.36 m behind it; box between them, turned 10 deg
    front = _robot(4.0, 2.3, 0.0, hinge=0.05)
    rear = _robot(2.64, 2.3, 0.0)
    st = _state(front, rear, (3.32, 2.3), math.radians(10.0))
    names = target_names(16)
    t = dict(zip(names, compute_targets(st, "front", sectors=16, free_cap_m=10.0), strict=True))
    assert t["partner_x"] == pytest.approx(-1.36, abs=1e-5)
    assert t["partner_y"] == pytest.approx(0.0, abs=1e-5)
    assert t["partner_cos"] == pytest.approx(1.0) and t["partner_sin"] == pytest.approx(0.0)
    assert t["box_x"] == pytest.approx(-0.68, abs=1e-5) and t["box_z"] == pytest.approx(0.22)
    assert t["box_cos2"] == pytest.approx(math.cos(math.radians(20)), abs=1e-5)
    assert t["box_sin2"] == pytest.approx(math.sin(math.radians(20)), abs=1e-5)
    assert t["hinge"] == pytest.approx(0.05) and t["clamped"] == 1.0 and t["contact"] == 1.0
    # sector 0 looks along +x: the min over its 5 rays (+-9 deg) hits the right wall at x = 10
    assert t["free_00"] == pytest.approx(6.0, abs=1e-4)
    # sector 4 (90 deg, left): the wall face y = 4 is 1.7 m away straight left
    assert t["free_04"] == pytest.approx(1.7, abs=1e-4)
    assert t["free_12"] == pytest.approx(2.3, abs=1e-4)  # right wall face y = 0
    assert t["free_08"] == pytest.approx(4.0, abs=1e-4)  # behind: wall face x = 0
    assert t["aisle_offset"] == pytest.approx(0.3, abs=1e-6)  # left of the centreline y = 2
    assert t["aisle_heading"] == pytest.approx(0.0, abs=1e-9)
    assert t["ahead_m"] == pytest.approx(6.0 - BODY_LENGTH_M / 2.0, abs=1e-4)
    # the rear sees the front 1.36 m ahead and the box 0.68 m ahead
    r = dict(zip(names, compute_targets(st, "rear", sectors=16, free_cap_m=10.0), strict=True))
    assert r["partner_x"] == pytest.approx(1.36, abs=1e-5) and r["box_x"] == pytest.approx(0.68)


def test_targets_rotate_with_the_robot_and_the_box_angle_is_pi_symmetric() -> None:
    front = _robot(4.0, 2.0, math.pi / 2, force=0.0)  # facing +y (left wall 2 m ahead)
    rear = _robot(4.0, 0.64, math.pi / 2)
    st = _state(front, rear, (4.0, 1.32), math.pi / 2 + math.pi, clamped=False)
    names = target_names(8)
    t = dict(zip(names, compute_targets(st, "front", sectors=8, free_cap_m=3.0), strict=True))
    assert t["partner_x"] == pytest.approx(-1.36, abs=1e-5)
    assert t["partner_y"] == pytest.approx(0.0, abs=1e-5)
    assert t["box_cos2"] == pytest.approx(1.0) and t["box_sin2"] == pytest.approx(0.0, abs=1e-6)
    assert t["clamped"] == 0.0 and t["contact"] == 0.0
    assert t["free_00"] == pytest.approx(2.0, abs=1e-4)
    assert t["free_02"] == pytest.approx(3.0)  # left = -x: wall 4 m away, capped at 3
    # heading across the row aisle: relative heading +-90 deg maps into (-pi/2, pi/2]
    off, head = aisle_offset_heading(LAYOUT, 4.0, 2.0, math.pi / 2)
    assert head == pytest.approx(math.pi / 2) and off == pytest.approx(0.0, abs=1e-9)


def test_aisle_heading_flips_direction_instead_of_wrapping() -> None:
    off, head = aisle_offset_heading(LAYOUT, 5.0, 2.4, math.pi - 0.1)  # driving -x, y = 2.4
    assert head == pytest.approx(-0.1, abs=1e-9)
    assert off == pytest.approx(-0.4, abs=1e-9)  # 0.4 m to the right of the -x centreline
    # 4 sectors of 90 deg, rays at -36..36 deg: the sector minimum is the slanted ray to a wall
    free = sector_free_distances(LAYOUT, 5.0, 2.0, 0.0, 4, cap=20.0)
    slant = 2.0 / math.sin(math.radians(36.0))
    assert free == pytest.approx([slant, 2.0, slant, 2.0], abs=1e-6)
