"""Ray-cast ring LiDAR on PyBullet's ``rayTestBatch`` (DESIGN.md section 4).

A spinning multi-channel LiDAR (Velodyne VLP-16 class): ``channels`` rings evenly spaced in
elevation over [-vfov, +vfov] and ``columns`` azimuth steps over the full 360 degrees, ranges
[min_range, max_range]. Points come back in the sensor frame (x forward, y left, z up) as float32;
rays that hit nothing are dropped.

Choices the contract leaves open:

* **Ray order.** Channel-major: ray ``i = c * columns + j`` has elevation ``c`` (lowest first)
  and azimuth ``j * 360 / columns`` degrees, counter-clockwise from +x (so +90 deg is +y, left).
* **Minimum range.** Every ray *starts* at ``min_range`` from the mount, as a real sensor's blind
  zone: nothing closer than that can produce a point.
* **Own body.** A ray whose first hit is on a body in ``exclude_bodies`` produces *no* point and
  is not re-cast beyond it: the robot occludes what is behind its own parts, exactly as a real
  LiDAR with a self-filter does. Self-hits therefore never appear as points.
* **Geometry.** Points are computed from the hit fraction along the precomputed sensor-frame
  direction (``d * (min + f * (max - min))``), which is exactly the hit position transformed
  back into the sensor frame, without a second rotation.

The same class works in-process and from another process connected to a world opened with
``p.SHARED_MEMORY_SERVER`` via ``p.connect(p.SHARED_MEMORY, key=...)``: it only needs a
physics client id. With shared memory the rays are traced by the server process's threads.

``make_lidar`` picks the caster of ``sim.lidar_backend``: this class (``rayTestBatch``, the
reference) or ``simulator.embree_lidar.EmbreeLidar`` (the same rays traced by Embree against a
triangle copy of the world, checked against this class hit for hit).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Sequence
from typing import Any

import numpy as np
import pybullet as p

from ugvedge.config import LidarPreset, SimSettings

MAX_RAYS_PER_BATCH = 16_383  # pybullet's rayTestBatch limit (MAX_RAY_INTERSECTION_BATCH_SIZE - 1)


def ring_directions(preset: LidarPreset, vfov_deg: float) -> np.ndarray:
    """Unit ray directions ``(channels * columns, 3)`` in the sensor frame, channel-major."""
    if preset.channels == 1:
        elevation = np.zeros(1)
    else:
        elevation = np.deg2rad(np.linspace(-vfov_deg, vfov_deg, preset.channels))
    azimuth = 2.0 * np.pi * np.arange(preset.columns) / preset.columns
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")  # (channels, columns)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return dirs.reshape(-1, 3)


def quat_to_matrix(quat_xyzw: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (x, y, z, w), normalizing it first."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=np.float64) / np.linalg.norm(quat_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class Lidar:
    """A ring LiDAR bound to one PyBullet physics client; directions precomputed once."""

    def __init__(
        self,
        client_id: int,
        preset: LidarPreset,
        *,
        vfov_deg: float,
        min_range_m: float,
        max_range_m: float,
        num_threads: int = 0,
    ) -> None:
        if not 0 < min_range_m < max_range_m:
            raise ValueError(f"need 0 < min_range < max_range, got {min_range_m}, {max_range_m}")
        if num_threads < 0:
            raise ValueError(f"num_threads must be >= 0 (0 = all cores), got {num_threads}")
        self.client_id = client_id
        self.preset = preset
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.num_threads = int(num_threads)
        self.directions = ring_directions(preset, vfov_deg)  # (N, 3) float64, sensor frame
        self._directions32 = self.directions.astype(np.float32)
        self._starts = self.directions * self.min_range_m
        self._ends = self.directions * self.max_range_m
        self._span = self.max_range_m - self.min_range_m

    @property
    def rays(self) -> int:
        return self.directions.shape[0]

    def cast(
        self,
        origin: Sequence[float],
        quat_xyzw: Sequence[float],
        exclude_bodies: Iterable[int] = (),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Trace every ray; return ``(ranges (N,) float64, valid (N,) bool)`` in ray order.

        ``valid`` is False for misses and for rays whose first hit is an excluded body.
        """
        rot = quat_to_matrix(quat_xyzw)
        o = np.asarray(origin, dtype=np.float64).reshape(1, 3)
        starts = self._starts @ rot.T + o
        ends = self._ends @ rot.T + o
        n = self.rays
        ids = np.empty(n, dtype=np.int64)
        frac = np.empty(n, dtype=np.float64)
        for lo in range(0, n, MAX_RAYS_PER_BATCH):
            hi = min(lo + MAX_RAYS_PER_BATCH, n)
            hits = p.rayTestBatch(
                rayFromPositions=starts[lo:hi],
                rayToPositions=ends[lo:hi],
                numThreads=self.num_threads,
                physicsClientId=self.client_id,
            )
            if len(hits) != hi - lo:
                raise RuntimeError(
                    f"rayTestBatch returned {len(hits)} results for {hi - lo} rays "
                    f"(physics client {self.client_id} disconnected?)"
                )
            ids[lo:hi] = np.fromiter((h[0] for h in hits), dtype=np.int64, count=hi - lo)
            frac[lo:hi] = np.fromiter((h[2] for h in hits), dtype=np.float64, count=hi - lo)
        valid = ids >= 0
        excluded = list(exclude_bodies)
        if excluded:
            valid &= ~np.isin(ids, excluded)
        ranges = self.min_range_m + frac * self._span
        return ranges, valid

    def scan(
        self,
        origin: Sequence[float],
        quat_xyzw: Sequence[float],
        exclude_bodies: Iterable[int] = (),
    ) -> np.ndarray:
        """Points ``(M, 3)`` float32 in the sensor frame (x fwd, y left, z up); misses dropped."""
        ranges, valid = self.cast(origin, quat_xyzw, exclude_bodies)
        pts = self.directions[valid] * ranges[valid, None]
        return pts.astype(np.float32)


def make_lidar(
    client_id: int,
    sim: SimSettings,
    *,
    state_key: Callable[[], tuple[object, Hashable]] | None = None,
) -> Lidar:
    """The LiDAR of ``sim`` (preset, field of view, ranges, threads) on the caster of
    ``sim.lidar_backend``. ``state_key`` is used by the Embree caster only (when to rebuild or
    re-pose its scene; see ``EmbreeLidar``): ``rayTestBatch`` always sees the live world."""
    common: dict[str, Any] = dict(
        vfov_deg=sim.lidar_vfov_deg,
        min_range_m=sim.lidar_min_range_m,
        max_range_m=sim.lidar_max_range_m,
        num_threads=sim.lidar_threads,
    )
    if sim.lidar_backend == "embree":
        from simulator.embree_lidar import EmbreeLidar  # imports embreex only when chosen

        return EmbreeLidar(client_id, sim.preset(), state_key=state_key, **common)
    return Lidar(client_id, sim.preset(), **common)


def connect_shared_memory(key: int) -> int:
    """Connect this process to a world opened with ``p.SHARED_MEMORY_SERVER`` under ``key``.

    Raises ConnectionError with the key when no server is listening (p.connect returns -1).
    """
    cid = p.connect(p.SHARED_MEMORY, key=int(key))
    if cid < 0:
        raise ConnectionError(
            f"no PyBullet shared-memory server with key {key} (is `ugvedge world` running "
            "on this host with that --shm-key?)"
        )
    return cid
