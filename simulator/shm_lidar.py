"""A UGV's on-board LiDAR cast from its own process against the world's shared memory.

The world service opens its PyBullet world with ``p.SHARED_MEMORY_SERVER`` under a key per pair
(DESIGN.md section 2). A UGV client process on the same host connects with
``p.connect(p.SHARED_MEMORY, key=...)``, finds its own robot body (by the URDF's robot name) and
the LiDAR mount link, and casts the same rays the world's ``scan(role)`` would: same preset,
same mount pose, own body excluded, and the same sensor -> robot (base_link) shift of the fixed,
unrotated mount joint, so the points equal ``World.Scan`` for the same slot.

The world rebuilds its bodies on every reset (``resetSimulation``), so the body is looked up again
for each scan (a handful of shared-memory round trips of a few microseconds each).

Scan between the slot's beginning and your Drive: the lock-step world does not step while a
slot waits for both roles' Drives (but a deadline can close it; check the slot afterwards).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pybullet as p

from simulator.lidar import Lidar, connect_shared_memory
from simulator.robot import LIDAR_LINK, URDF
from ugvedge.config import ROLES, SimSettings


def robot_name(role: str) -> str:
    """The URDF robot name of a role's UGV (``<robot name=...>``, the URDF file stem)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return URDF[role].stem


def find_robot_body(client_id: int, role: str) -> int:
    """Body unique id of ``role``'s UGV in a (shared-memory) world; LookupError if absent."""
    name = robot_name(role)
    for i in range(p.getNumBodies(physicsClientId=client_id)):
        body = p.getBodyUniqueId(i, physicsClientId=client_id)
        if p.getBodyInfo(body, physicsClientId=client_id)[1].decode() == name:
            return body
    raise LookupError(f"no body named {name!r} in the world (has the world been reset?)")


def mount_pose(
    client_id: int, body: int
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """World pose of the LiDAR mount link's frame (its optical centre)."""
    state = p.getLinkState(
        body, LIDAR_LINK, computeForwardKinematics=True, physicsClientId=client_id
    )
    return tuple(state[4]), tuple(state[5])  # type: ignore[return-value]


def mount_offset(client_id: int, body: int) -> np.ndarray:
    """Position of the LiDAR mount in the robot's base frame (the fixed joint's parent offset)."""
    info = p.getJointInfo(body, LIDAR_LINK, physicsClientId=client_id)
    return np.asarray(info[14], dtype=np.float64)


class SharedMemoryLidar:
    """``with SharedMemoryLidar(key, "front", sim) as lidar: pts = lidar.scan()``"""

    def __init__(
        self,
        shm_key: int,
        role: str,
        sim: SimSettings,
        preset: str | None = None,
        frame: Literal["robot", "sensor"] = "robot",
    ) -> None:
        if frame not in ("robot", "sensor"):
            raise ValueError(f"frame must be 'robot' or 'sensor', got {frame!r}")
        self.role = role
        self.frame = frame
        self.client_id = connect_shared_memory(shm_key)
        try:
            self.lidar = Lidar(
                self.client_id,
                sim.preset(preset),
                vfov_deg=sim.lidar_vfov_deg,
                min_range_m=sim.lidar_min_range_m,
                max_range_m=sim.lidar_max_range_m,
                num_threads=sim.lidar_threads,
            )
            self.body = find_robot_body(self.client_id, role)
        except Exception:
            self.close()
            raise

    def scan(self) -> np.ndarray:
        """Points (N, 3) float32 at the world's current state, in the robot frame (x fwd,
        y left, z up; as ``World.Scan``) or, with ``frame="sensor"``, the LiDAR's own frame."""
        self.body = find_robot_body(self.client_id, self.role)
        origin, quat = mount_pose(self.client_id, self.body)
        pts = self.lidar.scan(origin, quat, exclude_bodies={self.body})
        if self.frame == "sensor":
            return pts
        offset = mount_offset(self.client_id, self.body).astype(np.float32)
        return (pts + offset).astype(np.float32, copy=False)

    def close(self) -> None:
        if self.client_id >= 0 and p.isConnected(physicsClientId=self.client_id):
            p.disconnect(physicsClientId=self.client_id)
        self.client_id = -1

    def __enter__(self) -> SharedMemoryLidar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
