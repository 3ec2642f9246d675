"""Robot-vs-world collision queries for the planner: pinocchio geometry + coal, one broadphase.

Frames: the scene mesh and placed objects are in the world frame (z up, metres); robot configurations
are pinocchio ``q`` (planar root ``[x, y, cos, sin]``, see :mod:`services.robots.model`).

The scene collider is the world's mesh with the floor removed (triangles entirely below
``floor_clearance_m``: the wheels stand on it; the base footprint is checked on the 2-D occupancy grid),
cut into ``tile_m`` xy tiles so that the broadphase only runs the narrow phase of a link against the
scene tiles around it (one BVH spanning the room would put every link inside its bounding box).

Checked pairs: the robot's self-collision pairs (:class:`~services.robots.collision.SelfCollisionChecker`
filtering: no adjacent links, none touching in the neutral posture), every robot link against every scene
tile and every placed object, and carried objects (attached to an end-effector frame) against the scene,
the placed objects and the robot's links other than the carrying hand's. Objects can be switched off per
query (the target object while the hand is in contact with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import trimesh
from numpy.typing import NDArray

from services.robots.collision import SelfCollisionChecker
from services.robots.model import FloatArray, Robot
from services.scenes.mesh_collision import MeshBody, bvh_from_arrays

IntArray = NDArray[np.int64]

SELF_MARGIN_M = 0.01


@dataclass(frozen=True)
class CollisionConfig:
    scene_margin_m: float = 0.02  # clearance kept from the scene (robot and carried objects)
    object_margin_m: float = 0.01  # clearance kept from placed objects
    floor_clearance_m: float = 0.03
    tile_m: float = 0.75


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
        self._self_pairs = [(p.first, p.second) for p in checker.geom_model.collisionPairs]
        self._self_margins = _self_margins(robot, checker)
        self._base = checker.geom_model.copy()
        self._base.removeAllCollisionPairs()
        self.n_robot_geoms = len(self._base.geometryObjects)
        self._tiles = []
        for k, (v, f) in enumerate(scene_tiles(scene_mesh, cfg.floor_clearance_m, cfg.tile_m)):
            gid = self._base.addGeometryObject(
                pin.GeometryObject(f"scene_tile_{k}", 0, 0, pin.SE3.Identity(), bvh_from_arrays(v, f))
            )
            self._tiles.append(gid)
        self._link_of = [
            str(robot.model.frames[g.parentFrame].name)
            for g in self._base.geometryObjects[: self.n_robot_geoms]
        ]

    def query(
        self,
        placed: dict[str, tuple[MeshBody, FloatArray]] | None = None,
        carried: dict[str, tuple[str, MeshBody, FloatArray]] | None = None,
        margins: tuple[float, float] | None = None,
        self_collision: bool = True,
    ) -> CollisionQuery:
        """A query object for one configuration of the world: ``placed`` objects (static, ``T_world_obj``)
        and ``carried`` ones (``arm``, body, ``T_ee_obj``) attached to that arm's end-effector frame.
        ``self_collision=False`` leaves out the robot's self pairs (thousands): for a robot that only moves
        its base (held joints: self-collision does not change with the base pose)."""
        return CollisionQuery(self, placed or {}, carried or {}, margins, self_collision)


class CollisionQuery:
    """Collision tests of robot configurations against one world configuration (one per worker)."""

    def __init__(
        self,
        world: CollisionWorld,
        placed: dict[str, tuple[MeshBody, FloatArray]],
        carried: dict[str, tuple[str, MeshBody, FloatArray]],
        margins: tuple[float, float] | None = None,
        self_collision: bool = True,
    ):
        """``margins`` (scene, objects) override the config's clearances (e.g. 0 for the replayed contact);
        ``self_collision`` False drops the self pairs (see :meth:`CollisionWorld.query`)."""
        robot = world.robot
        cfg = world.cfg
        if margins is not None:
            cfg = CollisionConfig(margins[0], margins[1], cfg.floor_clearance_m, cfg.tile_m)
        self.robot = robot
        gm = world._base.copy()
        n_rob = world.n_robot_geoms
        self._object_pairs: dict[str, list[int]] = {}
        # self pairs keep SELF_MARGIN_M: the checker (and a real controller) sees convex hulls of the links
        self_pairs = zip(world._self_pairs, world._self_margins, strict=True) if self_collision else []
        pairs: list[tuple[int, int, float]] = [(a, b, m) for (a, b), m in self_pairs]
        pairs += [(i, t, cfg.scene_margin_m) for i in range(n_rob) for t in world._tiles]
        obj_ids: dict[str, int] = {}
        for name, (body, T) in placed.items():
            obj_ids[name] = gm.addGeometryObject(
                pin.GeometryObject(f"object_{name}", 0, 0, pin.SE3(np.asarray(T, dtype=float)), body.bvh)
            )
            for i in range(n_rob):
                pairs.append((i, obj_ids[name], cfg.object_margin_m))
        hand_links: dict[str, set[str]] = {}
        for name, (arm, body, T_ee_obj) in carried.items():
            fid = robot.frame_id(robot.spec.arms[arm].ee_frame)
            frame = robot.model.frames[fid]
            placement = frame.placement * pin.SE3(np.asarray(T_ee_obj, dtype=float))  # joint <- obj
            gid = gm.addGeometryObject(
                pin.GeometryObject(f"carried_{name}", frame.parentJoint, fid, placement, body.bvh)
            )
            obj_ids[name] = gid
            hand_links[name] = _hand_links(robot, arm)
            pairs += [(gid, t, cfg.scene_margin_m) for t in world._tiles]
            pairs += [(gid, obj_ids[o], cfg.object_margin_m) for o in placed]
            pairs += [
                (i, gid, cfg.object_margin_m)
                for i in range(n_rob)
                if world._link_of[i] not in hand_links[name]
            ]
        for a, b, _ in pairs:
            gm.addCollisionPair(pin.CollisionPair(a, b))
        self.geom_model = gm
        self.geom_data = pin.GeometryData(gm)
        for k, (a, b, margin) in enumerate(pairs):
            self.geom_data.collisionRequests[k].security_margin = margin
            for name, gid in obj_ids.items():
                if gid in (a, b):
                    self._object_pairs.setdefault(name, []).append(k)
        self.data = robot.new_data()
        self._manager = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(robot.model, gm, self.geom_data)
        self._disabled: frozenset[str] = frozenset()
        self._names = [g.name for g in gm.geometryObjects]
        self._pairs = pairs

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
        return bool(pin.computeCollisions(self.robot.model, self.data, self._manager, q, True))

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
        return out


def _self_margins(robot: Robot, checker: SelfCollisionChecker) -> list[float]:
    """Per self-collision pair: ``SELF_MARGIN_M``, or 0 for pairs already that close in the neutral, the
    carried or the navigation posture (links two joints apart along an arm, always near each other)."""
    gm = checker.geom_model.copy()
    gd = pin.GeometryData(gm)
    for k in range(len(gm.collisionPairs)):
        gd.collisionRequests[k].security_margin = SELF_MARGIN_M
    data = robot.new_data()
    close: set[int] = set()
    for joints in (robot.neutral_joints(), robot.carried_joints(), robot.navigation_joints()):
        pin.computeCollisions(robot.model, data, gm, gd, robot.q((0.0, 0.0, 0.0), joints), False)
        close |= {k for k, r in enumerate(gd.collisionResults) if r.isCollision()}
    return [0.0 if k in close else SELF_MARGIN_M for k in range(len(gm.collisionPairs))]


def _hand_links(robot: Robot, arm: str) -> set[str]:
    """Links of the arm's hand: the wrist link and every link below it in the kinematic tree."""
    model = robot.model
    wrist = robot.model.frames[robot.frame_id(robot.spec.arms[arm].wrist_link)].parentJoint
    below = {wrist}
    for j in range(wrist + 1, model.njoints):
        if model.parents[j] in below:
            below.add(j)
    return {str(f.name) for f in model.frames if f.parentJoint in below}
