"""Ray-cast LiDAR: distances, ray counts, frame conventions, self-exclusion, misses, shm path."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from simulator.lidar import MAX_RAYS_PER_BATCH, Lidar, ring_directions
from ugvedge.config import LidarPreset, SimSettings

SIM = SimSettings()
SENSOR_Z = 1.0


def _box(cid: int, half: tuple[float, float, float], pos: tuple[float, float, float]) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    return p.createMultiBody(0, shape, basePosition=pos, physicsClientId=cid)


def _plane(cid: int) -> int:
    shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
    return p.createMultiBody(0, shape, physicsClientId=cid)


def _lidar(cid: int, preset: str = "tiny", **kw: float) -> Lidar:
    return Lidar(
        cid,
        SIM.preset(preset),
        vfov_deg=kw.get("vfov_deg", SIM.lidar_vfov_deg),
        min_range_m=kw.get("min_range_m", SIM.lidar_min_range_m),
        max_range_m=kw.get("max_range_m", SIM.lidar_max_range_m),
        num_threads=int(kw.get("num_threads", SIM.lidar_threads)),
    )


@pytest.fixture()
def cid() -> Iterator[int]:
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(physicsClientId=c)


def _wall_scene(cid: int) -> int:
    """Floor plus a 0.2 m thick wall whose near face is at x = 5.0 m, 4 m wide, 3 m tall."""
    _plane(cid)
    return _box(cid, (0.1, 2.0, 1.5), (5.1, 0.0, 1.5))


def test_wall_at_known_distance(cid: int) -> None:
    _wall_scene(cid)
    lidar = _lidar(cid, "light")
    ranges, valid = lidar.cast((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))
    # The horizontal ray straight ahead (azimuth 0) of the middle ring: 16 channels -> no exact 0
    # elevation ring, so take the ring closest to horizontal and correct by its cosine.
    el = np.arcsin(lidar.directions[:, 2])
    ring = int(np.argmin(np.abs(el[:: lidar.preset.columns])))
    ahead = ring * lidar.preset.columns
    assert valid[ahead]
    assert ranges[ahead] * math.cos(el[ahead]) == pytest.approx(5.0, abs=0.02)
    pts = lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))
    floor = np.isclose(pts[:, 2], -SENSOR_Z, atol=0.02)
    wall = pts[~floor]
    assert len(wall) > 50 and floor.sum() > 50
    np.testing.assert_allclose(wall[:, 0], 5.0, atol=0.02)
    assert np.all(np.abs(wall[:, 1]) <= 2.0 + 0.02)


@pytest.mark.parametrize("name", sorted(SimSettings().lidar_presets))
def test_ray_count_per_preset(name: str) -> None:
    preset = SIM.preset(name)
    dirs = ring_directions(preset, SIM.lidar_vfov_deg)
    assert dirs.shape == (preset.channels * preset.columns, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    el = np.rad2deg(np.arcsin(dirs[:, 2]))
    assert el.min() == pytest.approx(-SIM.lidar_vfov_deg) and el.max() == pytest.approx(15.0)
    assert len(np.unique(np.round(el, 6))) == preset.channels
    assert SIM.preset().rays == 20_000  # the default is the paper's scale


def test_closed_room_returns_every_ray_across_batches(cid: int) -> None:
    """20,000 rays need two rayTestBatch calls; inside a closed room every one of them hits."""
    for half, pos in [
        ((10, 10, 0.1), (0, 0, -0.1)),
        ((10, 10, 0.1), (0, 0, 3.1)),
        ((0.1, 10, 2), (8.1, 0, 1.5)),
        ((0.1, 10, 2), (-8.1, 0, 1.5)),
        ((10, 0.1, 2), (0, 6.1, 1.5)),
        ((10, 0.1, 2), (0, -6.1, 1.5)),
    ]:
        _box(cid, half, pos)
    lidar = _lidar(cid, "paper")
    assert lidar.rays == 20_000 > MAX_RAYS_PER_BATCH
    pts = lidar.scan((0.3, -0.2, SENSOR_Z), (0, 0, 0, 1))
    assert pts.shape == (20_000, 3) and pts.dtype == np.float32
    # every point lies on a wall, floor or ceiling of the room (sensor frame offset by origin)
    world = pts.astype(np.float64) + (0.3, -0.2, SENSOR_Z)
    on_wall = (
        np.isclose(np.abs(world[:, 0]), 8.0, atol=0.02)
        | np.isclose(np.abs(world[:, 1]), 6.0, atol=0.02)
        | np.isclose(world[:, 2], 0.0, atol=0.02)
        | np.isclose(world[:, 2], 3.0, atol=0.02)
    )
    assert on_wall.all()


def test_frame_conventions_front_left_and_yaw(cid: int) -> None:
    _box(cid, (0.1, 0.5, 0.5), (4.0, 0.0, SENSOR_Z))  # in front
    _box(cid, (0.5, 0.1, 0.5), (0.0, 3.0, SENSOR_Z))  # to the left
    lidar = _lidar(cid, "light")
    pts = lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))
    front = pts[pts[:, 0] > 3.5]
    left = pts[pts[:, 1] > 2.5]
    assert len(front) > 10 and len(left) > 10 and len(front) + len(left) == len(pts)
    np.testing.assert_allclose(front[:, 0], 3.9, atol=0.02)
    np.testing.assert_allclose(left[:, 1], 2.9, atol=0.02)
    # Yaw the sensor +90 deg (facing world +y): the left box is now ahead, the front box right.
    q = p.getQuaternionFromEuler((0, 0, math.pi / 2))
    pts = lidar.scan((0.0, 0.0, SENSOR_Z), q)
    ahead = pts[pts[:, 0] > 2.5]
    right = pts[pts[:, 1] < -3.5]
    assert len(ahead) > 10 and len(right) > 10 and len(ahead) + len(right) == len(pts)
    np.testing.assert_allclose(ahead[:, 0], 2.9, atol=0.02)
    np.testing.assert_allclose(right[:, 1], -3.9, atol=0.02)


def test_own_body_excluded_and_occludes(cid: int) -> None:
    _box(cid, (0.1, 5.0, 2.0), (6.1, 0.0, SENSOR_Z))
    # A "robot" with a mast 1 m in front of its sensor, inside the LiDAR's field of view.
    robot = _box(cid, (0.05, 0.3, 0.3), (1.0, 0.0, SENSOR_Z))
    lidar = _lidar(cid, "light")
    seen = lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))
    assert np.any(np.isclose(seen[:, 0], 0.95, atol=0.02))  # the mast is visible by default
    pts = lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1), exclude_bodies={robot})
    assert not np.any(pts[:, 0] < 5.0)  # no self point at all
    np.testing.assert_allclose(pts[:, 0], 6.0, atol=0.02)  # everything left is the wall
    ranges, valid = lidar.cast((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1), exclude_bodies={robot})
    assert len(pts) == int(valid.sum()) < len(seen)  # occluded rays are dropped, not re-cast
    assert np.all(ranges[valid] > 5.9)


def test_min_range_blind_zone_and_misses_dropped(cid: int) -> None:
    _box(cid, (0.05, 0.05, 0.05), (0.2, 0.0, SENSOR_Z))  # closer than 0.3 m: invisible
    lidar = _lidar(cid, "light")
    assert len(lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))) == 0  # nothing else: all misses
    _box(cid, (0.1, 1.0, 1.0), (10.1, 0.0, SENSOR_Z))
    _box(cid, (0.1, 1.0, 1.0), (-31.0, 0.0, SENSOR_Z))  # beyond max range: dropped
    pts = lidar.scan((0.0, 0.0, SENSOR_Z), (0, 0, 0, 1))
    assert 0 < len(pts) < lidar.rays
    r = np.linalg.norm(pts, axis=1)
    assert np.all(np.isfinite(pts)) and r.min() >= SIM.lidar_min_range_m - 1e-4
    assert r.max() <= SIM.lidar_max_range_m + 1e-4
    np.testing.assert_allclose(pts[:, 0], 10.0, atol=0.02)


def test_single_thread_matches_all_threads(cid: int) -> None:
    _wall_scene(cid)
    a = _lidar(cid, "light", num_threads=0).scan((0.1, 0.2, SENSOR_Z), (0, 0, 0.2, 0.98))
    b = _lidar(cid, "light", num_threads=1).scan((0.1, 0.2, SENSOR_Z), (0, 0, 0.2, 0.98))
    np.testing.assert_array_equal(a, b)


def test_bad_parameters_raise() -> None:
    with pytest.raises(ValueError):
        Lidar(0, LidarPreset(channels=2, columns=4), vfov_deg=15, min_range_m=5, max_range_m=1)
    with pytest.raises(ValueError):
        Lidar(
            0,
            LidarPreset(channels=2, columns=4),
            vfov_deg=15,
            min_range_m=0.3,
            max_range_m=30,
            num_threads=-1,
        )


_WORKER = """
import sys, numpy as np, pybullet as p
from simulator.lidar import Lidar, connect_shared_memory
from ugvedge.config import SimSettings
key, out, body = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
sim = SimSettings()
cid = connect_shared_memory(key)
lidar = Lidar(cid, sim.preset("light"), vfov_deg=sim.lidar_vfov_deg,
              min_range_m=sim.lidar_min_range_m, max_range_m=sim.lidar_max_range_m)
pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
origin = (pos[0], pos[1], pos[2] + 0.5)
np.save(out, lidar.scan(origin, quat, exclude_bodies={body}))
p.disconnect(physicsClientId=cid)
"""


@pytest.mark.slow
def test_shared_memory_process_sees_same_points(tmp_path: Path) -> None:
    """A second process connected with p.SHARED_MEMORY casts exactly the in-process points."""
    key = 30_000 + os.getpid() % 20_000
    cid = p.connect(p.SHARED_MEMORY_SERVER, key=key)
    assert cid >= 0, "SHARED_MEMORY_SERVER failed on this host"
    try:
        _wall_scene(cid)
        _box(cid, (0.5, 0.1, 0.5), (1.0, 3.0, 0.5))
        robot = _box(cid, (0.25, 0.2, 0.1), (0.4, -0.3, 0.2))
        p.resetBasePositionAndOrientation(
            robot, (0.4, -0.3, 0.2), p.getQuaternionFromEuler((0, 0, 0.3)), physicsClientId=cid
        )
        pos, quat = p.getBasePositionAndOrientation(robot, physicsClientId=cid)
        local = _lidar(cid, "light").scan((pos[0], pos[1], pos[2] + 0.5), quat, {robot})
        out = tmp_path / "remote.npy"
        root = Path(__file__).resolve().parents[2]
        proc = subprocess.run(
            [sys.executable, "-c", _WORKER, str(key), str(out), str(robot)],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        remote = np.load(out)
    finally:
        p.disconnect(physicsClientId=cid)
    assert len(local) > 100
    np.testing.assert_array_equal(remote, local)


def test_connect_shared_memory_without_server_is_a_clear_error() -> None:
    from simulator.lidar import connect_shared_memory

    with pytest.raises(ConnectionError, match="no PyBullet shared-memory server"):
        connect_shared_memory(59_999)
