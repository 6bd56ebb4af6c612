"""The PyBullet warehouse world of one UGV pair (COMMON.md "Simulator API").

Physics truth for everything else in ugvedge: two Jackal-class UGVs (simulator/robot.py) clamp a
4 kg cargo box between their hinged plates, held **only by contact and friction**, 7 cm above the
floor; the warehouse comes from simulator/layout.py. Commands take effect at their apply time,
rounded up to the 240 Hz physics step, inside the 0.1 s slot; until then the previous one holds.
Every command carries the slot it answers: one for an older slot than the command already in
force is discarded and counted (``stale_commands``), as a robot driver drops a command older than
the one it runs. Commands are ordered by apply time, so without this a slot-t command held
longer on the uplink than slot t + 1's (T_up(t) > slot + T_up(t + 1)) would override the newer.

Clamp. The box is lifted: its weight (39 N) hangs on the two plate contacts by friction (pad
mu = 0.7), so the rear UGV must keep pushing (about 28 N of clamp force at least). At reset a
"loader" holds the box up while the rear UGV ramps to ``clamp_preload_mps`` against the front one,
then lets go; the episode starts with the box clamped and the commands front (0, 0), rear
(preload, 0) in force. If the rear stops pushing, or the pair folds past what the hinges and
friction hold, the box slips and falls: ``box_dropped``.

Outcome, checked after every slot: ``collision`` if any UGV part or the box touched a wall or a
shelf during the slot (checked every physics step); ``box_dropped`` if the box touches the floor,
sinks 5 cm below its clamped height or tilts over 30 deg; ``success`` if the box centre is in the
loading zone while clamped (touching both plates, within 3 cm of its clamped height, tilt under
15 deg); ``timeout`` after ``max_slots``.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import pybullet as p

from simulator.layout import Layout, Zone, generate_layout
from simulator.robot import (
    HINGE_HEIGHT_M,
    HINGE_OFFSET_M,
    LIDAR_LINK,
    PLATE_JOINT,
    PLATE_THICKNESS_M,
    DiffDrive,
    load_robot,
    yaw_of,
)
from simulator.route import RouteTracker
from ugvedge.config import ROLES, SimSettings

if TYPE_CHECKING:
    from simulator.lidar import Lidar

Mode = Literal["direct", "shared_memory_server", "gui"]

DROP_SINK_M = 0.05
DROP_TILT_RAD = math.radians(30.0)
CLAMP_SINK_M = 0.03
CLAMP_TILT_RAD = math.radians(15.0)
CLAMP_MIN_FORCE_N = 1.0
FORCE_SAMPLE_EVERY = 2  # plate forces are averaged over every 2nd physics step of a slot
SETTLE_STEPS = 96  # 0.4 s loader phase at reset (not part of the episode clock)
SETTLE_RELEASE_STEPS = 36  # the loader's support ramps to zero over the last 0.15 s

SHELF_RGBA = (0.85, 0.45, 0.15, 1.0)
WALL_RGBA = (0.62, 0.62, 0.66, 1.0)
FLOOR_RGBA = (0.80, 0.80, 0.78, 1.0)
ZONE_RGBA = (1.0, 0.85, 0.0, 1.0)
BOX_RGBA = (0.72, 0.53, 0.32, 1.0)


@dataclass(frozen=True)
class Outcome:
    """How an episode ended."""

    success: bool
    reason: Literal["success", "box_dropped", "collision", "timeout"]


@dataclass(frozen=True)
class RobotState:
    """Planar pose and velocity of one UGV plus its plate hinge."""

    x: float
    y: float
    yaw: float
    v: float  # forward speed (m/s, robot frame)
    w: float  # yaw rate (rad/s)
    hinge_rad: float  # plate angle relative to the chassis
    plate_force_n: float  # plate-box normal force, mean over the last slot's physics steps
    command: tuple[float, float]  # (linear, angular) in force now


@dataclass(frozen=True)
class BoxState:
    """Cargo box pose: centre position (incl. height), heading and tilt from upright."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    yaw: float
    tilt_rad: float
    on_floor: bool
    lin_vel: tuple[float, float, float]
    yaw_rate: float


@dataclass(frozen=True)
class PrivilegedState:
    """Ground truth for rewards and the expert only (never a policy's observation)."""

    slot: int
    sim_time: float
    front: RobotState
    rear: RobotState
    box: BoxState
    box_clamped: bool
    plate_gap_m: float  # distance between the plates' inner faces
    clamp_length_m: float  # the box length those faces should hold
    box_height_nominal_m: float
    front_rear_distance_m: float
    box_to_zone_m: float
    front_to_zone_m: float
    box_in_zone: bool
    collided: bool
    goal: tuple[float, float, float]  # front UGV's goal vector (distance, bearing, heading error)
    zone: Zone
    layout: Layout

    def robot(self, role: str) -> RobotState:
        return self.front if role == "front" else self.rear


@dataclass
class _Command:
    apply_at: float
    linear: float
    angular: float
    slot: int  # the slot the command answers


RESET_COMMAND_SLOT = -1  # the commands in force after reset answer no slot


class WarehouseWorld:
    """One pair's world in its own physics client (DIRECT by default, or a shared-memory server)."""

    def __init__(self, sim: SimSettings, *, mode: Mode = "direct", shm_key: int | None = None):
        self.sim = sim
        self.mode = mode
        if mode == "direct":
            cid = p.connect(p.DIRECT)
        elif mode == "gui":
            cid = p.connect(p.GUI)
        elif mode == "shared_memory_server":
            key = sim.shm_key_base if shm_key is None else int(shm_key)
            cid = p.connect(p.SHARED_MEMORY_SERVER, key=key)
        else:
            raise ValueError(f"mode must be direct, shared_memory_server or gui, got {mode!r}")
        if cid < 0:
            raise ConnectionError(f"could not open a PyBullet {mode} physics client")
        self.client_id: int = cid
        self.shm_key = shm_key
        self.dt = 1.0 / sim.physics_hz
        self.steps_per_slot = sim.physics_steps_per_slot
        self.slot = 0
        self._step = 0
        self.layout: Layout | None = None
        self._route: RouteTracker | None = None
        self._bodies: dict[str, int] = {}
        self._drives: dict[str, DiffDrive] = {}
        self._active: dict[str, tuple[float, float]] = {}
        self._active_slot: dict[str, int] = {}  # the slot the command in force answers
        self._pending: dict[str, list[_Command]] = {}
        # commands discarded for answering an older slot than the one in force: this episode's
        # per role, and all episodes' total
        self.stale_commands: dict[str, int] = dict.fromkeys(ROLES, 0)
        self.stale_commands_total = 0
        self._outcome: Outcome | None = None
        self._collided = False
        self._plate_force_mean: dict[str, float] = {}
        self._lidar: Lidar | None = None
        self._lidar_offset: dict[str, np.ndarray] = {}
        self._box_nominal_z = HINGE_HEIGHT_M
        self._closed = False

    # ----------------------------------------------------------------- episode lifecycle
    @property
    def sim_time(self) -> float:
        """Simulated seconds since the episode began."""
        return self._step * self.dt

    def reset(self, seed: int) -> None:
        """Build the layout of ``seed``, place the pair at its start and clamp the box."""
        c = self.client_id
        sim = self.sim
        layout = generate_layout(int(seed), sim)
        self.layout = layout
        self._route = RouteTracker.for_layout(layout, sim)
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.dt,
            numSolverIterations=sim.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        self._floor = self._build_floor(layout)
        self._static = self._build_static(layout)
        self._build_zone(layout.zone)
        x, y, yaw = layout.start
        cy, sy = math.cos(yaw), math.sin(yaw)
        half = HINGE_OFFSET_M + PLATE_THICKNESS_M + sim.box_size_m[0] / 2.0  # UGV centre -> box
        front = load_robot("front", x, y, yaw, sim, c)
        rear = load_robot("rear", x - 2 * half * cy, y - 2 * half * sy, yaw, sim, c)
        self._bodies = {"front": front, "rear": rear}
        self._box = self._build_box(x - half * cy, y - half * sy, yaw)
        self._drives = {role: DiffDrive(self._bodies[role], sim, c) for role in ROLES}
        for role in ROLES:
            info = p.getJointInfo(self._bodies[role], LIDAR_LINK, physicsClientId=c)
            self._lidar_offset[role] = np.asarray(info[14], dtype=np.float64)
        self._active = {"front": (0.0, 0.0), "rear": (sim.clamp_preload_mps, 0.0)}
        self._active_slot = dict.fromkeys(ROLES, RESET_COMMAND_SLOT)
        self._pending = {role: [] for role in ROLES}
        self.stale_commands = dict.fromkeys(ROLES, 0)
        self._settle()
        self._box_nominal_z = p.getBasePositionAndOrientation(self._box, physicsClientId=c)[0][2]
        self.slot = 0
        self._step = 0
        self._collided = False
        self._outcome = None
        self._plate_force_mean = {}

    def close(self) -> None:
        """Disconnect this world's physics client (idempotent)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self.client_id)

    def __enter__(self) -> WarehouseWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- commands and time
    def set_command(
        self,
        role: str,
        linear: float,
        angular: float,
        apply_at_sim_time: float,
        *,
        slot: int | None = None,
    ) -> bool:
        """Queue (linear m/s, angular rad/s) for ``role`` from ``apply_at_sim_time`` on, as the
        answer to ``slot`` (default: the current slot, the one the next ``step_slot`` runs).

        Values are clipped to the hardware limits; a time already past applies at the next step.
        A command for an older slot than the one in force is discarded and counted in
        ``stale_commands``, now or when its apply time comes (a newer command may take effect
        first); a command for the same slot as the one in force replaces it. Returns False if
        the command was discarded at once.
        """
        self._check_role(role)
        vals = (float(linear), float(angular), float(apply_at_sim_time))
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"command values must be finite, got {vals}")
        answers = self.slot if slot is None else int(slot)
        if answers < self._active_slot[role]:
            self._count_stale(role)
            return False
        lin = max(-self.sim.hw_v_max_mps, min(self.sim.hw_v_max_mps, vals[0]))
        ang = max(-self.sim.hw_w_max_radps, min(self.sim.hw_w_max_radps, vals[1]))
        queue = self._pending[role]
        queue.append(_Command(vals[2], lin, ang, answers))
        queue.sort(key=lambda cmd: cmd.apply_at)  # stable: equal times keep arrival order
        return True

    def _count_stale(self, role: str) -> None:
        self.stale_commands[role] += 1
        self.stale_commands_total += 1

    def step_slot(self) -> None:
        """Advance one control slot: 24 physics steps, pending commands applied on their step."""
        if self.layout is None:
            raise RuntimeError("reset(seed) before step_slot()")
        if self._outcome is not None:
            raise RuntimeError(f"episode is over ({self._outcome.reason}); reset(seed) first")
        c = self.client_id
        watched = {self._bodies["front"], self._bodies["rear"], self._box}
        force_sum = dict.fromkeys(ROLES, 0.0)
        samples = 0
        for i in range(self.steps_per_slot):
            t = self._step * self.dt
            for role in ROLES:
                queue = self._pending[role]
                while queue and queue[0].apply_at <= t + 1e-9:
                    cmd = queue.pop(0)
                    if cmd.slot < self._active_slot[role]:
                        self._count_stale(role)  # a newer slot's command took effect first
                        continue
                    self._active[role] = (cmd.linear, cmd.angular)
                    self._active_slot[role] = cmd.slot
                lin, ang = self._active[role]
                self._drives[role].apply(lin, ang)
            p.stepSimulation(physicsClientId=c)
            self._step += 1
            # solver contact forces chatter step to step; the slot mean is what the clamp feels
            if (i + 1) % FORCE_SAMPLE_EVERY == 0:
                samples += 1
                for role in ROLES:
                    force_sum[role] += self._plate_force_now(role)
            if not self._collided:
                for cp in p.getContactPoints(bodyA=self._static, physicsClientId=c):
                    if cp[2] in watched:
                        self._collided = True
                        break
        self._plate_force_mean = {role: force_sum[role] / max(samples, 1) for role in ROLES}
        self.slot += 1
        self._outcome = self._judge()

    def outcome(self) -> Outcome | None:
        """How the episode ended, or None while it runs."""
        return self._outcome

    # ----------------------------------------------------------------- observations
    def robot_body(self, role: str) -> int:
        self._check_role(role)
        return self._bodies[role]

    @property
    def box_body(self) -> int:
        return self._box

    def lidar_pose(self, role: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """World pose (position, quaternion xyzw) of ``role``'s LiDAR optical centre."""
        self._check_role(role)
        ls = p.getLinkState(
            self._bodies[role],
            LIDAR_LINK,
            computeForwardKinematics=True,
            physicsClientId=self.client_id,
        )
        return tuple(ls[4]), tuple(ls[5])

    def scan(self, role: str) -> np.ndarray:
        """LiDAR points (N, 3) float32 in ``role``'s robot frame (base_link), own body excluded."""
        self._check_role(role)
        if self._lidar is None:
            from simulator.lidar import make_lidar

            # the Embree caster rebuilds its static scene when the layout object changes (every
            # reset makes a new one) and re-poses the moving bodies once per physics step, so
            # both roles' scans of a slot share one re-pose; rayTestBatch ignores the key
            self._lidar = make_lidar(
                self.client_id, self.sim, state_key=lambda: (self.layout, self._step)
            )
        pos, quat = self.lidar_pose(role)
        pts = self._lidar.scan(pos, quat, exclude_bodies={self._bodies[role]})
        # the mount is a fixed joint without rotation: sensor frame = base frame shifted
        return (pts + self._lidar_offset[role].astype(np.float32)).astype(np.float32, copy=False)

    def position_xy(self, role: str) -> tuple[float, float]:
        """``role``'s true planar position (world frame): what the channel emulator needs for
        its distance to the access point, cheaper than a whole ``state()``."""
        self._check_role(role)
        pos, _ = p.getBasePositionAndOrientation(self._bodies[role], physicsClientId=self.client_id)
        return float(pos[0]), float(pos[1])

    def goal_vector(self) -> tuple[float, float, float]:
        """The front UGV's navigation goal vector, from its localization on its planned route:
        (route distance left to the zone m, bearing to the route point ``route_lookahead_m``
        ahead rad, heading error to the route's direction there rad), in its own frame."""
        pos, orn = p.getBasePositionAndOrientation(
            self._bodies["front"], physicsClientId=self.client_id
        )
        return self._goal(pos[0], pos[1], yaw_of(orn))

    def state(self) -> PrivilegedState:
        """Privileged ground truth (rewards and the expert only)."""
        if self.layout is None:
            raise RuntimeError("reset(seed) before state()")
        c = self.client_id
        robots = {role: self._robot_state(role) for role in ROLES}
        bpos, bquat = p.getBasePositionAndOrientation(self._box, physicsClientId=c)
        rot = p.getMatrixFromQuaternion(bquat, physicsClientId=c)
        tilt = math.acos(max(-1.0, min(1.0, rot[8])))
        on_floor = bool(p.getContactPoints(self._box, self._floor, physicsClientId=c))
        blin, bang = p.getBaseVelocity(self._box, physicsClientId=c)
        box = BoxState(
            tuple(bpos), tuple(bquat), yaw_of(bquat), tilt, on_floor, tuple(blin), bang[2]
        )
        zone = self.layout.zone
        f, r = robots["front"], robots["rear"]
        clamped = (
            f.plate_force_n > CLAMP_MIN_FORCE_N
            and r.plate_force_n > CLAMP_MIN_FORCE_N
            and not on_floor
            and bpos[2] >= self._box_nominal_z - CLAMP_SINK_M
            and tilt <= CLAMP_TILT_RAD
        )
        return PrivilegedState(
            slot=self.slot,
            sim_time=self.sim_time,
            front=f,
            rear=r,
            box=box,
            box_clamped=clamped,
            plate_gap_m=self._plate_gap(),
            clamp_length_m=self.sim.box_size_m[0],
            box_height_nominal_m=self._box_nominal_z,
            front_rear_distance_m=math.hypot(f.x - r.x, f.y - r.y),
            box_to_zone_m=math.hypot(bpos[0] - zone.cx, bpos[1] - zone.cy),
            front_to_zone_m=math.hypot(f.x - zone.cx, f.y - zone.cy),
            box_in_zone=zone.contains(bpos[0], bpos[1]),
            collided=self._collided,
            goal=self._goal(f.x, f.y, f.yaw),
            zone=zone,
            layout=self.layout,
        )

    # ----------------------------------------------------------------- internals
    def _check_role(self, role: str) -> None:
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        if not self._bodies:
            raise RuntimeError("reset(seed) first")

    def _goal(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        assert self._route is not None
        return self._route.goal_vector(x, y, yaw)

    def _robot_state(self, role: str) -> RobotState:
        c = self.client_id
        body = self._bodies[role]
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(body, physicsClientId=c)
        yaw = yaw_of(orn)
        v = lin[0] * math.cos(yaw) + lin[1] * math.sin(yaw)
        hinge = p.getJointState(body, PLATE_JOINT, physicsClientId=c)[0]
        force = self._plate_force_mean.get(role)
        if force is None:  # right after reset: the instantaneous force
            force = self._plate_force_now(role)
        return RobotState(pos[0], pos[1], yaw, v, ang[2], hinge, force, self._active[role])

    def _plate_force_now(self, role: str) -> float:
        """Normal force between ``role``'s plate and the box at this physics step."""
        contacts = p.getContactPoints(
            self._box, self._bodies[role], -1, PLATE_JOINT, physicsClientId=self.client_id
        )
        return float(sum(cp[9] for cp in contacts))

    def _plate_gap(self) -> float:
        c = self.client_id
        faces = []
        for role, sign in (("front", -1.0), ("rear", 1.0)):
            ls = p.getLinkState(
                self._bodies[role], PLATE_JOINT, computeForwardKinematics=True, physicsClientId=c
            )
            face, _ = p.multiplyTransforms(
                ls[4], ls[5], (sign * PLATE_THICKNESS_M, 0.0, 0.0), (0, 0, 0, 1), physicsClientId=c
            )
            faces.append(face)
        return math.dist(faces[0][:2], faces[1][:2])

    def _judge(self) -> Outcome | None:
        st = self.state()
        if st.collided:
            return Outcome(False, "collision")
        if (
            st.box.on_floor
            or st.box.pos[2] < self._box_nominal_z - DROP_SINK_M
            or st.box.tilt_rad > DROP_TILT_RAD
        ):
            return Outcome(False, "box_dropped")
        if st.box_in_zone and st.box_clamped:
            return Outcome(True, "success")
        if self.slot >= self.sim.max_slots:
            return Outcome(False, "timeout")
        return None

    def _settle(self) -> None:
        """Loader phase: hold the box up while the rear UGV builds the clamp force, then let go."""
        c = self.client_id
        weight = self.sim.box_mass_kg * 9.81
        for i in range(SETTLE_STEPS):
            for role in ROLES:
                lin, ang = self._active[role]
                self._drives[role].apply(lin, ang)
            left = SETTLE_STEPS - i
            support = weight * min(1.0, left / SETTLE_RELEASE_STEPS) if left > 1 else 0.0
            if support > 0.0:
                bpos = p.getBasePositionAndOrientation(self._box, physicsClientId=c)[0]
                p.applyExternalForce(
                    self._box, -1, (0.0, 0.0, support), bpos, p.WORLD_FRAME, physicsClientId=c
                )
            p.stepSimulation(physicsClientId=c)

    def _build_floor(self, layout: Layout) -> int:
        c = self.client_id
        lx, ly = layout.size
        col = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=(lx / 2 + 0.5, ly / 2 + 0.5, 0.001),
            visualFramePosition=(0.0, 0.0, -0.001),
            rgbaColor=FLOOR_RGBA,
            physicsClientId=c,
        )
        body = p.createMultiBody(
            0.0, col, vis, basePosition=(lx / 2, ly / 2, 0.0), physicsClientId=c
        )
        p.changeDynamics(body, -1, lateralFriction=self.sim.floor_friction, physicsClientId=c)
        return body

    def _build_static(self, layout: Layout) -> int:
        """Walls and shelves as one static compound body (one contact query per step)."""
        c = self.client_id
        rects = list(layout.walls) + list(layout.shelves)
        half = [(r.sx / 2, r.sy / 2, r.height / 2) for r in rects]
        pos = [(r.cx, r.cy, r.height / 2) for r in rects]
        types = [p.GEOM_BOX] * len(rects)
        col = p.createCollisionShapeArray(
            types, halfExtents=half, collisionFramePositions=pos, physicsClientId=c
        )
        vis = p.createVisualShapeArray(
            types, halfExtents=half, visualFramePositions=pos, physicsClientId=c
        )
        body = p.createMultiBody(0.0, col, vis, physicsClientId=c)
        for i in range(len(rects)):
            rgba = WALL_RGBA if i < len(layout.walls) else SHELF_RGBA
            p.changeVisualShape(body, -1, shapeIndex=i, rgbaColor=rgba, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.sim.floor_friction, physicsClientId=c)
        return body

    def _build_zone(self, zone: Zone) -> int:
        """The loading zone: a floor marking, visual only (no collision, so LiDAR-invisible)."""
        c = self.client_id
        vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=(zone.size / 2, zone.size / 2, 0.001),
            rgbaColor=ZONE_RGBA,
            physicsClientId=c,
        )
        return p.createMultiBody(
            0.0, -1, vis, basePosition=(zone.cx, zone.cy, 0.001), physicsClientId=c
        )

    def _build_box(self, x: float, y: float, yaw: float) -> int:
        c = self.client_id
        half = tuple(s / 2 for s in self.sim.box_size_m)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=BOX_RGBA, physicsClientId=c
        )
        quat = p.getQuaternionFromEuler((0, 0, yaw), physicsClientId=c)
        body = p.createMultiBody(
            self.sim.box_mass_kg,
            col,
            vis,
            basePosition=(x, y, HINGE_HEIGHT_M),
            baseOrientation=quat,
            physicsClientId=c,
        )
        p.changeDynamics(body, -1, lateralFriction=self.sim.box_friction, physicsClientId=c)
        return body
