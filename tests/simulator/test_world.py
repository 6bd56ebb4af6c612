"""WarehouseWorld behaviour: determinism, clamp physics, outcomes, command timing, scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator.expert import ExpertController
from simulator.quiet import import_pybullet_quietly
from ugvedge.config import SimSettings

import_pybullet_quietly()
from simulator.world import WarehouseWorld  # noqa: E402

SEED = 200_000


@pytest.fixture()
def world():
    w = WarehouseWorld(SimSettings())
    yield w
    w.close()


def _rollout(w: WarehouseWorld, seed: int, slots: int) -> np.ndarray:
    w.reset(seed)
    ctrl = ExpertController(w.sim)
    rows = []
    for _ in range(slots):
        st = w.state()
        for role, (lin, ang) in ctrl.act(st).items():
            w.set_command(role, lin, ang, st.sim_time)
        w.step_slot()
        st = w.state()
        rows.append([st.front.x, st.front.y, st.front.yaw, st.rear.x, st.rear.y, *st.box.pos])
    return np.asarray(rows)


def test_same_seed_same_trajectory(world: WarehouseWorld) -> None:
    a = _rollout(world, SEED, 40)
    b = _rollout(world, SEED, 40)  # same world re-reset
    other = WarehouseWorld(SimSettings())
    try:
        c = _rollout(other, SEED, 40)  # a fresh physics client
    finally:
        other.close()
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    d = _rollout(world, SEED + 1, 40)
    assert not np.allclose(a[:, :2], d[:, :2])


def test_reset_clamps_the_box_off_the_floor(world: WarehouseWorld) -> None:
    world.reset(SEED)
    st = world.state()
    assert st.box_clamped and not st.box.on_floor
    assert st.box.pos[2] == pytest.approx(0.22, abs=0.005)  # 7 cm of air under it
    assert st.front.plate_force_n > 30 and st.rear.plate_force_n > 30
    assert st.plate_gap_m == pytest.approx(st.clamp_length_m, abs=0.005)
    assert st.slot == 0 and st.sim_time == 0.0 and world.outcome() is None


def test_box_drops_when_rear_backs_away(world: WarehouseWorld) -> None:
    world.reset(SEED)
    world.set_command("front", 0.5, 0.0, 0.0)
    world.set_command("rear", -0.3, 0.0, 0.0)
    for _ in range(20):
        world.step_slot()
        if world.outcome() is not None:
            break
    out = world.outcome()
    assert out is not None and not out.success and out.reason == "box_dropped"
    assert world.slot <= 10
    st = world.state()
    assert st.rear.plate_force_n == 0.0 and not st.box_clamped


def test_box_drops_without_enough_push(world: WarehouseWorld) -> None:
    """Rear only matching the front's speed gives no clamp force: friction alone can't hold 4 kg."""
    world.reset(SEED)
    world.set_command("front", 0.5, 0.0, 0.0)
    world.set_command("rear", 0.5, 0.0, 0.0)
    for _ in range(30):
        world.step_slot()
        if world.outcome() is not None:
            break
    assert world.outcome() is not None and world.outcome().reason == "box_dropped"


def test_box_falls_when_the_pair_misaligns(world: WarehouseWorld) -> None:
    """The front turns with the route while the rear keeps pushing straight: the pair folds."""
    world.reset(200_005)
    ctrl = ExpertController(world.sim)
    while world.outcome() is None:
        st = world.state()
        cmds = ctrl.act(st)
        world.set_command("front", *cmds["front"], st.sim_time)
        world.set_command("rear", cmds["rear"][0], 0.0, st.sim_time)  # no steering
        world.step_slot()
    assert world.outcome().reason == "box_dropped"


def test_driving_into_the_wall_is_a_collision(world: WarehouseWorld) -> None:
    """Straight ahead from the start is the end wall of the start aisle."""
    world.reset(SEED)
    world.set_command("front", 1.0, 0.0, 0.0)
    world.set_command("rear", 1.2, 0.0, 0.0)
    while world.outcome() is None:
        world.step_slot()
    assert world.outcome().reason == "collision"
    st = world.state()
    assert st.collided and world.layout is not None
    assert world.layout.clearance(st.front.x, st.front.y) < 0.35  # its centre is by the wall


def test_success_and_timeout(world: WarehouseWorld) -> None:
    world.reset(200_005)  # a short route (9 m)
    ctrl = ExpertController(world.sim)
    while world.outcome() is None:
        st = world.state()
        for role, (lin, ang) in ctrl.act(st).items():
            world.set_command(role, lin, ang, st.sim_time)
        world.step_slot()
    st = world.state()
    assert world.outcome().success and world.outcome().reason == "success"
    assert st.box_in_zone and st.box_clamped and world.slot < world.sim.max_slots
    with pytest.raises(RuntimeError, match="episode is over"):
        world.step_slot()
    short = WarehouseWorld(SimSettings(max_slots=5))
    try:
        short.reset(SEED)
        for _ in range(5):
            short.step_slot()
        assert short.outcome().reason == "timeout" and short.slot == 5
    finally:
        short.close()


def test_command_takes_effect_at_its_apply_time(world: WarehouseWorld) -> None:
    """A turn command applied at t = 0.25 s: heading unchanged before, changing after."""
    world.reset(SEED)
    yaw0 = world.state().front.yaw
    world.set_command("front", 0.0, 1.0, 0.25)
    world.step_slot()
    world.step_slot()  # t = 0.2
    assert world.state().front.yaw == pytest.approx(yaw0, abs=1e-4)
    world.step_slot()  # t = 0.3: 0.05 s of ramping turn
    yaw_late = world.state().front.yaw - yaw0
    assert abs(yaw_late) > 1e-3
    # the same command applied at 0.2 s has turned for longer by t = 0.3
    world.reset(SEED)
    world.set_command("front", 0.0, 1.0, 0.2)
    for _ in range(3):
        world.step_slot()
    assert world.state().front.yaw - yaw0 > yaw_late + 1e-3
    # until a command applies, the previous one holds
    assert world.state().rear.command == (world.sim.clamp_preload_mps, 0.0)


def test_late_command_for_an_older_slot_is_dropped_and_counted(world: WarehouseWorld) -> None:
    """Slot 0's command held 250 ms on the uplink lands after slot 1's (10 ms): it answers an
    older slot than the one in force, so it is discarded (counted), not applied over it."""
    world.reset(SEED)
    assert world.set_command("front", 0.0, 1.0, 0.25, slot=0)
    world.step_slot()
    assert world.set_command("front", 0.0, -1.0, world.sim_time + 0.01, slot=1)
    world.step_slot()  # t = 0.2: slot 1's command in force
    assert world.state().front.command == (0.0, -1.0)
    world.step_slot()  # t = 0.3: slot 0's apply time passed
    assert world.state().front.command == (0.0, -1.0)
    assert world.stale_commands == {"front": 1, "rear": 0}
    # a command for an older slot than the one in force is refused at once, and counted
    assert not world.set_command("front", 0.0, 0.5, world.sim_time, slot=0)
    world.step_slot()
    assert world.state().front.command == (0.0, -1.0)
    assert world.stale_commands["front"] == 2 and world.stale_commands_total == 2
    # the same slot replaces the command in force; the default slot is the current one
    assert world.set_command("front", 0.0, 0.2, world.sim_time, slot=1)
    assert world.set_command("rear", 0.4, 0.0, world.sim_time)
    world.step_slot()
    st = world.state()
    assert st.front.command == (0.0, 0.2) and st.rear.command == (0.4, 0.0)
    world.reset(SEED)  # counted per episode; the total stays
    assert world.stale_commands == {"front": 0, "rear": 0} and world.stale_commands_total == 2


def test_commands_in_slot_order_all_apply(world: WarehouseWorld) -> None:
    """An older slot's command that lands before the newer one's is applied, then replaced."""
    world.reset(SEED)
    world.set_command("front", 0.0, 1.0, 0.12, slot=0)
    world.step_slot()
    world.set_command("front", 0.0, -1.0, 0.15, slot=1)
    world.step_slot()
    assert world.state().front.command == (0.0, -1.0)
    assert world.stale_commands == {"front": 0, "rear": 0}


def test_set_command_refuses_bad_input(world: WarehouseWorld) -> None:
    world.reset(SEED)
    with pytest.raises(ValueError, match="role"):
        world.set_command("middle", 0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        world.set_command("front", math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        world.set_command("rear", 0.1, 0.0, math.inf)
    world.set_command("front", 9.0, -9.0, 0.0)  # clipped to the hardware limits
    world.step_slot()
    assert world.state().front.command == (2.0, -2.0)


def test_goal_vector_follows_the_route(world: WarehouseWorld) -> None:
    """Route distance left shrinks as the front drives; the bearing points at the carrot."""
    world.reset(SEED)
    st = world.state()
    dist0, bearing, heading_err = world.goal_vector()
    route_len = sum(
        math.dist(a, b) for a, b in zip(world.layout.route, world.layout.route[1:], strict=False)
    )
    assert dist0 == pytest.approx(route_len, abs=1.0)  # fillets shorten it a little
    assert dist0 <= route_len + 1e-6
    assert abs(bearing) < 0.3 and abs(heading_err) < 0.3  # the pair starts along the first leg
    cx, cy, _ = world._route.carrot()
    carrot_bearing = math.atan2(cy - st.front.y, cx - st.front.x) - st.front.yaw
    assert math.remainder(bearing - carrot_bearing, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    for _ in range(20):
        world.set_command("front", 0.5, 0.0, world.sim_time)
        world.set_command("rear", 0.7, 0.0, world.sim_time)
        world.step_slot()
    dist1 = world.goal_vector()[0]
    assert dist0 - dist1 == pytest.approx(0.5 * 2.0, abs=0.35)  # about v * t along the route


def test_scan_is_in_the_robot_frame_and_skips_own_body() -> None:
    w = WarehouseWorld(SimSettings(lidar_preset="light"))
    try:
        w.reset(SEED)
        for role, ahead in (("front", -1.0), ("rear", 1.0)):
            pts = w.scan(role)
            assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) > 1000
            # nothing inside the own chassis footprint (own body excluded, not hit)
            inside = (np.abs(pts[:, 0]) < 0.25) & (np.abs(pts[:, 1]) < 0.2) & (pts[:, 2] > -0.15)
            assert not inside.any()
            # the box top (0.37 m above the floor = 0.215 m in base_link) is seen toward the box
            top = pts[
                (np.abs(pts[:, 1]) < 0.15) & (ahead * pts[:, 0] > 0.3) & (ahead * pts[:, 0] < 1.0)
            ]
            assert len(top) > 0
            assert np.median(top[:, 2]) == pytest.approx(0.215, abs=0.02)
            # the floor lies 0.155 m below base_link
            floor = pts[pts[:, 2] < -0.1]
            assert np.median(floor[:, 2]) == pytest.approx(-0.155, abs=0.01)
    finally:
        w.close()
