"""Robot self-collision on the reduced model (coal geometry, pinocchio broadphase).

Pairs of collision geometries are all checked except: geometries on the same
joint body (rigidly attached after reduction), geometries on adjacent joint
bodies (parent/child), pairs listed in the registry's
``self_collision_skip_pairs``, and pairs already touching in the neutral
posture (structural contacts, like MoveIt's "always in collision").
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from services.robots.model import FloatArray, Robot


def _link_of(robot: Robot, gobj: pin.GeometryObject) -> str:
    return str(robot.model.frames[gobj.parentFrame].name)


class SelfCollisionChecker:
    """Self-collision queries for one robot; holds its own pinocchio and geometry data (one per worker)."""

    def __init__(self, robot: Robot, reference_postures: list[FloatArray] | None = None):
        self.robot = robot
        self.model = robot.model
        self.geom_model = robot.collision_model.copy()
        self.data = robot.new_data()
        gm = self.geom_model
        gm.removeAllCollisionPairs()
        parents = self.model.parents
        skip = {frozenset(p) for p in robot.spec.self_collision_skip_pairs}
        objs = gm.geometryObjects
        for i in range(len(objs)):
            for k in range(i + 1, len(objs)):
                ji, jk = objs[i].parentJoint, objs[k].parentJoint
                if ji == jk or parents[ji] == jk or parents[jk] == ji:
                    continue
                if frozenset((_link_of(robot, objs[i]), _link_of(robot, objs[k]))) in skip:
                    continue
                gm.addCollisionPair(pin.CollisionPair(i, k))
        self.geom_data = pin.GeometryData(gm)
        refs = reference_postures or [robot.q((0.0, 0.0, 0.0), robot.neutral_joints())]
        touching = set()
        for q in refs:
            pin.computeCollisions(self.model, self.data, gm, self.geom_data, q, False)
            for idx, res in enumerate(self.geom_data.collisionResults):
                if res.isCollision():
                    touching.add(idx)
        pairs = [gm.collisionPairs[i] for i in range(len(gm.collisionPairs)) if i not in touching]
        gm.removeAllCollisionPairs()
        for p in pairs:
            gm.addCollisionPair(p)
        self.geom_data = pin.GeometryData(gm)
        self.n_pairs = len(pairs)
        self._broadphase = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(
            self.model, self.geom_model, self.geom_data
        )

    def in_collision(self, q: FloatArray) -> bool:
        """True if any checked pair of robot links collides at pinocchio configuration ``q``."""
        return bool(pin.computeCollisions(self.model, self.data, self._broadphase, q, True))

    def colliding_pairs(self, q: FloatArray) -> list[tuple[str, str]]:
        """All colliding link pairs at ``q`` (narrow phase over every pair; for diagnostics)."""
        gm, gd = self.geom_model, self.geom_data
        pin.computeCollisions(self.model, self.data, gm, gd, q, False)
        out = []
        for idx, res in enumerate(gd.collisionResults):
            if res.isCollision():
                p = gm.collisionPairs[idx]
                out.append(
                    (
                        _link_of(self.robot, gm.geometryObjects[p.first]),
                        _link_of(self.robot, gm.geometryObjects[p.second]),
                    )
                )
        return out


def sample_collision_free(
    robot: Robot, checker: SelfCollisionChecker, rng: np.random.Generator, max_tries: int = 200
) -> FloatArray:
    """A random joint vector within limits whose configuration (base at origin) is self-collision-free."""
    for _ in range(max_tries):
        joints = robot.random_joints(rng)
        if not checker.in_collision(robot.q((0.0, 0.0, 0.0), joints)):
            return joints
    raise RuntimeError(f"no self-collision-free sample of {robot.id} in {max_tries} tries")
