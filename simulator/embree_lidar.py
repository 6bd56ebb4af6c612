"""Ring LiDAR traced with Embree (``embreex``) against a triangle copy of the PyBullet world.

Why: ``rayTestBatch`` costs ~12-15 ms per light scan and ~33-47 ms per paper scan on the 2-core
machine (issue 15), a third of an in-process slot; Embree traces the same rays against a few
thousand triangles in a fraction of that. PyBullet stays the reference: this caster reproduces
its hits (``tests/simulator/test_embree_lidar.py`` holds the agreement on recorded world states;
where they differ by more than 1 mm, the cause is measured ray by ray, see :class:`Agreement`)
and is selected with ``sim.lidar_backend = "embree"``.

Same rays, same contract. :class:`EmbreeLidar` is a :class:`simulator.lidar.Lidar` whose
``cast`` returns the same ``(ranges, valid)`` in the same ray order: every ray starts at
``min_range`` along its direction and ends at ``max_range``; a ray whose first hit is on an
excluded body gives no point and is not re-cast. ``scan`` is inherited unchanged.

The scene, built from PyBullet itself (``getCollisionShapeData`` / ``getMeshData``), shape by
shape, in each link's inertial frame (the frame PyBullet reports collision frames in and poses
with ``getBasePositionAndOrientation`` / ``getLinkState``):

* ``GEOM_BOX``: 12 triangles, exact (Bullet keeps a box's collision margin inside its extents).
* ``GEOM_MESH`` named ``unknown_file``: a convex hull. PyBullet's URDF importer turns every URDF
  ``<cylinder>`` (the wheels, the LiDAR puck and mast) into a 32-step convex hull reported this
  way. The hull's points come from ``getMeshData``; its faces are found here, and every face is
  pushed out by Bullet's URDF collision margin (1 mm), because Bullet's ray cast against a hull
  includes the margin (measured: a wheel's flat face is hit 1 mm outside its points). The hull's
  edges are sharp here where Bullet rounds them with the 1 mm margin: at most 0.4 mm of
  difference, on edge rays only.
* ``GEOM_MESH`` from a mesh file: ``NotImplementedError``. Tried on pybullet_data's
  ``duck_vhacd.urdf``, the hull of ``getMeshData``'s points does not match what Bullet traces
  (3.4% of rays disagree), so it is refused rather than approximated.
* ``GEOM_PLANE``: a square of half-side :data:`PLANE_HALF_EXTENT_M` in the plane (the floor is an
  infinite plane in Bullet; the square covers every ray of a sensor inside the hall).
* anything else (sphere, capsule, implicit cylinder, heightfield): ``NotImplementedError`` too;
  the warehouse contains none, and a silent approximation would break the hit-for-hit agreement.

Static and moving bodies. A body whose base has zero mass and no joints (the floor, the walls and
shelves compound) is static: its triangles are put in the world frame once per
:meth:`EmbreeWorldScene.rebuild` (once per episode). Every other body (the UGVs' links, the
plates on their hinges, the cargo box) is moving: its triangles are kept in link frames and
re-posed from PyBullet on :meth:`EmbreeWorldScene.repose` (~1.6k triangles). Embree (as
``embreex`` exposes it) has no instancing and no edits after commit, so the two halves live in two
Embree scenes: a ray is traced through the static one, then through the moving one with its far
limit set to the static hit, so the moving scene only reports a nearer hit.

Float32. Embree traces in float32; in a hall of ~20 m and ranges up to 30 m, the rounding is a few
micrometres, far below the 1 mm the agreement check allows.
"""

from __future__ import annotations

import functools
import itertools
import time
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pybullet as p

from simulator.lidar import Lidar, quat_to_matrix
from ugvedge.config import LidarPreset

if TYPE_CHECKING:
    from simulator.world import WarehouseWorld

try:  # embreex is a pinned dependency; the import is guarded so the PyBullet path never needs it
    from embreex import rtcore as _rtc
    from embreex import rtcore_scene as _rtcs
    from embreex.mesh_construction import TriangleMesh as _TriangleMesh
except ImportError as _err:  # pragma: no cover - depends on the installation
    _rtc = None
    _rtcs = None
    _TriangleMesh = None
    EMBREEX_IMPORT_ERROR: ImportError | None = _err
else:
    EMBREEX_IMPORT_ERROR = None

# Bullet's URDF importer margin on convex hulls (gUrdfDefaultCollisionMargin); measured in
# tests/simulator/test_embree_lidar.py: a wheel's cap is hit 1 mm outside its hull points
URDF_HULL_MARGIN_M = 0.001
PLANE_HALF_EXTENT_M = 1000.0
MAX_HULL_POINTS = 256  # the face search below is brute force (O(n^3)); PyBullet's hulls have 64

# Box corners (unit cube, +-1) and its 12 triangles, outward counter-clockwise.
_BOX_CORNERS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
_BOX_TRIANGLES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # x = -1
        [4, 6, 7], [4, 7, 5],  # x = +1
        [0, 4, 5], [0, 5, 1],  # y = -1
        [2, 3, 7], [2, 7, 6],  # y = +1
        [0, 2, 6], [0, 6, 4],  # z = -1
        [1, 5, 7], [1, 7, 3],  # z = +1
    ]
)  # fmt: skip

_HULL_CACHE: dict[bytes, np.ndarray] = {}


def embreex_available() -> bool:
    """Whether ``embreex`` imported (the Embree backend needs it; PyBullet's does not)."""
    return EMBREEX_IMPORT_ERROR is None


def _require_embreex() -> None:
    if EMBREEX_IMPORT_ERROR is not None:
        raise ImportError(
            "sim.lidar_backend='embree' needs the embreex package (pip install embreex); "
            f"importing it failed: {EMBREEX_IMPORT_ERROR}"
        ) from EMBREEX_IMPORT_ERROR


def quats_to_matrices(quats_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(K, 3, 3)`` of unit quaternions ``(K, 4)`` (x, y, z, w), normalized."""
    q = np.asarray(quats_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


# ----------------------------------------------------------------------------- triangulation
def box_triangles(full_extents: Sequence[float]) -> np.ndarray:
    """The 12 triangles ``(12, 3, 3)`` of a box of the given full extents, centred at 0."""
    corners = _BOX_CORNERS * (np.asarray(full_extents, dtype=np.float64) / 2.0)
    return corners[_BOX_TRIANGLES]


def plane_triangles(normal: Sequence[float], half_extent_m: float) -> np.ndarray:
    """Two triangles ``(2, 3, 3)``: a square of half-side ``half_extent_m`` through the origin,
    normal to ``normal`` (Bullet's ``GEOM_PLANE`` of a collision shape has constant 0)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    h = float(half_extent_m)
    c = np.array([-u - v, u - v, u + v, -u + v]) * h
    return np.array([[c[0], c[1], c[2]], [c[0], c[2], c[3]]])


def convex_hull_triangles(points: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """Triangles ``(T, 3, 3)`` of the convex hull of ``points``, each face pushed out by
    ``margin_m`` (the flat faces of the hull Minkowski-summed with a sphere of that radius).

    The face search is brute force over point triples, which handles coplanar points (a
    cylinder's 32-point caps) without special cases; it is cached by the points' bytes, since the
    same URDF's hulls come back every episode. Raises ValueError if a point lies strictly inside
    the hull (a concave mesh, which Bullet would not trace as this hull).
    """
    pts = np.unique(np.asarray(points, dtype=np.float64).reshape(-1, 3), axis=0)
    key = pts.tobytes() + np.float64(margin_m).tobytes()
    cached = _HULL_CACHE.get(key)
    if cached is not None:
        return cached
    n = len(pts)
    if n < 4:
        raise ValueError(f"a convex hull needs >= 4 distinct points, got {n}")
    if n > MAX_HULL_POINTS:
        raise NotImplementedError(
            f"convex mesh of {n} points: the brute-force face search stops at {MAX_HULL_POINTS}"
        )
    scale = float(np.ptp(pts, axis=0).max())
    tol = 1e-6 * scale
    tri = np.array(list(itertools.combinations(range(n), 3)))
    normals = np.cross(pts[tri[:, 1]] - pts[tri[:, 0]], pts[tri[:, 2]] - pts[tri[:, 0]])
    lens = np.linalg.norm(normals, axis=1)
    keep = lens > tol * scale
    tri, normals = tri[keep], normals[keep] / lens[keep, None]
    offsets = np.einsum("ij,ij->i", normals, pts[tri[:, 0]])
    faces: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # members mask -> (outward n, members)
    for lo in range(0, len(tri), 8192):
        s = pts @ normals[lo : lo + 8192].T - offsets[lo : lo + 8192]  # (n, chunk)
        below = (s <= tol).all(axis=0)
        above = (s >= -tol).all(axis=0)
        if np.any(below & above):
            raise ValueError("the points are coplanar: a flat mesh has no convex hull volume")
        on = np.abs(s) <= tol
        for t in np.flatnonzero(below | above):
            mask = on[:, t]
            k = np.packbits(mask).tobytes()
            if k not in faces:
                faces[k] = (normals[lo + t] * (1.0 if below[t] else -1.0), np.flatnonzero(mask))
    on_hull = np.zeros(n, dtype=bool)
    incident: list[list[np.ndarray]] = [[] for _ in range(n)]
    polygons: list[np.ndarray] = []
    for normal, members in faces.values():
        on_hull[members] = True
        for m in members:
            incident[m].append(normal)
        # order the face's points counter-clockwise about its outward normal, then fan
        q = pts[members] - pts[members].mean(axis=0)
        u = q[0] / np.linalg.norm(q[0])
        v = np.cross(normal, u)
        polygons.append(members[np.argsort(np.arctan2(q @ v, q @ u))])
    if not on_hull.all():
        raise ValueError(
            f"{int((~on_hull).sum())} of {n} mesh points lie inside their convex hull: a concave "
            "mesh (Bullet traces a concave triangle mesh, not this hull)"
        )
    moved = pts.copy()
    if margin_m:
        for i in range(n):
            normals_i = np.asarray(incident[i])
            # the point where the offset planes of its faces meet (exact for 3 faces)
            delta, *_ = np.linalg.lstsq(normals_i, np.full(len(normals_i), margin_m), rcond=None)
            moved[i] = pts[i] + delta
    out = np.array(
        [
            moved[[poly[0], poly[j], poly[j + 1]]]
            for poly in polygons
            for j in range(1, len(poly) - 1)
        ]
    )
    _HULL_CACHE[key] = out
    return out


def _pose_matrix(pos: Sequence[float], orn: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    return quat_to_matrix(orn), np.asarray(pos, dtype=np.float64)


def link_triangles(
    client_id: int, body: int, link: int, *, plane_half_extent_m: float = PLANE_HALF_EXTENT_M
) -> np.ndarray:
    """Every collision shape of ``(body, link)`` as triangles ``(T, 3, 3)`` in the link's inertial
    frame (the frame ``getCollisionShapeData`` reports shape frames in); ``(0, 3, 3)`` if none."""
    shapes = p.getCollisionShapeData(body, link, physicsClientId=client_id)
    out: list[np.ndarray] = []
    for index, shape in enumerate(shapes):
        # fields 0-1 (body, link) are garbage past the first entry of a compound in pybullet
        # 3.2.x; the geometry fields are right
        geom, dims, filename, local_pos, local_orn = (
            shape[2],
            shape[3],
            shape[4],
            shape[5],
            shape[6],
        )
        if geom == p.GEOM_BOX:
            rot, t = _pose_matrix(local_pos, local_orn)
            out.append(box_triangles(dims) @ rot.T + t)
        elif geom == p.GEOM_PLANE:
            rot, t = _pose_matrix(local_pos, local_orn)
            out.append(plane_triangles(dims, plane_half_extent_m) @ rot.T + t)
        elif geom == p.GEOM_MESH and filename == b"unknown_file":
            # a URDF cylinder's hull; getMeshData gives its points in the link's inertial frame
            count, verts = p.getMeshData(
                body, link, collisionShapeIndex=index, physicsClientId=client_id
            )
            if count <= 0:
                raise NotImplementedError(
                    f"body {body} link {link} shape {index} ({filename!r}): no mesh data"
                )
            out.append(convex_hull_triangles(np.asarray(verts), URDF_HULL_MARGIN_M))
        else:
            raise NotImplementedError(
                f"body {body} link {link} shape {index}: geometry type {geom} ({filename!r}) is "
                "not triangulated (box, plane and URDF-cylinder hull are; the warehouse has "
                "nothing else)"
            )
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


# ----------------------------------------------------------------------------- scene
@dataclass
class _Moving:
    """The moving bodies' triangles: link-frame vertices, one pose slot per (body, link)."""

    links: list[tuple[int, int]] = field(default_factory=list)  # (body, link) per pose slot
    local: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (V, 3) link frame
    slot: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (V,)
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int32))
    body: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # per face


class EmbreeWorldScene:
    """Embree copy of one PyBullet client's collision geometry: static part built once per
    :meth:`rebuild`, moving part re-posed from PyBullet on every :meth:`repose`."""

    def __init__(self, client_id: int, *, plane_half_extent_m: float = PLANE_HALF_EXTENT_M):
        _require_embreex()
        self.client_id = client_id
        self.plane_half_extent_m = float(plane_half_extent_m)
        self._device = _rtc.EmbreeDevice()  # one device for every scene (each repose makes one)
        self._static: Any = None
        self._static_body = np.zeros(0, dtype=np.int64)
        self._static_tris64 = np.zeros((0, 3, 3))
        self._moving_verts64 = np.zeros((0, 3))
        self._dynamic: Any = None
        self._moving = _Moving()
        self.static_triangles = 0
        self.moving_triangles = 0

    def rebuild(self) -> None:
        """Enumerate the bodies; triangulate the static ones in the world frame and the moving
        ones in their link frames; build the static Embree scene; then :meth:`repose`."""
        c = self.client_id
        static_tris: list[np.ndarray] = []
        static_body: list[np.ndarray] = []
        mv = _Moving()
        local: list[np.ndarray] = []
        slots: list[np.ndarray] = []
        faces: list[np.ndarray] = []
        face_body: list[np.ndarray] = []
        vertex_count = 0
        for i in range(p.getNumBodies(physicsClientId=c)):
            body = p.getBodyUniqueId(i, physicsClientId=c)
            joints = p.getNumJoints(body, physicsClientId=c)
            base_mass = p.getDynamicsInfo(body, -1, physicsClientId=c)[0]
            if joints == 0 and base_mass == 0.0:
                tris = link_triangles(c, body, -1, plane_half_extent_m=self.plane_half_extent_m)
                if len(tris):
                    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
                    rot, t = _pose_matrix(pos, orn)
                    static_tris.append(tris @ rot.T + t)
                    static_body.append(np.full(len(tris), body, dtype=np.int64))
                continue
            for link in range(-1, joints):
                tris = link_triangles(c, body, link, plane_half_extent_m=self.plane_half_extent_m)
                if not len(tris):
                    continue
                # shared vertices: Embree's mesh copy costs per vertex and per index
                verts, inverse = np.unique(tris.reshape(-1, 3), axis=0, return_inverse=True)
                local.append(verts)
                slots.append(np.full(len(verts), len(mv.links), dtype=np.int64))
                faces.append(vertex_count + inverse.reshape(-1, 3))
                face_body.append(np.full(len(tris), body, dtype=np.int64))
                mv.links.append((body, link))
                vertex_count += len(verts)
        if local:
            mv.local = np.concatenate(local)
            mv.slot = np.concatenate(slots)
            mv.faces = np.concatenate(faces).astype(np.int32)
            mv.body = np.concatenate(face_body)
        self._moving = mv
        self.moving_triangles = len(mv.body)
        self._static_body = np.concatenate(static_body) if static_body else self._static_body[:0]
        self.static_triangles = len(self._static_body)
        self._static_tris64 = np.concatenate(static_tris) if static_tris else np.zeros((0, 3, 3))
        self._static = self._new_scene(
            self._static_tris64.astype(np.float32) if static_tris else None
        )
        self.repose()

    def repose(self) -> None:
        """Read every moving link's pose from PyBullet and rebuild the moving Embree scene."""
        mv = self._moving
        if not mv.links:
            self._dynamic = None
            return
        c = self.client_id
        pos = np.empty((len(mv.links), 3))
        orn = np.empty((len(mv.links), 4))
        by_body: dict[int, list[tuple[int, int]]] = {}
        for k, (body, link) in enumerate(mv.links):
            by_body.setdefault(body, []).append((k, link))
        for body, entries in by_body.items():
            links = [link for _, link in entries if link >= 0]
            states = (
                p.getLinkStates(body, links, computeForwardKinematics=1, physicsClientId=c)
                if links
                else []
            )
            state_of = dict(zip(links, states, strict=True))
            for k, link in entries:
                if link < 0:
                    pos[k], orn[k] = p.getBasePositionAndOrientation(body, physicsClientId=c)
                else:  # the link's inertial (centre of mass) frame, as the shapes are
                    pos[k], orn[k] = state_of[link][0], state_of[link][1]
        rot = quats_to_matrices(orn)
        world = np.einsum("vij,vj->vi", rot[mv.slot], mv.local) + pos[mv.slot]
        self._moving_verts64 = world
        self._dynamic = _rtcs.EmbreeScene(self._device)
        _TriangleMesh(self._dynamic, world.astype(np.float32), mv.faces)

    def _new_scene(self, triangles32: np.ndarray | None) -> Any:
        if triangles32 is None:
            return None
        scene = _rtcs.EmbreeScene(self._device)
        _TriangleMesh(scene, triangles32)
        return scene

    def intersect(
        self, origins: np.ndarray, directions: np.ndarray, length: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray ``origin + t * direction, 0 <= t <= length`` (unit directions):
        ``(t (M,) float32, body (M,) int64)``, ``t = length`` and ``body = -1`` for a miss."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        t = np.full(len(o), length, dtype=np.float32)
        body = np.full(len(o), -1, dtype=np.int64)
        for scene, owner in ((self._static, self._static_body), (self._dynamic, self._moving.body)):
            if scene is None:
                continue
            # the far limit is the hit so far: the moving scene answers only rays it hits nearer
            hit = scene.run(o, d, t, output=1)
            prim = hit["primID"]
            got = prim >= 0
            body[got] = owner[prim[got]]
            t = hit["tfar"]
        return t, body

    def exact_intersect(
        self, origins: np.ndarray, directions: np.ndarray, length: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`intersect` recomputed in float64 by brute force over every triangle
        (Moller-Trumbore), for a few hundred rays at most: the arbiter of the agreement check,
        which tells Embree's float32 traversal from the exact intersection with the same
        (analytically exact, for boxes and the plane) triangles."""
        tris = np.concatenate([self._static_tris64, self._moving_verts64[self._moving.faces]])
        owner = np.concatenate([self._static_body, self._moving.body])
        o_all = np.asarray(origins, dtype=np.float64)
        d_all = np.asarray(directions, dtype=np.float64)
        t_out = np.full(len(o_all), float(length))
        body_out = np.full(len(o_all), -1, dtype=np.int64)
        v0 = tris[:, 0]
        e1 = tris[:, 1] - v0
        e2 = tris[:, 2] - v0
        for lo in range(0, len(o_all), 64):
            o = o_all[lo : lo + 64, None, :]
            d = d_all[lo : lo + 64, None, :]
            pvec = np.cross(d, e2)
            det = np.einsum("rtk,tk->rt", pvec, e1)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / det
                tvec = o - v0
                u = np.einsum("rtk,rtk->rt", tvec, pvec) * inv
                qvec = np.cross(tvec, e1)
                v = np.einsum("rtk,rtk->rt", np.broadcast_to(d, qvec.shape), qvec) * inv
                t = np.einsum("rtk,tk->rt", qvec, e2) * inv
            ok = (np.abs(det) > 1e-15) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0)
            ok &= t <= length
            t = np.where(ok, t, np.inf)
            best = np.argmin(t, axis=1)
            tb = t[np.arange(len(t)), best]
            hit = np.isfinite(tb)
            t_out[lo : lo + 64][hit] = tb[hit]
            body_out[lo : lo + 64][hit] = owner[best[hit]]
        return t_out, body_out


# ----------------------------------------------------------------------------- the LiDAR
StateKey = Callable[[], tuple[object, Hashable]]


class EmbreeLidar(Lidar):
    """:class:`Lidar` with ``cast`` traced by Embree; same rays, same ``(ranges, valid)``.

    ``state_key`` tells the caster when PyBullet's state changed: a callable returning
    ``(episode, step)``. The static scene is rebuilt when ``episode`` is not the same object as
    last time (a new reset), the moving bodies are re-posed when ``(episode, step)`` changed, and
    otherwise the scene is reused (both UGVs' scans of one slot share one re-pose). Without
    ``state_key`` every cast rebuilds the whole scene, which is always right and slower.
    ``num_threads`` is accepted for the common signature and unused: ``embreex`` traces on the
    calling thread.
    """

    def __init__(
        self,
        client_id: int,
        preset: LidarPreset,
        *,
        vfov_deg: float,
        min_range_m: float,
        max_range_m: float,
        num_threads: int = 0,
        state_key: StateKey | None = None,
        plane_half_extent_m: float = PLANE_HALF_EXTENT_M,
    ) -> None:
        super().__init__(
            client_id,
            preset,
            vfov_deg=vfov_deg,
            min_range_m=min_range_m,
            max_range_m=max_range_m,
            num_threads=num_threads,
        )
        self.scene = EmbreeWorldScene(client_id, plane_half_extent_m=plane_half_extent_m)
        self.state_key = state_key
        self._episode: object = _NEVER
        self._step: Hashable = _NEVER
        self.repose_s_total = 0.0  # seconds spent rebuilding / re-posing: the scene-update share
        self.reposes = 0  # rebuilds + re-poses done

    def sync(self) -> None:
        """Bring the Embree scene up to PyBullet's state (see the class docstring)."""
        t0 = time.perf_counter()
        if self.state_key is None:
            self.scene.rebuild()
        else:
            episode, step = self.state_key()
            if episode is not self._episode:
                self.scene.rebuild()
            elif step != self._step:
                self.scene.repose()
            else:
                return
            self._episode, self._step = episode, step
        self.repose_s_total += time.perf_counter() - t0
        self.reposes += 1

    def _world_rays(
        self, origin: Sequence[float], quat_xyzw: Sequence[float]
    ) -> tuple[np.ndarray, np.ndarray]:
        rot = quat_to_matrix(quat_xyzw)
        o = np.asarray(origin, dtype=np.float64).reshape(1, 3)
        dirs = self.directions @ rot.T
        return dirs * self.min_range_m + o, dirs

    def cast(
        self,
        origin: Sequence[float],
        quat_xyzw: Sequence[float],
        exclude_bodies: Iterable[int] = (),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Trace every ray; return ``(ranges (N,) float64, valid (N,) bool)`` in ray order.

        ``valid`` is False for misses and for rays whose first hit is an excluded body.
        """
        return self.cast_many([(origin, quat_xyzw, exclude_bodies)])[0]

    def cast_many(
        self,
        sensors: Sequence[tuple[Sequence[float], Sequence[float], Iterable[int]]],
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Several sensors' rays (``(origin, quat_xyzw, exclude_bodies)`` each) in one Embree
        pass against one synced scene; one ``(ranges, valid)`` per sensor, as :meth:`cast`."""
        self.sync()
        rays = [self._world_rays(origin, quat) for origin, quat, _ in sensors]
        starts = np.concatenate([s for s, _ in rays])
        dirs = np.concatenate([d for _, d in rays])
        t, body = self.scene.intersect(starts, dirs, self._span)
        out = []
        n = self.rays
        for k, (_, _, exclude) in enumerate(sensors):
            b = body[k * n : (k + 1) * n]
            valid = b >= 0
            excluded = list(exclude)
            if excluded:
                valid &= ~np.isin(b, excluded)
            out.append((self.min_range_m + t[k * n : (k + 1) * n].astype(np.float64), valid))
        return out


class _Never:
    """Sentinel: no state seen yet."""


_NEVER = _Never()


# ----------------------------------------------------------------------------- check and timing
GRAZE_SHIFT_M = 1e-3  # a disagreement is "grazing" if a sideways shift this small resolves it
RANGE_TOL_M = 1e-3
EXACT_TOL_M = 1e-5  # Embree's float32 hit vs the float64 one: a few micrometres at 30 m


@dataclass(frozen=True)
class Agreement:
    """Embree vs ``rayTestBatch`` on the same rays of one or more scans.

    A ray *disagrees* if the two casters differ on ``valid``, or both hit and their ranges differ
    by more than 1 mm. Each disagreeing ray gets a record (see :func:`compare_cast`) with a
    ``cause``:

    * ``pybullet_range``: both hit the same body, Embree's range equals the exact float64
      intersection (within 10 um) and PyBullet's does not. Bullet traces a ray against a convex
      shape with ``btSubsimplexConvexCast``, which stops once the ray point is within
      ``sqrt(1e-4)`` = 1 cm of the shape, so its hit can fall short of the surface, by more at
      shallow incidence.
    * ``grazing``: Embree reproduces PyBullet's verdict (and range, within 1 mm) with the ray
      shifted sideways by at most 1 mm at the nearer hit: the ray skims an edge, and which side
      of it passes is decided by each engine's tolerance (the same 1 cm stop lets Bullet report
      a hit on a ray that misses a box corner by a fraction of a millimetre).
    * ``unexplained``: neither; the check fails on any.
    """

    rays: int
    valid_disagree: int  # rays valid in one caster and not the other
    both_valid: int
    over_1mm: int  # rays both hit whose ranges differ by more than 1 mm
    max_abs_diff_m: float  # over every ray both hit
    p999_abs_diff_m: float  # over every ray both hit
    max_abs_diff_agreeing_m: float  # over the rays both hit that are not disagreements
    disagreements: tuple[dict[str, Any], ...]

    @property
    def valid_agree_fraction(self) -> float:
        return 1.0 - self.valid_disagree / max(self.rays, 1)

    @property
    def disagree_fraction(self) -> float:
        return len(self.disagreements) / max(self.rays, 1)

    @property
    def unexplained(self) -> tuple[dict[str, Any], ...]:
        return tuple(r for r in self.disagreements if r["cause"] == "unexplained")

    def summary(self) -> dict[str, Any]:
        """The figures, JSON-ready; the records are counted by cause and by the bodies hit."""
        by_cause: dict[str, int] = {}
        by_body: dict[str, int] = {}
        for r in self.disagreements:
            by_cause[r["cause"]] = by_cause.get(r["cause"], 0) + 1
            key = f"{r['cause']}: pybullet_body={r['pybullet_body']} embree_body={r['embree_body']}"
            by_body[key] = by_body.get(key, 0) + 1
        short = [
            r["exact_range_m"] - r["pybullet_range_m"]
            for r in self.disagreements
            if r["cause"] == "pybullet_range"
        ]
        return {
            "rays": self.rays,
            "valid_agree_fraction": self.valid_agree_fraction,
            "valid_disagree": self.valid_disagree,
            "both_valid": self.both_valid,
            "over_1mm": self.over_1mm,
            "max_abs_diff_mm": 1e3 * self.max_abs_diff_m,
            "p999_abs_diff_mm": 1e3 * self.p999_abs_diff_m,
            "max_abs_diff_agreeing_mm": 1e3 * self.max_abs_diff_agreeing_m,
            "disagreements": len(self.disagreements),
            "disagree_fraction": self.disagree_fraction,
            "by_cause": by_cause,
            "by_cause_and_body": by_body,
            # exact - PyBullet on the pybullet_range rays: positive = PyBullet's hit falls short
            "pybullet_short_of_exact_mm_min": 1e3 * min(short) if short else 0.0,
            "pybullet_short_of_exact_mm_max": 1e3 * max(short) if short else 0.0,
        }


def _perpendiculars(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    a = np.cross(d, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(d, a)


def compare_cast(
    reference: Lidar,
    embree: EmbreeLidar,
    origin: Sequence[float],
    quat_xyzw: Sequence[float],
    exclude_bodies: Iterable[int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """Cast one sensor's rays with both casters; return both ``(ranges, valid)`` and a record per
    disagreeing ray: ray index, its cause (see :class:`Agreement`), the verdicts, ranges and
    first-hit bodies of PyBullet, Embree and the exact float64 intersection, and PyBullet's hit
    point."""
    excl = list(exclude_bodies)
    r_ref, v_ref = reference.cast(origin, quat_xyzw, excl)
    r_emb, v_emb = embree.cast(origin, quat_xyzw, excl)
    both = v_ref & v_emb
    bad = np.flatnonzero((v_ref != v_emb) | (both & (np.abs(r_ref - r_emb) > RANGE_TOL_M)))
    if not len(bad):
        return r_ref, v_ref, r_emb, v_emb, []
    rot = quat_to_matrix(quat_xyzw)
    o = np.asarray(origin, dtype=np.float64)
    dirs = reference.directions[bad] @ rot.T
    starts = o + dirs * reference.min_range_m
    hits = p.rayTestBatch(
        starts, o + dirs * reference.max_range_m, physicsClientId=reference.client_id
    )
    span = reference.max_range_m - reference.min_range_m
    # the scene is synced by embree.cast above
    _, emb_body = embree.scene.intersect(starts, dirs, span)
    t_exact, exact_body = embree.scene.exact_intersect(starts, dirs, span)
    r_exact = reference.min_range_m + t_exact
    v_exact = (exact_body >= 0) & ~np.isin(exact_body, excl)
    ref_body = np.array([h[0] for h in hits], dtype=np.int64)
    emb_is_exact = (v_exact == v_emb[bad]) & (
        ~v_exact | (np.abs(r_exact - r_emb[bad]) <= EXACT_TOL_M)
    )
    range_error = (
        emb_is_exact
        & v_ref[bad]
        & v_exact
        & (ref_body == exact_body)
        & (np.abs(r_exact - r_ref[bad]) > RANGE_TOL_M)
    )
    # the ray swung sideways by GRAZE_SHIFT_M at the nearer of the two hits, 8 ways
    near = np.minimum(
        np.where(v_ref[bad], r_ref[bad], np.inf), np.where(v_emb[bad], r_emb[bad], np.inf)
    )
    near = np.where(np.isfinite(near), near, reference.max_range_m)
    a, b = _perpendiculars(dirs)
    grazing = np.zeros(len(bad), dtype=bool)
    for ang in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
        d2 = dirs + (GRAZE_SHIFT_M / near)[:, None] * (np.cos(ang) * a + np.sin(ang) * b)
        d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
        t2, body2 = embree.scene.intersect(o + d2 * reference.min_range_m, d2, span)
        valid2 = (body2 >= 0) & ~np.isin(body2, excl)
        ranges2 = reference.min_range_m + t2.astype(np.float64)
        grazing |= (valid2 == v_ref[bad]) & (
            ~v_ref[bad] | (np.abs(ranges2 - r_ref[bad]) <= RANGE_TOL_M)
        )
    cause = np.where(range_error, "pybullet_range", np.where(grazing, "grazing", "unexplained"))
    records = [
        {
            "ray": int(i),
            "cause": str(cause[k]),
            "pybullet_valid": bool(v_ref[i]),
            "embree_valid": bool(v_emb[i]),
            "exact_valid": bool(v_exact[k]),
            "pybullet_range_m": float(r_ref[i]),
            "embree_range_m": float(r_emb[i]),
            "exact_range_m": float(r_exact[k]),
            "pybullet_body": int(ref_body[k]),
            "pybullet_link": int(hits[k][1]),
            "embree_body": int(emb_body[k]),
            "exact_body": int(exact_body[k]),
            "pybullet_hit": tuple(float(x) for x in hits[k][3]),
        }
        for k, i in enumerate(bad)
    ]
    return r_ref, v_ref, r_emb, v_emb, records


def drive_and_record(
    world: WarehouseWorld, seeds: Iterable[int], slots: Sequence[int]
) -> Iterable[tuple[int, int]]:
    """Reset each seed and drive the pair with the expert; yield ``(seed, slot)`` at each slot
    count in ``slots`` (before that slot's step), so the caller can scan the recorded state."""
    from simulator.expert import ExpertController

    wanted = set(slots)
    for seed in seeds:
        world.reset(seed)
        ctrl = ExpertController(world.sim)
        for slot in range(max(wanted) + 1):
            if slot in wanted:
                yield seed, slot
            if world.outcome() is not None:
                break
            st = world.state()
            for role, (lin, ang) in ctrl.act(st).items():
                world.set_command(role, lin, ang, st.sim_time)
            world.step_slot()


def _casters(world: WarehouseWorld, state_key: StateKey | None = None) -> tuple[Lidar, EmbreeLidar]:
    """PyBullet's and Embree's caster for ``world``'s LiDAR settings."""
    s = world.sim
    reference = Lidar(
        world.client_id,
        s.preset(),
        vfov_deg=s.lidar_vfov_deg,
        min_range_m=s.lidar_min_range_m,
        max_range_m=s.lidar_max_range_m,
        num_threads=s.lidar_threads,
    )
    embree = EmbreeLidar(
        world.client_id,
        s.preset(),
        vfov_deg=s.lidar_vfov_deg,
        min_range_m=s.lidar_min_range_m,
        max_range_m=s.lidar_max_range_m,
        state_key=state_key,
    )
    return reference, embree


def agreement_on_world(
    world: WarehouseWorld, seeds: Iterable[int], slots: Sequence[int]
) -> Agreement:
    """Drive the pair with the expert for each seed; at each slot count in ``slots`` scan from
    both UGVs (own body excluded, as ``WarehouseWorld.scan``) with PyBullet's caster and
    Embree's; pool the agreement over every ray."""
    from ugvedge.config import ROLES

    reference, embree = _casters(world)  # no state_key: every cast rebuilds from PyBullet
    diffs: list[np.ndarray] = []  # |range difference| of every ray both hit
    diffs_ok: list[np.ndarray] = []  # the same, disagreeing rays left out
    rays = disagree = 0
    records: list[dict[str, Any]] = []
    for seed, slot in drive_and_record(world, seeds, slots):
        for role in ROLES:
            pos, quat = world.lidar_pose(role)
            excl = [world.robot_body(role)]
            r_ref, v_ref, r_emb, v_emb, rec = compare_cast(reference, embree, pos, quat, excl)
            rays += len(v_ref)
            disagree += int((v_ref != v_emb).sum())
            both = v_ref & v_emb
            diff = np.abs(r_ref - r_emb)
            diffs.append(diff[both])
            agreeing = both.copy()
            agreeing[[r["ray"] for r in rec]] = False
            diffs_ok.append(diff[agreeing])
            records += [dict(r, seed=seed, slot=slot, role=role) for r in rec]
    d = np.concatenate(diffs) if diffs else np.zeros(0)
    d_ok = np.concatenate(diffs_ok) if diffs_ok else np.zeros(0)
    return Agreement(
        rays=rays,
        valid_disagree=disagree,
        both_valid=len(d),
        over_1mm=int((d > RANGE_TOL_M).sum()),
        max_abs_diff_m=float(d.max()) if len(d) else 0.0,
        p999_abs_diff_m=float(np.quantile(d, 0.999)) if len(d) else 0.0,
        max_abs_diff_agreeing_m=float(d_ok.max()) if len(d_ok) else 0.0,
        disagreements=tuple(records),
    )


def time_scans(world: WarehouseWorld, repeats: int = 20) -> dict[str, Any]:
    """Wall time of each caster on the world's current state, both UGVs, same process, the
    variants interleaved in every repeat so load from other processes hits them alike.

    Keys (medians, ms): ``pybullet_scan`` (one ``rayTestBatch`` cast); ``embree_scan`` (re-pose
    the moving bodies + trace: a scan right after a physics step); ``embree_trace`` (trace only:
    the second role's scan of the same step); ``embree_repose``; ``embree_pair`` (both roles in
    one ``cast_many`` after one re-pose) and ``pybullet_pair`` (two casts); ``embree_rebuild``
    (the static scene, once per episode). ``speedup_in_world`` = ``pybullet_pair /
    embree_world_pair``, where ``embree_world_pair`` is what ``WarehouseWorld`` does per slot
    (one re-pose, two traced scans).
    """
    import os

    from ugvedge.config import ROLES

    episode = object()
    steps = itertools.count()
    # `moving` sees a new step on every sync (re-pose each cast); `fixed` never does (trace only)
    reference, moving = _casters(world, state_key=lambda: (episode, next(steps)))
    _, fixed = _casters(world, state_key=lambda: (episode, 0))
    sensors = [(*world.lidar_pose(role), [world.robot_body(role)]) for role in ROLES]
    rebuild = []
    for _ in range(3):
        t0 = time.perf_counter()
        moving.scene.rebuild()
        rebuild.append(time.perf_counter() - t0)
    fixed.sync()
    keys = (
        "pybullet_scan",
        "embree_scan",
        "embree_trace",
        "embree_repose",
        "pybullet_pair",
        "embree_pair",
        "embree_world_pair",
    )
    samples: dict[str, list[float]] = {k: [] for k in keys}

    def timed(key: str, fn: Callable[[], object]) -> float:
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        samples[key].append(dt)
        return dt

    for _ in range(repeats):
        pybullet_pair = traced = 0.0
        for sensor in sensors:
            pybullet_pair += timed("pybullet_scan", functools.partial(reference.cast, *sensor))
        samples["pybullet_pair"].append(pybullet_pair)
        for sensor in sensors:
            timed("embree_scan", functools.partial(moving.cast, *sensor))
        for sensor in sensors:
            traced += timed("embree_trace", functools.partial(fixed.cast, *sensor))
        repose = timed("embree_repose", moving.scene.repose)
        samples["embree_world_pair"].append(repose + traced)
        timed("embree_pair", lambda: moving.cast_many(sensors))
    out: dict[str, Any] = {k: 1e3 * float(np.median(v)) for k, v in samples.items()}
    out |= {f"{k}_min": 1e3 * float(np.min(v)) for k, v in samples.items()}
    out["embree_rebuild"] = 1e3 * float(np.median(rebuild))
    out["speedup_in_world"] = out["pybullet_pair"] / out["embree_world_pair"]
    out["speedup_scan"] = out["pybullet_scan"] / out["embree_scan"]
    out["rays_per_scan"] = reference.rays
    out["static_triangles"] = moving.scene.static_triangles
    out["moving_triangles"] = moving.scene.moving_triangles
    out["lidar_threads"] = world.sim.lidar_threads
    out["cpus"] = os.cpu_count()
    out["loadavg_1min"] = os.getloadavg()[0]
    return out
