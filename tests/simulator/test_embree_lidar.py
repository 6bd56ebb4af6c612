"""Embree LiDAR caster vs PyBullet's rayTestBatch: hit for hit on recorded world states, the
triangulation of each shape kind, own-body exclusion, and the world's scene caching."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from simulator.quiet import import_pybullet_quietly

import_pybullet_quietly()
import pybullet as p  # noqa: E402

from simulator import embree_lidar as el  # noqa: E402
from simulator.lidar import Lidar, make_lidar  # noqa: E402
from simulator.robot import URDF  # noqa: E402
from simulator.world import WarehouseWorld  # noqa: E402
from ugvedge.config import ROLES, SimSettings  # noqa: E402

pytestmark = pytest.mark.skipif(
    not el.embreex_available(),
    reason=f"embreex (the Embree binding, a pinned dependency) does not import: "
    f"{el.EMBREEX_IMPORT_ERROR}",
)

SEEDS = (200_000, 200_001)
SLOTS = (0, 15, 30, 45)


@pytest.fixture()
def cid() -> Iterator[int]:
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(physicsClientId=c)


@pytest.fixture(scope="module")
def agreement() -> el.Agreement:
    with WarehouseWorld(SimSettings(lidar_preset="light")) as world:
        return el.agreement_on_world(world, SEEDS, SLOTS)


def _lidars(cid: int, sim: SimSettings, preset: str | None = None) -> tuple[Lidar, el.EmbreeLidar]:
    """PyBullet's and Embree's caster (no state key: every Embree cast rebuilds its scene)."""
    vfov, lo, hi = sim.lidar_vfov_deg, sim.lidar_min_range_m, sim.lidar_max_range_m
    return (
        Lidar(cid, sim.preset(preset), vfov_deg=vfov, min_range_m=lo, max_range_m=hi),
        el.EmbreeLidar(cid, sim.preset(preset), vfov_deg=vfov, min_range_m=lo, max_range_m=hi),
    )


# ----------------------------------------------------------------------------- the check
def test_valid_masks_agree_on_recorded_states(agreement: el.Agreement) -> None:
    assert agreement.rays == len(SEEDS) * len(SLOTS) * 2 * 4096
    assert agreement.valid_agree_fraction >= 0.999, agreement.summary()


def test_ranges_agree_within_1mm_but_explained_rays(agreement: el.Agreement) -> None:
    """Every ray both hit is within 1 mm, except disagreements with a measured cause: PyBullet's
    convex-cast shortfall (Embree = the exact float64 hit) or a grazed edge; <= 0.1% of rays."""
    summary = agreement.summary()
    assert agreement.unexplained == (), summary
    assert agreement.disagree_fraction <= 0.001, summary
    assert agreement.p999_abs_diff_m <= 1e-3, summary
    for r in agreement.disagreements:
        if r["cause"] == "pybullet_range":  # PyBullet's hit falls short of the surface
            assert r["exact_range_m"] - r["pybullet_range_m"] > 1e-3, r
            assert abs(r["embree_range_m"] - r["exact_range_m"]) <= el.EXACT_TOL_M, r


def test_embree_equals_the_exact_intersection_on_every_kind_of_hit() -> None:
    """Embree's float32 hits vs the float64 brute force on rays of a recorded state (floor,
    walls and shelves, the other UGV, the box, own body)."""
    sim = SimSettings(lidar_preset="tiny")
    with WarehouseWorld(sim) as world:
        next(iter(el.drive_and_record(world, [SEEDS[0]], [20])))  # the state before slot 20
        _, lidar = _lidars(world.client_id, sim)
        lidar.sync()
        rng = np.random.default_rng(0)
        for role in ROLES:
            pos, quat = world.lidar_pose(role)
            starts, dirs = lidar._world_rays(pos, quat)
            pick = rng.choice(len(dirs), 300, replace=False)
            span = sim.lidar_max_range_m - sim.lidar_min_range_m
            t, body = lidar.scene.intersect(starts[pick], dirs[pick], span)
            t_x, body_x = lidar.scene.exact_intersect(starts[pick], dirs[pick], span)
            np.testing.assert_array_equal(body, body_x)
            np.testing.assert_allclose(t, t_x, atol=el.EXACT_TOL_M, rtol=0)
            assert len(set(body.tolist())) >= 3  # the sample hits several bodies


# ----------------------------------------------------------------------------- shapes
def test_box_triangles_match_a_slab_test(cid: int) -> None:
    half = np.array([0.7, 0.3, 0.45])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=cid)
    quat = p.getQuaternionFromEuler((0.2, -0.3, 0.9))
    centre = np.array([3.0, -1.0, 0.8])
    p.createMultiBody(0, shape, basePosition=centre, baseOrientation=quat, physicsClientId=cid)
    scene = el.EmbreeWorldScene(cid)
    scene.rebuild()
    rng = np.random.default_rng(1)
    origins = rng.uniform(-1.0, 1.0, (400, 3))
    dirs = centre + rng.uniform(-0.8, 0.8, (400, 3)) - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t, body = scene.intersect(origins, dirs, 10.0)
    rot = el.quats_to_matrices(np.array([quat]))[0]
    o_l, d_l = (origins - centre) @ rot, dirs @ rot
    with np.errstate(divide="ignore"):
        t1, t2 = (-half - o_l) / d_l, (half - o_l) / d_l
    near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
    hit = near <= far
    np.testing.assert_array_equal(body >= 0, hit)
    np.testing.assert_allclose(t[hit], near[hit], atol=1e-5)


def test_hull_faces_are_pushed_out_by_the_margin() -> None:
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.5
    tris = el.convex_hull_triangles(cube, margin_m=0.01)
    assert tris.shape == (12, 3, 3)
    np.testing.assert_allclose(np.abs(tris), 0.51)
    with pytest.raises(ValueError, match="inside their convex hull"):
        el.convex_hull_triangles(np.vstack([cube, [[0.0, 0.0, 0.1]]]))


def test_urdf_cylinder_hulls_hit_where_pybullet_does(cid: int) -> None:
    """The wheels are 32-step hulls with a 1 mm margin: rays square onto a cap and onto the tread
    hit where Bullet's do (its convex cast converges exactly on such rays)."""
    body = p.loadURDF(
        str(URDF["front"]), (0, 0, 0.155), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
    )
    scene = el.EmbreeWorldScene(cid)
    scene.rebuild()
    wheel_z = 0.155 - 0.057
    rays = [
        ((0.131, 1.0, wheel_z), (0.0, -1.0, 0.0)),  # onto the left front wheel's outer cap
        ((0.131, 1.0, wheel_z + 0.03), (0.0, -1.0, 0.0)),
        ((0.131, 0.2, 1.0), (0.0, 0.0, -1.0)),  # down onto its tread
        ((1.0, 0.185, wheel_z), (-1.0, 0.0, 0.0)),  # onto its tread from the front
    ]
    for origin, d in rays:
        o, dv = np.array(origin), np.array(d)
        ref = p.rayTest(o, o + 2.0 * dv, physicsClientId=cid)[0]
        assert ref[0] == body
        t, hit_body = scene.intersect(o[None], dv[None], 2.0)
        assert hit_body[0] == body
        assert t[0] == pytest.approx(2.0 * ref[2], abs=2e-5)
    # the cap is 1 mm outside the hull's points: the margin is modelled
    t, _ = scene.intersect(np.array([[0.131, 1.0, wheel_z]]), np.array([[0.0, -1.0, 0.0]]), 2.0)
    assert 1.0 - t[0] == pytest.approx(0.215 + el.URDF_HULL_MARGIN_M, abs=1e-5)


def test_unsupported_geometry_is_refused(cid: int) -> None:
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.3, physicsClientId=cid)
    p.createMultiBody(1.0, shape, basePosition=(0, 0, 1), physicsClientId=cid)
    with pytest.raises(NotImplementedError, match="geometry type"):
        el.EmbreeWorldScene(cid).rebuild()


# ----------------------------------------------------------------------------- semantics
def test_own_body_first_hit_gives_no_point_and_is_not_recast(cid: int) -> None:
    sim = SimSettings()
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=(0.1, 2.0, 2.0), physicsClientId=cid)
    near = p.createMultiBody(1.0, box, basePosition=(2.0, 0, 1.0), physicsClientId=cid)
    p.createMultiBody(0.0, box, basePosition=(5.0, 0, 1.0), physicsClientId=cid)
    ref, emb = _lidars(cid, sim, "tiny")
    origin, quat = (0.0, 0.0, 1.0), (0, 0, 0, 1)
    r_ref, v_ref = ref.cast(origin, quat, [near])
    r_emb, v_emb = emb.cast(origin, quat, [near])
    np.testing.assert_array_equal(v_ref, v_emb)
    np.testing.assert_allclose(r_emb[v_emb], r_ref[v_ref], atol=1e-3)
    ahead = np.abs(np.arctan2(ref.directions[:, 1], ref.directions[:, 0])) < math.radians(30)
    assert ahead.any() and not v_emb[ahead].any()  # the far wall behind `near` is not seen
    # excluding the static wall instead: the rays ahead hit `near`, as in PyBullet
    r_ref2, v_ref2 = ref.cast(origin, quat, [near + 1])
    r_emb2, v_emb2 = emb.cast(origin, quat, [near + 1])
    np.testing.assert_array_equal(v_ref2, v_emb2)
    assert v_emb2[ahead].all()
    np.testing.assert_allclose(r_emb2[v_emb2], r_ref2[v_ref2], atol=1e-3)


def test_cast_many_equals_cast_per_sensor() -> None:
    sim = SimSettings(lidar_preset="tiny")
    with WarehouseWorld(sim) as world:
        world.reset(SEEDS[1])
        _, emb = _lidars(world.client_id, sim)
        sensors = [(*world.lidar_pose(r), [world.robot_body(r)]) for r in ROLES]
        together = emb.cast_many(sensors)
        for (ranges, valid), sensor in zip(together, sensors, strict=True):
            r1, v1 = emb.cast(*sensor)
            np.testing.assert_array_equal(valid, v1)
            np.testing.assert_array_equal(ranges, r1)


def test_world_uses_the_backend_and_reposes_once_per_step() -> None:
    sim = SimSettings(lidar_preset="tiny", lidar_backend="embree")
    with (
        WarehouseWorld(sim) as world,
        WarehouseWorld(sim.model_copy(update={"lidar_backend": "pybullet"})) as ref_world,
    ):
        for w in (world, ref_world):
            w.reset(SEEDS[0])
        for slot in range(3):
            for role in ROLES:
                pts = world.scan(role)
                ref = ref_world.scan(role)
                assert abs(len(pts) - len(ref)) <= max(2, len(ref) // 500)
            lidar = world._lidar
            assert isinstance(lidar, el.EmbreeLidar)
            assert lidar.reposes == slot + 1  # both roles share one rebuild / re-pose
            for w in (world, ref_world):
                w.step_slot()
        world.reset(SEEDS[1])
        world.scan("front")
        lidar = world._lidar
        assert isinstance(lidar, el.EmbreeLidar)
        assert lidar.reposes == 4  # a reset rebuilds
        world.step_slot()
        world.scan("front")  # a re-posed scene ...
        assert lidar.reposes == 5
        _, fresh = _lidars(world.client_id, sim)  # ... equals one built from scratch
        pos, quat = world.lidar_pose("rear")
        excl = [world.robot_body("rear")]
        for a, b in zip(lidar.cast(pos, quat, excl), fresh.cast(pos, quat, excl), strict=True):
            np.testing.assert_array_equal(a, b)
    assert type(ref_world._lidar) is Lidar


def test_make_lidar_default_is_rayTestBatch() -> None:
    sim = SimSettings()
    assert sim.lidar_backend == "pybullet"
    c = p.connect(p.DIRECT)
    try:
        assert type(make_lidar(c, sim)) is Lidar
        assert isinstance(
            make_lidar(c, sim.model_copy(update={"lidar_backend": "embree"})), el.EmbreeLidar
        )
    finally:
        p.disconnect(physicsClientId=c)
