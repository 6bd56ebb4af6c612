"""The Jackal-class clamp URDFs: dimensions, mass, hinge limits and damping as specified."""

from __future__ import annotations

import math

import pybullet as p
import pytest

from simulator.robot import (
    BODY_HEIGHT_M,
    BODY_LENGTH_M,
    BODY_WIDTH_M,
    HINGE_HEIGHT_M,
    HINGE_OFFSET_M,
    LIDAR_LINK,
    PLATE_JOINT,
    DiffDrive,
    load_robot,
    total_mass,
)
from ugvedge.config import SimSettings


@pytest.fixture()
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)


@pytest.mark.parametrize("role", ["front", "rear"])
def test_dimensions_mass_and_hinge(client: int, role: str) -> None:
    sim = SimSettings()
    body = load_robot(role, 0.0, 0.0, 0.0, sim, client)
    assert total_mass(body, client) == pytest.approx(17.0, abs=1e-9)
    lo, hi = p.getAABB(body, -1, physicsClientId=client)  # chassis + wheels (+ plate arm)
    # collision AABBs carry a small margin; the arm reaches out to the hinge
    assert hi[1] - lo[1] == pytest.approx(BODY_WIDTH_M, abs=0.01)
    assert hi[2] - lo[2] == pytest.approx(BODY_HEIGHT_M, abs=0.01)
    assert lo[2] == pytest.approx(0.0, abs=0.005)  # wheels stand on the floor
    arm_side = -1 if role == "front" else 1
    body_end = hi[0] if role == "front" else -lo[0]
    assert body_end == pytest.approx(BODY_LENGTH_M / 2, abs=0.005)
    info = p.getJointInfo(body, PLATE_JOINT, physicsClientId=client)
    assert info[2] == p.JOINT_REVOLUTE and tuple(info[13]) == (0.0, 0.0, 1.0)
    assert info[8] == pytest.approx(-math.radians(sim.hinge_limit_deg), abs=1e-3)
    assert info[9] == pytest.approx(math.radians(sim.hinge_limit_deg), abs=1e-3)
    assert info[14][0] == pytest.approx(arm_side * HINGE_OFFSET_M)
    assert info[14][2] + 0.155 == pytest.approx(HINGE_HEIGHT_M)
    assert p.getDynamicsInfo(body, PLATE_JOINT, physicsClientId=client)[0] == pytest.approx(0.5)
    lidar_z = p.getLinkState(body, LIDAR_LINK, physicsClientId=client)[4][2]
    assert lidar_z > BODY_HEIGHT_M  # mounted on top


def test_hinge_is_passive_limited_and_damped(client: int) -> None:
    """Torque on the plate: it turns at torque / damping, stops at the limit, has no spring."""
    sim = SimSettings()
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.createMultiBody(
        0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client
    )
    body = load_robot("front", 0.0, 0.0, 0.0, sim, client)

    def run(torque: float, steps: int) -> list[tuple[float, float]]:
        out = []
        for _ in range(steps):
            p.setJointMotorControl2(
                body, PLATE_JOINT, p.TORQUE_CONTROL, force=torque, physicsClientId=client
            )
            p.stepSimulation(physicsClientId=client)
            out.append(p.getJointState(body, PLATE_JOINT, physicsClientId=client)[:2])
        return out

    slow = run(0.3, 60)  # 0.25 s: far from the limit
    assert slow[-1][1] == pytest.approx(0.3 / sim.hinge_damping_nms, rel=0.1)
    hard = run(3.0, 240)
    limit = math.radians(sim.hinge_limit_deg)
    assert max(q for q, _ in hard) <= limit + math.radians(2.0)
    assert hard[-1][0] >= limit - math.radians(1.0)
    rest = run(0.0, 120)  # passive: no motor, no spring pulls it back
    assert rest[-1][0] == pytest.approx(hard[-1][0], abs=math.radians(2.0))
    assert abs(rest[-1][1]) < 0.01


def test_hinge_limit_follows_the_setting(client: int) -> None:
    body = load_robot("rear", 0.0, 0.0, 0.0, SimSettings(hinge_limit_deg=10.0), client)
    for _ in range(240):
        p.setJointMotorControl2(
            body, PLATE_JOINT, p.TORQUE_CONTROL, force=-3.0, physicsClientId=client
        )
        p.stepSimulation(physicsClientId=client)
    q = p.getJointState(body, PLATE_JOINT, physicsClientId=client)[0]
    assert q == pytest.approx(-math.radians(10.0), abs=math.radians(2.0))


def test_drive_tracks_commands_and_pushing_saturates(client: int) -> None:
    sim = SimSettings()
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.createMultiBody(
        0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client
    )
    body = load_robot("front", 0.0, 0.0, 0.0, sim, client)
    drive = DiffDrive(body, sim, client)
    for _ in range(240):  # 1 s: ramp at 1 m/s^2, then track
        drive.apply(0.5, 0.5)
        p.stepSimulation(physicsClientId=client)
    lin, ang = p.getBaseVelocity(body, physicsClientId=client)
    assert math.hypot(lin[0], lin[1]) == pytest.approx(0.5, abs=0.02)
    assert ang[2] == pytest.approx(0.5, abs=0.02)
    # against a wall the motors give their current-limited force and no more
    wall = p.createMultiBody(
        0,
        p.createCollisionShape(p.GEOM_BOX, halfExtents=(0.1, 2, 1), physicsClientId=client),
        basePosition=(0.5, 0, 1),
        physicsClientId=client,
    )
    assert wall >= 0
    p.resetBasePositionAndOrientation(body, (0, 0, 0.155), (0, 0, 0, 1), physicsClientId=client)
    p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=client)
    for _ in range(480):
        drive.apply(1.0, 0.0)
        p.stepSimulation(physicsClientId=client)
    left, right = drive.last_forces
    assert left + right == pytest.approx(sim.drive_force_max_n, rel=1e-6)
    pos = p.getBasePositionAndOrientation(body, physicsClientId=client)[0]
    assert pos[0] < 0.5 - 0.1 - 0.25 + 0.01  # stopped at the wall
