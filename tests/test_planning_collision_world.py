"""The planner's collision queries against a brute-force reference on the URDF's link geometries.

:class:`~services.planning.collision_world.CollisionWorld` collides per rigid body (one BVH of every mesh
and box on a joint) and checks self pairs in a broadphase of its own. The reference here is what that
replaces: every link geometry against every scene triangle tile, placed and carried object, plus the self
pairs, narrow phase over every pair (no broadphase). Both must answer alike on every configuration.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
import trimesh

from services.planning.collision_world import (
    CollisionConfig,
    CollisionWorld,
    joint_bodies,
    scene_tiles,
)
from services.robots.collision import SelfCollisionChecker
from services.robots.model import BASE_NQ, Robot, load_robot
from services.scenes.mesh_collision import MeshBody, bvh_from_arrays


def _scene() -> trimesh.Trimesh:
    """A table (0.75 m) and a wall around the origin, z up."""
    table = trimesh.creation.box(extents=(0.8, 1.2, 0.75))
    table.apply_translation((0.9, 0.0, 0.375))
    wall = trimesh.creation.box(extents=(0.1, 3.0, 1.5))
    wall.apply_translation((-1.1, 0.0, 0.75))
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.02))
    floor.apply_translation((0.0, 0.0, -0.01))
    scene = trimesh.util.concatenate([table, wall, floor])
    assert isinstance(scene, trimesh.Trimesh)
    return scene


def _body(mesh: trimesh.Trimesh) -> MeshBody:
    return MeshBody(mesh, bvh_from_arrays(mesh.vertices, mesh.faces))


def _reference(
    robot: Robot,
    scene: trimesh.Trimesh,
    placed: dict[str, tuple[MeshBody, np.ndarray]],
    carried: dict[str, tuple[str, MeshBody, np.ndarray]],
    hand_links: dict[str, set[str]],
) -> tuple[pin.GeometryModel, pin.GeometryData, list[float]]:
    """Link geometries x (tiles, objects, carried) plus the self pairs, every pair with its margin."""
    cfg = CollisionConfig()
    checker = SelfCollisionChecker(robot)
    gm = checker.geom_model.copy()
    n = len(gm.geometryObjects)
    margins = [robot.spec.self_collision_margin_m] * len(gm.collisionPairs)
    links = [str(robot.model.frames[g.parentFrame].name) for g in gm.geometryObjects]
    tiles = [
        gm.addGeometryObject(pin.GeometryObject(f"t{k}", 0, 0, pin.SE3.Identity(), bvh_from_arrays(v, f)))
        for k, (v, f) in enumerate(scene_tiles(scene, cfg.floor_clearance_m, cfg.tile_m))
    ]
    pairs = [(i, t, cfg.scene_margin_m) for i in range(n) for t in tiles]
    for name, (body, T) in placed.items():
        o = gm.addGeometryObject(pin.GeometryObject(name, 0, 0, pin.SE3(T), body.bvh))
        pairs += [(i, o, cfg.object_margin_m) for i in range(n)]
    for name, (arm, body, T_ee) in carried.items():
        fid = robot.frame_id(robot.spec.arms[arm].ee_frame)
        frame = robot.model.frames[fid]
        o = gm.addGeometryObject(
            pin.GeometryObject(name, frame.parentJoint, fid, frame.placement * pin.SE3(T_ee), body.bvh)
        )
        pairs += [(o, t, cfg.scene_margin_m) for t in tiles]
        pairs += [(i, o, cfg.object_margin_m) for i in range(n) if links[i] not in hand_links[name]]
    for a, b, m in pairs:
        gm.addCollisionPair(pin.CollisionPair(a, b))
        margins.append(m)
    gd = pin.GeometryData(gm)
    return gm, gd, margins


def _hand_links(robot: Robot, arm: str) -> set[str]:
    wrist = robot.model.frames[robot.frame_id(robot.spec.arms[arm].wrist_link)].parentJoint
    below = {wrist}
    for j in range(wrist + 1, robot.model.njoints):
        if robot.model.parents[j] in below:
            below.add(j)
    return {str(f.name) for f in robot.model.frames if f.parentJoint in below}


def test_joint_bodies_keep_every_triangle_and_every_primitive() -> None:
    robot = load_robot("tiago_dual")
    links = list(robot.collision_model.geometryObjects)
    bodies = joint_bodies(links)
    meshes = [g for g in links if isinstance(g.geometry, coal.BVHModelOBBRSS)]
    boxes = [g for g in links if isinstance(g.geometry, coal.Box)]
    others = [g for g in links if g not in meshes and g not in boxes]
    merged = [b for b in bodies if b.name.startswith("body_")]
    assert len(merged) == len({g.parentJoint for g in [*meshes, *boxes]})
    assert len(bodies) == len(merged) + len(others) < len(links) / 2  # the hands' ~40 parts each
    assert sum(b.geometry.num_tris for b in merged) == sum(g.geometry.num_tris for g in meshes) + 12 * len(
        boxes
    )
    assert {b.parentJoint for b in bodies} == {g.parentJoint for g in links}


@pytest.mark.parametrize("case", ["free", "self_off", "objects", "objects_no_margin"])
def test_queries_answer_like_every_link_pair_checked_one_by_one(case: str) -> None:
    robot = load_robot("tiago_dual")
    scene = _scene()
    world = CollisionWorld(robot, scene)
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.4))
    can = trimesh.creation.cylinder(radius=0.033, height=0.12)
    T_box = np.eye(4)
    T_box[:3, 3] = (0.75, -0.45, 0.95)
    T_ee = np.eye(4)
    T_ee[:3, 3] = (0.0, 0.0, 0.08)
    placed = {"bin": (_body(box), T_box)} if case.startswith("objects") else {}
    carried = {"can": ("right", _body(can), T_ee)} if case.startswith("objects") else {}
    self_pairs = case != "self_off"
    margins = (0.0, 0.0) if case == "objects_no_margin" else None
    query = world.query(placed, carried, margins, self_collision=self_pairs)
    gm, gd, pair_margins = _reference(robot, scene, placed, carried, {"can": _hand_links(robot, "right")})
    n_self = len(SelfCollisionChecker(robot).geom_model.collisionPairs)
    for k, m in enumerate(pair_margins):
        if k < n_self:  # self pairs: the planner's per-pair margins are 0 for always-close neighbours
            m = world._self_pairs(None).data.collisionRequests[k].security_margin
            if not self_pairs:
                gd.deactivateCollisionPair(k)
        elif margins is not None:
            m = 0.0
        gd.collisionRequests[k].security_margin = m
    data = robot.new_data()
    rng = np.random.default_rng(7)
    hits = []
    for i in range(100):
        joints = robot.navigation_joints()
        if i % 2:
            joints = robot.random_joints(rng)
        q = robot.q((rng.uniform(-0.3, 0.5), rng.uniform(-0.8, 0.8), rng.uniform(-np.pi, np.pi)), joints)
        ref = bool(pin.computeCollisions(robot.model, data, gm, gd, q, False))
        assert query.in_collision(q) == ref, (i, query.colliding_pairs(q))
        assert bool(query.colliding_pairs(q)) == ref
        if carried:  # the carried can is skipped with the bin: its pairs with the scene stay
            assert query.in_collision(q, ignore=frozenset({"bin"})) == any(
                gd.activeCollisionPairs[k]
                and gd.collisionResults[k].isCollision()
                and "bin" not in (gm.geometryObjects[p.first].name, gm.geometryObjects[p.second].name)
                for k, p in enumerate(gm.collisionPairs)
            )
        hits.append(ref)
    assert 0.15 < np.mean(hits) < 0.85  # the configurations exercise both answers


@pytest.mark.parametrize("moving", [("arm_right",), ("arm_left", "torso")])
def test_a_moving_joints_query_answers_like_the_full_one_around_a_free_posture(
    moving: tuple[str, ...],
) -> None:
    robot = load_robot("tiago_dual")
    world = CollisionWorld(robot, _scene())
    can = trimesh.creation.cylinder(radius=0.033, height=0.12)
    T_ee = np.eye(4)
    T_ee[:3, 3] = (0.0, 0.0, 0.08)
    carried = {"can": ("right", _body(can), T_ee)}
    names = [
        j
        for m in moving
        for j in (robot.spec.torso if m == "torso" else robot.spec.arms[m.split("_")[1]].joints)
    ]
    full = world.query({}, carried)
    part = world.query({}, carried, moving=frozenset(names))
    n_full = len(full.geom_model.collisionPairs) + len(world._self_pairs(None).model.collisionPairs)
    n_part = len(part.geom_model.collisionPairs) + len(
        world._self_pairs(frozenset(names)).model.collisionPairs
    )
    assert n_part < n_full
    ref = robot.q((0.0, 0.0, 0.0), robot.navigation_joints())
    assert not full.in_collision(ref)
    idx = robot.joint_indices(names)
    rng = np.random.default_rng(3)
    hits = []
    for _ in range(150):
        q = ref.copy()
        q[BASE_NQ + np.asarray(idx)] = robot.random_joints(rng)[idx]
        hit = full.in_collision(q)
        assert part.in_collision(q) == hit
        hits.append(hit)
    assert 0.1 < np.mean(hits) < 0.9


def test_self_pairs_screened_on_hulls_answer_like_the_meshes() -> None:
    robot = load_robot("tiago_dual")
    world = CollisionWorld(robot, _scene())
    pairs = world._self_pairs(None)
    gm, gd = pairs.model, pairs.data  # the meshes, the planner's per-pair margins
    hull_gm, hull_gd = pairs.hull_model, pairs.hull_data
    assert len(hull_gm.collisionPairs) == len(gm.collisionPairs)
    n_convex = sum(isinstance(g.geometry, coal.Convex) for g in hull_gm.geometryObjects)
    n_meshes = sum(isinstance(g.geometry, coal.BVHModelBase) for g in gm.geometryObjects)
    assert n_convex == n_meshes > 0
    data = robot.new_data()
    rng = np.random.default_rng(11)
    mesh_hits, hull_only = [], 0
    for _ in range(200):
        q = robot.q((0.0, 0.0, 0.0), robot.random_joints(rng))
        mesh = bool(pin.computeCollisions(robot.model, data, gm, gd, q, False))
        hull = bool(pin.computeCollisions(robot.model, data, hull_gm, hull_gd, q, False))
        assert hull or not mesh  # a hull contains its mesh
        hull_only += int(hull and not mesh)
        assert world.self_collides(q) == mesh
        assert bool(world.self_colliding_pairs(q)) == mesh
        mesh_hits.append(mesh)
    assert hull_only >= 5  # the meshes decided where the hulls alone would have refused
    assert 0.1 < np.mean(mesh_hits) < 0.9
