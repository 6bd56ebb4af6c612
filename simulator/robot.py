"""Jackal-class clamp UGVs: URDF loading and the drive model that turns (v, w) into forces.

Drive model (an "equivalent drive model", chosen because PyBullet's wheel-floor contact is noisy
and makes skid-steer turning and pushing irregular between seeds):

* The four wheels are collision shapes with **zero** friction against the floor; the floor only
  carries the weight. Traction is applied as external forces on the chassis each 240 Hz step.
* **Motor driver.** Commanded (v, w) is ramped at the driver's acceleration limits into a setpoint
  (``accel_max_mps2``, ``yaw_accel_max_radps2``), as a real base controller does.
* **Motors.** Each side's drive force is an open-loop-voltage DC motor: proportional to the speed
  error, ``b (v_sp - v)`` (back-EMF), with the yaw loop ``k_w (w_sp - w)`` (IMU yaw-rate feedback
  plus skid-steer scrub stiffness); left/right forces ``F/2 -+ tau/B`` are each clipped at the
  current-limited traction ``drive_force_max_n / 2``. So pushing the box costs force: a loaded
  robot runs slower than commanded, and two robots pushing against each other through the box
  settle at a clamp force set by their speed difference (``b dv / 2``), capped by the limit.
* **Tyres.** Lateral slip at the chassis is resisted by a grip force that kills lateral velocity
  within ~20 ms, capped at ``lateral_grip_mu * m g``: a hard enough side push makes it slide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pybullet as p

from ugvedge.config import SimSettings

ASSETS = Path(__file__).resolve().parent / "assets"
URDF = {"front": ASSETS / "jackal_clamp_front.urdf", "rear": ASSETS / "jackal_clamp_rear.urdf"}

# Geometry of the URDFs (checked against the loaded bodies in tests/simulator/test_robot.py).
BODY_LENGTH_M = 0.508
BODY_WIDTH_M = 0.430
BODY_HEIGHT_M = 0.250
BASE_HEIGHT_M = 0.155  # base_link origin above the floor (chassis centre)
HINGE_OFFSET_M = 0.354  # base_link origin -> plate hinge axis, along x
HINGE_HEIGHT_M = 0.220  # hinge (and clamp) height above the floor
PLATE_THICKNESS_M = 0.02  # hinge axis lies on the plate's outer face
LIDAR_LINK = 0
PLATE_JOINT = 1
GRAVITY = 9.81


def yaw_of(quat_xyzw: tuple[float, float, float, float] | list[float]) -> float:
    """Heading (rotation about z) of a quaternion."""
    x, y, z, w = quat_xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap(angle: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def load_robot(role: str, x: float, y: float, yaw: float, sim: SimSettings, client: int) -> int:
    """Load one clamp UGV standing on the floor at (x, y, yaw); plate hinge passive and damped."""
    quat = p.getQuaternionFromEuler((0.0, 0.0, yaw), physicsClientId=client)
    body = p.loadURDF(
        str(URDF[role]),
        (x, y, BASE_HEIGHT_M),
        quat,
        flags=p.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=client,
    )
    p.changeDynamics(body, -1, lateralFriction=0.0, physicsClientId=client)  # see module doc
    p.changeDynamics(body, LIDAR_LINK, lateralFriction=0.0, physicsClientId=client)
    p.changeDynamics(
        body,
        PLATE_JOINT,
        lateralFriction=sim.plate_friction,
        jointDamping=sim.hinge_damping_nms,
        jointLowerLimit=-math.radians(sim.hinge_limit_deg),
        jointUpperLimit=math.radians(sim.hinge_limit_deg),
        physicsClientId=client,
    )
    # PyBullet puts a velocity motor on every joint by default; a passive hinge has none.
    p.setJointMotorControl2(
        body, PLATE_JOINT, p.VELOCITY_CONTROL, force=0.0, physicsClientId=client
    )
    return body


def total_mass(body: int, client: int) -> float:
    """Sum of the masses of every link of a body."""
    n = p.getNumJoints(body, physicsClientId=client)
    return sum(p.getDynamicsInfo(body, i, physicsClientId=client)[0] for i in range(-1, n))


@dataclass
class DriveState:
    """Motor-driver setpoints of one robot (what its firmware is currently tracking)."""

    v_sp: float = 0.0
    w_sp: float = 0.0


class DiffDrive:
    """Force/torque-limited differential drive of one robot (see the module docstring)."""

    def __init__(self, body: int, sim: SimSettings, client: int) -> None:
        self.body = body
        self.client = client
        self.mass = total_mass(body, client)
        self.dt = 1.0 / sim.physics_hz
        self.b_side = sim.drive_gain_n_per_mps / 2.0
        self.k_w = sim.drive_yaw_gain_nm_per_radps
        self.f_side = sim.drive_force_max_n / 2.0
        self.half_track = sim.track_width_m / 2.0
        self.dv = sim.accel_max_mps2 * self.dt
        self.dw = sim.yaw_accel_max_radps2 * self.dt
        self.f_lat_max = sim.lateral_grip_mu * self.mass * GRAVITY
        self.lat_gain = self.mass / 0.02
        self.state = DriveState()
        self.last_forces = (0.0, 0.0)  # (left, right) N, for effort accounting

    def apply(self, v_cmd: float, w_cmd: float) -> None:
        """Advance the driver setpoint one physics step and apply this step's forces."""
        s = self.state
        s.v_sp += max(-self.dv, min(self.dv, v_cmd - s.v_sp))
        s.w_sp += max(-self.dw, min(self.dw, w_cmd - s.w_sp))
        c = self.client
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=c)
        yaw = yaw_of(orn)
        cy, sy = math.cos(yaw), math.sin(yaw)
        v = lin[0] * cy + lin[1] * sy
        v_lat = -lin[0] * sy + lin[1] * cy
        f_lin = 2.0 * self.b_side * (s.v_sp - v)
        tau = self.k_w * (s.w_sp - ang[2])
        f_l = max(-self.f_side, min(self.f_side, 0.5 * f_lin - tau / (2.0 * self.half_track)))
        f_r = max(-self.f_side, min(self.f_side, 0.5 * f_lin + tau / (2.0 * self.half_track)))
        f_lat = max(-self.f_lat_max, min(self.f_lat_max, -self.lat_gain * v_lat))
        fwd = f_l + f_r
        p.applyExternalForce(
            self.body,
            -1,
            (cy * fwd - sy * f_lat, sy * fwd + cy * f_lat, 0.0),
            pos,
            p.WORLD_FRAME,
            physicsClientId=c,
        )
        p.applyExternalTorque(
            self.body,
            -1,
            (0.0, 0.0, (f_r - f_l) * self.half_track),
            p.WORLD_FRAME,
            physicsClientId=c,
        )
        self.last_forces = (f_l, f_r)
