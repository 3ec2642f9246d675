"""Robot-vs-world collision queries for the planner: pinocchio geometry + coal, one broadphase.

Frames: the scene mesh and placed objects are in the world frame (z up, metres); robot configurations
are pinocchio ``q`` (planar root ``[x, y, cos, sin]``, see :mod:`services.robots.model`).

The scene collider is the world's mesh with the floor removed (triangles entirely below
``floor_clearance_m``: the wheels stand on it; the base footprint is checked on the 2-D occupancy grid),
cut into ``tile_m`` xy tiles so that the broadphase only runs the narrow phase of a link against the
scene tiles around it (one BVH spanning the room would put every link inside its bounding box).

Robot geometry comes twice: the URDF's link geometries for the self pairs (their filtering is per link
pair), and per joint body one BVH of all its triangle meshes and boxes (exact: a box is 12 triangles) with
its spheres and cylinders as they are, for every pair against the world. A hand has some forty link
geometries on one rigid body; merged, the broadphase no longer visits their mutual overlaps on every query
(robot-vs-scene queries ~2.5x faster, same answers). The self pairs are screened on the links' convex
hulls first (GJK on a hull is far cheaper than BVH against BVH): a hull contains its mesh, so a pair whose
hulls keep their margin keeps it with the meshes too, and only the pairs whose hulls do not are decided on
the meshes (same answers, ~4x faster on planned postures).

Checked pairs: the robot's self-collision pairs (:class:`~services.robots.collision.SelfCollisionChecker`
filtering: no adjacent links, none touching in the neutral posture), every robot body against every
scene tile and every placed object, and carried objects (attached to an end-effector frame) against the
scene, the placed objects and the robot's bodies other than the carrying hand's. Objects can be switched
off per query (the target object while the hand is in contact with it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import coal
import numpy as np
import pinocchio as pin
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

from services.robots.collision import SelfCollisionChecker
from services.robots.model import FloatArray, Robot
from services.scenes.mesh_collision import MeshBody, bvh_from_arrays

IntArray = NDArray[np.int64]

NAV_TOP_MARGIN_M = 0.05  # unobserved space this far above the driving robot's top still blocks the grid


def scene_collider(mesh: trimesh.Trimesh, frontier: trimesh.Trimesh | None = None) -> trimesh.Trimesh:
    """The mesh a world's collisions are checked against: its surfaces plus, for a reconstruction, the
    frontier that closes the space no camera saw (:mod:`services.reconstruction.unobserved`)."""
    if frontier is None or not len(frontier.faces):
        return mesh
    return trimesh.Trimesh(
        np.concatenate([mesh.vertices, frontier.vertices]),
        np.concatenate([mesh.faces, np.asarray(frontier.faces) + len(mesh.vertices)]),
        process=False,
    )


def driving_frontier(frontier: trimesh.Trimesh, robot: Robot) -> trimesh.Trimesh:
    """The part of ``frontier`` the occupancy grid blocks: up to the driving robot's top
    (:func:`navigation_top`, plus ``NAV_TOP_MARGIN_M``). The grid keeps a robot's whole turning disc clear
    of it, also along the demo's own path: the demo's robot proved the space its body took free (the
    reconstruction carves it), not the rest of that disc."""
    tri = frontier.vertices[frontier.faces]
    keep = tri[:, :, 2].min(axis=1) <= navigation_top(robot) + NAV_TOP_MARGIN_M
    return trimesh.Trimesh(frontier.vertices, frontier.faces[keep], process=False)


def navigation_top(robot: Robot) -> float:
    """Height (m) of the robot's highest collision geometry (its bounding sphere's top) in the navigation
    posture: space above it does not block driving (arm motions up there are checked in 3-D)."""
    gm = robot.collision_model
    gd = pin.GeometryData(gm)
    pin.updateGeometryPlacements(
        robot.model, robot.new_data(), gm, gd, robot.q((0.0, 0.0, 0.0), robot.navigation_joints())
    )
    top = 0.0
    for g, M in zip(gm.geometryObjects, gd.oMg, strict=True):
        g.geometry.computeLocalAABB()
        centre = M.act(np.asarray(g.geometry.aabb_center, dtype=float))
        top = max(top, float(centre[2] + g.geometry.aabb_radius))
    return top


def padded_bvh(vertices: FloatArray, faces: IntArray, pad_m: float) -> coal.BVHModelOBBRSS:
    """A BVH of the triangles whose bounding box (what the broadphase compares) is ``pad_m`` larger on every
    side: two vertices no triangle uses, at the box's corners moved out. The broadphase ignores security
    margins; padded, a pair closer than a margin <= ``pad_m`` always reaches the narrow phase, which sees
    only the triangles. (Robot links are not padded: their boxes are cubes around their bounding spheres,
    far larger than the links; a self pair closer than its 1 cm between two such cubes can be missed.)"""
    v = np.asarray(vertices, dtype=float)
    return bvh_from_arrays(np.vstack([v, v.min(axis=0) - pad_m, v.max(axis=0) + pad_m]), faces)


def convex_hull_geometry(geom: coal.CollisionGeometry) -> coal.CollisionGeometry:
    """The convex hull (a ``coal.Convex``, in the geometry's own frame) of a BVH mesh; other shapes (boxes,
    spheres, cylinders: convex already) and flat meshes (no 3-D hull) unchanged. Contains the geometry, so
    whatever misses the hull by a distance misses the geometry by at least as much."""
    if not isinstance(geom, coal.BVHModelBase):
        return geom
    v = np.asarray(geom.vertices(), dtype=float)
    try:
        hull = ConvexHull(v)
    except QhullError:
        return geom
    used = np.unique(hull.simplices)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    points = coal.StdVec_Vec3s()
    for point in v[used]:
        points.append(point)
    triangles = coal.StdVec_Triangle()
    for a, b, c in remap[hull.simplices]:
        triangles.append(coal.Triangle(int(a), int(b), int(c)))
    convex = coal.Convex(points, triangles)
    convex.computeLocalAABB()
    return convex


def _triangles(geom: pin.GeometryObject) -> tuple[FloatArray, IntArray] | None:
    """``(vertices, faces)`` of a mesh or box geometry in its parent joint's frame; None for other shapes."""
    g = geom.geometry
    if isinstance(g, coal.BVHModelOBBRSS):
        v = np.asarray(g.vertices(), dtype=float)
        f = np.array([[t[0], t[1], t[2]] for t in (g.tri_indices(i) for i in range(g.num_tris))], np.int64)
    elif isinstance(g, coal.Box):
        box = trimesh.creation.box(extents=2.0 * np.asarray(g.halfSide, dtype=float))
        v, f = np.asarray(box.vertices, dtype=float), np.asarray(box.faces, dtype=np.int64)
    else:
        return None
    M = geom.placement.homogeneous
    return v @ M[:3, :3].T + M[:3, 3], f


def joint_bodies(geoms: list[pin.GeometryObject]) -> list[pin.GeometryObject]:
    """The robot's collision geometry per rigid body: for each joint one BVH of every mesh and box on it (in
    the joint's frame, named ``body_<first geometry>``, parented to that geometry's frame), then every
    other shape (sphere, cylinder) unchanged. Collides with anything exactly as its parts together do."""
    merged: dict[int, list[tuple[pin.GeometryObject, FloatArray, IntArray]]] = {}
    others = []
    for g in geoms:
        tri = _triangles(g)
        if tri is None:
            others.append(g)
        else:
            merged.setdefault(g.parentJoint, []).append((g, *tri))
    out = []
    for joint, parts in merged.items():
        first = parts[0][0]
        offsets = np.cumsum([0] + [len(v) for _, v, _ in parts[:-1]])
        v = np.vstack([v for _, v, _ in parts])
        f = np.vstack([f + o for (_, _, f), o in zip(parts, offsets, strict=True)])
        out.append(
            pin.GeometryObject(
                f"body_{first.name}", joint, first.parentFrame, pin.SE3.Identity(), bvh_from_arrays(v, f)
            )
        )
    return out + [pin.GeometryObject(g) for g in others]


@dataclass(frozen=True)
class CollisionConfig:
    scene_margin_m: float = 0.02  # clearance kept from the scene (robot and carried objects)
    object_margin_m: float = 0.01  # clearance kept from placed objects
    floor_clearance_m: float = 0.03
    tile_m: float = 0.75
    # clearance from the scene while the demo's contact is replayed: its hand came close to the table, and
    # a reconstructed board or edge is a centimetre or two off
    replay_scene_margin_m: float = 0.01


def scene_tiles(
    mesh: trimesh.Trimesh, floor_clearance_m: float, tile_m: float
) -> list[tuple[FloatArray, IntArray]]:
    """The mesh without its floor, split by triangle centroid into xy tiles: ``(vertices, faces)`` each."""
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    keep = v[f, 2].max(axis=1) >= floor_clearance_m
    f = f[keep]
    if len(f) == 0:
        return []
    centroid = v[f].mean(axis=1)
    cell = np.floor(centroid[:, :2] / tile_m).astype(np.int64)
    _, tile = np.unique(cell, axis=0, return_inverse=True)
    tiles = []
    for t in range(int(tile.max()) + 1):
        ft = f[tile.reshape(-1) == t]
        used, inverse = np.unique(ft.reshape(-1), return_inverse=True)
        tiles.append((v[used], inverse.reshape(-1, 3).astype(np.int64)))
    return tiles


class CollisionWorld:
    """The static part shared by every query in one world: robot geometry and scene tiles."""

    def __init__(
        self,
        robot: Robot,
        scene_mesh: trimesh.Trimesh,
        cfg: CollisionConfig = CollisionConfig(),
        self_checker: SelfCollisionChecker | None = None,
    ):
        self.robot = robot
        self.cfg = cfg
        checker = self_checker or SelfCollisionChecker(robot)
        # self pairs: the link geometries, margins per pair, broadphases shared by every query (one per
        # set of moving joints)
        self._links = checker.geom_model
        self._hulls = checker.geom_model.copy()  # the same geometry objects, meshes as convex hulls
        for g in self._hulls.geometryObjects:
            g.geometry = convex_hull_geometry(g.geometry)
        self._self_margin = self_margins(robot, checker)
        self._self: dict[frozenset[str] | None, _SelfPairs] = {}
        self._self_kin = robot.new_data()
        self._varies: dict[frozenset[str] | None, NDArray[np.bool_]] = {}
        # pinocchio joints from each joint up to the root (the planar base's joint included)
        self._chain: list[frozenset[int]] = []
        for j in range(robot.model.njoints):
            up = set()
            while j > 0:
                up.add(j)
                j = robot.model.parents[j]
            self._chain.append(frozenset(up))
        # the world's pairs: joint bodies [0, n_bodies), then scene tiles
        bodies = joint_bodies(list(checker.geom_model.geometryObjects))
        self.pad_m = max(cfg.scene_margin_m, cfg.object_margin_m)
        tiles = [
            pin.GeometryObject(f"scene_tile_{k}", 0, 0, pin.SE3.Identity(), padded_bvh(v, f, self.pad_m))
            for k, (v, f) in enumerate(scene_tiles(scene_mesh, cfg.floor_clearance_m, cfg.tile_m))
        ]
        self._padded: dict[int, tuple[MeshBody, coal.BVHModelOBBRSS]] = {}
        self._base = _geometry_model([*bodies, *tiles])
        self.bodies = range(len(bodies))
        self.tiles = range(len(bodies), len(bodies) + len(tiles))
        self._body_joint = [g.parentJoint for g in bodies]

    def padded(self, body: MeshBody) -> coal.BVHModelOBBRSS:
        """``body``'s BVH padded by :attr:`pad_m` (:func:`padded_bvh`), built once per body."""
        hit = self._padded.get(id(body))
        if hit is None or hit[0] is not body:
            v, f = np.asarray(body.mesh.vertices), np.asarray(body.mesh.faces)
            hit = self._padded[id(body)] = (body, padded_bvh(v, f, self.pad_m))
        return hit[1]

    def varies(self, joint_a: int, joint_b: int, moving: frozenset[int] | None) -> bool:
        """Whether geometries on pinocchio joints ``joint_a`` and ``joint_b`` (0: the world) can move
        relative to each other when only the joints ``moving`` (pinocchio ids; None: every joint and the
        base) move: some moving joint lies on one's chain to the root and not on the other's."""
        if moving is None:
            return True
        return bool((self._chain[joint_a] ^ self._chain[joint_b]) & moving)

    def varies_matrix(self, moving: frozenset[str] | None) -> NDArray[np.bool_]:
        """:meth:`varies` for every pair of pinocchio joints (njoints x njoints), cached per ``moving``."""
        hit = self._varies.get(moving)
        if hit is None:
            ids = self.joint_ids(moving)
            nj = self.robot.model.njoints
            hit = np.array([[self.varies(a, b, ids) for b in range(nj)] for a in range(nj)], dtype=bool)
            self._varies[moving] = hit
        return hit

    def joint_ids(self, moving: frozenset[str] | None) -> frozenset[int] | None:
        """Pinocchio joint ids of the robot joints named ``moving`` (None stays None)."""
        if moving is None:
            return None
        return frozenset(int(self.robot.model.getJointId(n)) for n in moving)

    def _self_pairs(self, moving: frozenset[str] | None) -> _SelfPairs:
        hit = self._self.get(moving)
        if hit is None:
            varies = self.varies_matrix(moving)
            links = self._links
            kept, margins = [], []
            for pair, m in zip(links.collisionPairs, self._self_margin, strict=True):
                a, b = links.geometryObjects[pair.first], links.geometryObjects[pair.second]
                if varies[a.parentJoint, b.parentJoint]:
                    kept.append(pair)
                    margins.append(m)
            models = []
            for geometry in (links, self._hulls):  # one pair list (same indices) on meshes and on hulls
                gm = geometry.copy()
                gm.removeAllCollisionPairs()
                for pair in kept:
                    gm.addCollisionPair(pair)
                gd = pin.GeometryData(gm)
                for k, m in enumerate(margins):
                    gd.collisionRequests[k].security_margin = m
                models.append((gm, gd))
            (gm, gd), (hull_gm, hull_gd) = models
            manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(
                self.robot.model, hull_gm, hull_gd
            )
            hit = self._self[moving] = _SelfPairs(gm, gd, hull_gm, hull_gd, manager)
        return hit

    def self_collides(self, q: FloatArray, moving: frozenset[str] | None = None) -> bool:
        """True if two robot links are closer than their pair's margin at ``q``; with ``moving`` (joint
        names) only the pairs those joints move relative to each other (see :meth:`query`). Not
        thread-safe: one world per worker."""
        pairs = self._self_pairs(moving)
        if not pin.computeCollisions(self.robot.model, self._self_kin, pairs.hull_manager, q, True):
            return False  # every pair's hulls keep its margin: so do its meshes
        # the pairs whose hulls come closer than their margin, decided on the meshes
        found = pin.CollisionCallBackCollect(
            pairs.hull_model, pairs.hull_data, len(pairs.model.collisionPairs)
        )
        pin.computeCollisions(pairs.hull_manager, found)  # placements and broadphase updated above
        pin.updateGeometryPlacements(self.robot.model, self._self_kin, pairs.model, pairs.data)
        return any(pin.computeCollision(pairs.model, pairs.data, int(k)) for k in found.pair_indexes)

    def self_colliding_pairs(
        self, q: FloatArray, moving: frozenset[str] | None = None
    ) -> list[tuple[str, str]]:
        """Names of the self-colliding link geometry pairs at ``q``."""
        pairs = self._self_pairs(moving)
        gm, gd = pairs.model, pairs.data
        pin.computeCollisions(self.robot.model, self._self_kin, gm, gd, q, False)
        return [
            (gm.geometryObjects[p.first].name, gm.geometryObjects[p.second].name)
            for p, res in zip(gm.collisionPairs, gd.collisionResults, strict=True)
            if res.isCollision()
        ]

    def query(
        self,
        placed: dict[str, tuple[MeshBody, FloatArray]] | None = None,
        carried: dict[str, tuple[str, MeshBody, FloatArray]] | None = None,
        margins: tuple[float, float] | None = None,
        self_collision: bool = True,
        moving: frozenset[str] | None = None,
        co_holders: dict[str, tuple[str, ...]] | None = None,
    ) -> CollisionQuery:
        """A query object for one configuration of the world: ``placed`` objects (static, ``T_world_obj``)
        and ``carried`` ones (``arm``, body, ``T_ee_obj``) attached to that arm's end-effector frame;
        ``co_holders`` names the other arms holding a carried object too (their hands touch it).
        ``self_collision=False`` leaves out the robot's self pairs (thousands): for a robot that only moves
        its base (held joints: self-collision does not change with the base pose).

        ``moving`` (robot joint names; None: all and the base) keeps only the pairs whose relative pose
        those joints change: exact for configurations that differ only in them from one the full query
        finds free (an arm's joint-space search from a checked start, the base parked)."""
        return CollisionQuery(self, placed or {}, carried or {}, margins, self_collision, moving, co_holders)


class CollisionQuery:
    """Collision tests of robot configurations against one world configuration (one per worker)."""

    def __init__(
        self,
        world: CollisionWorld,
        placed: dict[str, tuple[MeshBody, FloatArray]],
        carried: dict[str, tuple[str, MeshBody, FloatArray]],
        margins: tuple[float, float] | None = None,
        self_collision: bool = True,
        moving: frozenset[str] | None = None,
        co_holders: dict[str, tuple[str, ...]] | None = None,
    ):
        """``margins`` (scene, objects) override the config's clearances (e.g. 0 for the replayed contact);
        ``self_collision`` False drops the self pairs, ``moving`` the pairs those joints do not move (see
        :meth:`CollisionWorld.query`)."""
        robot = world.robot
        cfg = world.cfg
        if margins is not None:
            cfg = replace(cfg, scene_margin_m=margins[0], object_margin_m=margins[1])
        if max(cfg.scene_margin_m, cfg.object_margin_m) > world.pad_m:
            raise ValueError(f"margins {margins} exceed the world's broadphase padding {world.pad_m} m")
        self.robot = robot
        self.world = world
        self.self_collision = self_collision
        self.moving = moving
        gm = world._base.copy()
        bodies, tiles = world.bodies, world.tiles
        obj_ids: dict[str, int] = {}
        for name, (body, T) in placed.items():
            obj_ids[name] = gm.addGeometryObject(
                pin.GeometryObject(
                    f"object_{name}", 0, 0, pin.SE3(np.asarray(T, dtype=float)), world.padded(body)
                )
            )
        carried_ids: list[tuple[int, set[int]]] = []
        for name, (arm, body, T_ee_obj) in carried.items():
            fid = robot.frame_id(robot.spec.arms[arm].ee_frame)
            frame = robot.model.frames[fid]
            placement = frame.placement * pin.SE3(np.asarray(T_ee_obj, dtype=float))  # joint <- obj
            obj_ids[name] = gm.addGeometryObject(
                pin.GeometryObject(f"carried_{name}", frame.parentJoint, fid, placement, world.padded(body))
            )
            hands = set().union(*(_hand_joints(robot, a) for a in (arm, *(co_holders or {}).get(name, ()))))
            carried_ids.append((obj_ids[name], hands))
        # the pairs as a (symmetric) margin matrix, NaN where unchecked: bodies x tiles, bodies x placed
        # objects, each carried object x tiles, placed objects and the bodies outside its hand
        n = len(gm.geometryObjects)
        margin = np.full((n, n), np.nan)
        b_sl, t_sl = slice(bodies.start, bodies.stop), slice(tiles.start, tiles.stop)
        margin[b_sl, t_sl] = cfg.scene_margin_m
        placed_ids = [obj_ids[o] for o in placed]
        margin[b_sl, placed_ids] = cfg.object_margin_m
        for gid, hand in carried_ids:
            margin[gid, t_sl] = cfg.scene_margin_m
            margin[gid, placed_ids] = cfg.object_margin_m
            others = [i for i in bodies if world._body_joint[i - bodies.start] not in hand]
            margin[others, gid] = cfg.object_margin_m
        margin = np.where(np.isnan(margin), margin.T, margin)
        joint = np.array([g.parentJoint for g in gm.geometryObjects])
        checked = np.triu(~np.isnan(margin), 1) & world.varies_matrix(moving)[joint[:, None], joint[None, :]]
        gm.setCollisionPairs(checked, True)
        a_idx, b_idx = np.nonzero(checked)  # row-major: the order setCollisionPairs adds them in
        self.geom_model = gm
        self.geom_data = pin.GeometryData(gm)
        self.geom_data.setSecurityMargins(gm, np.where(checked, margin, 0.0), True, False)
        self._object_pairs: dict[str, list[int]] = {
            name: np.flatnonzero((a_idx == gid) | (b_idx == gid)).tolist() for name, gid in obj_ids.items()
        }
        self.data = robot.new_data()
        self._manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(robot.model, gm, self.geom_data)
        self._disabled: frozenset[str] = frozenset()
        self._names = [g.name for g in gm.geometryObjects]

    def _set_disabled(self, names: frozenset[str]) -> None:
        if names == self._disabled:
            return
        for name in self._disabled - names:
            for k in self._object_pairs.get(name, []):
                self.geom_data.activateCollisionPair(k)
        for name in names - self._disabled:
            for k in self._object_pairs.get(name, []):
                self.geom_data.deactivateCollisionPair(k)
        self._disabled = names
        self._manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(
            self.robot.model, self.geom_model, self.geom_data
        )

    def in_collision(self, q: FloatArray, ignore: frozenset[str] = frozenset()) -> bool:
        """True if any checked pair is closer than its margin at ``q``; objects in ``ignore`` are skipped."""
        self._set_disabled(ignore)
        if pin.computeCollisions(self.robot.model, self.data, self._manager, q, True):
            return True
        return self.self_collision and self.world.self_collides(q, self.moving)

    def colliding_pairs(self, q: FloatArray, ignore: frozenset[str] = frozenset()) -> list[tuple[str, str]]:
        """Names of the colliding geometry pairs at ``q`` (narrow phase over every active pair)."""
        self._set_disabled(ignore)
        gm, gd = self.geom_model, self.geom_data
        pin.computeCollisions(self.robot.model, self.data, gm, gd, q, False)
        out = []
        for k, res in enumerate(gd.collisionResults):
            if gd.activeCollisionPairs[k] and res.isCollision():
                p = gm.collisionPairs[k]
                out.append((self._names[p.first], self._names[p.second]))
        return out + (self.world.self_colliding_pairs(q, self.moving) if self.self_collision else [])


@dataclass(frozen=True)
class _SelfPairs:
    """One set of self pairs on the link meshes and, with the same pair indices, on their hulls (screened by
    the broadphase)."""

    model: pin.GeometryModel
    data: pin.GeometryData
    hull_model: pin.GeometryModel
    hull_data: pin.GeometryData
    hull_manager: pin.BroadPhaseManager_DynamicAABBTreeCollisionManager


def self_margins(
    robot: Robot, checker: SelfCollisionChecker, references: list[FloatArray] | None = None
) -> list[float]:
    """Per self-collision pair of ``checker`` (the checker (and a real controller) sees convex hulls of the
    links, which are larger than their meshes): the registry's ``self_collision_margin_m`` (how much larger,
    per robot; 1 cm by default), or 0 for pairs already that close in one of the ``references`` joint
    vectors: by default the neutral, the carried and the navigation posture (links two joints apart along
    an arm, always near each other)."""
    margin = robot.spec.self_collision_margin_m
    gm = checker.geom_model.copy()
    gd = pin.GeometryData(gm)
    for k in range(len(gm.collisionPairs)):
        gd.collisionRequests[k].security_margin = margin
    data = robot.new_data()
    close: set[int] = set()
    if references is None:
        references = [robot.neutral_joints(), robot.carried_joints(), robot.navigation_joints()]
    for joints in references:
        pin.computeCollisions(robot.model, data, gm, gd, robot.q((0.0, 0.0, 0.0), joints), False)
        close |= {k for k, r in enumerate(gd.collisionResults) if r.isCollision()}
    return [0.0 if k in close else margin for k in range(len(gm.collisionPairs))]


def _hand_joints(robot: Robot, arm: str) -> set[int]:
    """Joints of the arm's hand: the wrist link's joint and every joint below it in the kinematic tree."""
    model = robot.model
    wrist = robot.model.frames[robot.frame_id(robot.spec.arms[arm].wrist_link)].parentJoint
    below = {wrist}
    for j in range(wrist + 1, model.njoints):
        if model.parents[j] in below:
            below.add(j)
    return below


def _geometry_model(geoms: list[pin.GeometryObject]) -> pin.GeometryModel:
    gm = pin.GeometryModel()
    for g in geoms:
        gm.addGeometryObject(g)
    return gm
