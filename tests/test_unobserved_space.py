"""Unobserved space is not free space: the frontier of what no camera saw joins the collider.

The shelf world: a 4 x 4 x 2.4 m room, the expansion tests' table (top at 0.75 m) with their box on it, and
a shelf board 13 cm above the box (the source hand comes down through that height onto the box). The
board returns no depth (black, or glass: nothing of it is in the recording), so the reconstructed mesh has
no board at all. Recorded by cameras around the room at two heights (exact depth by ray casting), fused
into a TSDF as the background stage fuses, meshed, and closed by the frontier
(:mod:`services.reconstruction.unobserved`).

Measured against the TRUE scene (with the board): planning on the mesh alone passes the hand through the
board (the old behaviour: that case must fail), planning with the frontier either keeps clear of it or
rejects the configuration; configure counts placements whose approach enters unobserved space.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from trimesh.ray.ray_pyembree import RayMeshIntersector

from services.planning.checker import TrajectoryChecker
from services.planning.configure import approach_points, configure_world, source_approaches
from services.planning.planner import PlannerConfig, TrajectoryPlanner, build_planning_world, swept_radius
from services.planning.source_task import SourceTask
from services.planning.trajectory import PlanFailure
from services.reconstruction.tsdf import TSDFVolume, extract_mesh, intrinsics_matrix
from services.reconstruction.unobserved import (
    Hull,
    ObservedSpace,
    UnobservedConfig,
    carve_rays,
)
from services.robots.model import Robot, load_robot
from services.scenes.mesh_collision import MeshBody, spheres_collide
from tests.test_expansion_planner import PLACEMENT, START, TABLE_TOP_Z, make_source

F = NDArray[np.float64]
W, H = 120, 80
K = intrinsics_matrix(80.0, 80.0, (W - 1) / 2.0, (H - 1) / 2.0)
ROOM_LO, ROOM_HI = np.array([-1.8, -2.0, 0.0]), np.array([2.2, 2.0, 2.4])
BOARD_Z = (0.98, 1.01)  # the box top is at 0.85 m; the source hand starts 24 cm above it


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    lo_a, hi_a = np.asarray(lo), np.asarray(hi)
    return trimesh.creation.box(
        extents=hi_a - lo_a, transform=trimesh.transformations.translation_matrix((lo_a + hi_a) / 2)
    )


def room() -> trimesh.Trimesh:
    (x0, y0, _), (x1, y1, z1) = ROOM_LO, ROOM_HI
    t = 0.05
    parts = [
        _box((x0 - t, y0 - t, -t), (x1 + t, y1 + t, 0.0)),  # floor
        _box((x0 - t, y0 - t, z1), (x1 + t, y1 + t, z1 + t)),  # ceiling
        _box((x0 - t, y0, 0.0), (x0, y1, z1)),
        _box((x1, y0, 0.0), (x1 + t, y1, z1)),
        _box((x0, y0 - t, 0.0), (x1, y0, z1)),
        _box((x0, y1, 0.0), (x1, y1 + t, z1)),
        _box((0.65, -0.7, TABLE_TOP_Z - 0.04), (1.45, 0.5, TABLE_TOP_Z)),  # the expansion tests' table
    ]
    out = trimesh.util.concatenate(parts)
    assert isinstance(out, trimesh.Trimesh)
    return out


def board() -> trimesh.Trimesh:
    return _box((0.75, -0.6, BOARD_Z[0]), (1.35, 0.4, BOARD_Z[1]))


def look(eye: F, yaw: float, pitch: float) -> F:
    """OpenCV ``T_world_cam`` at ``eye`` looking along ``yaw`` (about z) tilted up by ``pitch``."""
    z = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def cameras() -> list[F]:
    poses = []
    for x in (-1.3, -0.5, 0.3):
        for y in (-1.5, -0.7, 0.1, 0.9, 1.6):
            for yaw in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
                poses.append(look(np.array([x, y, 0.45]), yaw, np.radians(5.0)))
                poses.append(look(np.array([x, y, 1.45]), yaw, np.radians(-30.0)))
                poses.append(look(np.array([x, y, 1.45]), yaw, np.radians(25.0)))
    for x in (1.8,):
        for y in (-1.5, -0.1, 1.3):
            for yaw in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
                poses.append(look(np.array([x, y, 1.45]), yaw, np.radians(-30.0)))
    return poses


def depth_image(scene: RayMeshIntersector, T_world_cam: F, dark: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Exact z-depth of ``scene`` (0 where a ray hits a face flagged ``dark``: no reading there)."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    d_world = rays @ T_world_cam[:3, :3].T
    o = np.broadcast_to(T_world_cam[:3, 3], d_world.shape)
    loc, ray, tri = scene.intersects_location(o, d_world, multiple_hits=False)
    depth = np.zeros(len(rays))
    z = (loc - T_world_cam[:3, 3]) @ T_world_cam[:3, 2]
    depth[ray] = np.where(dark[tri], 0.0, z)
    return depth.reshape(H, W).astype(np.float32)


@dataclass
class ShelfWorld:
    truth: trimesh.Trimesh  # the room, the table and the board
    mesh: trimesh.Trimesh  # reconstructed: no board in it
    frontier: trimesh.Trimesh


@pytest.fixture(scope="module")
def shelf() -> ShelfWorld:
    scene, shelf_board = room(), board()
    truth = trimesh.util.concatenate([scene, shelf_board])
    assert isinstance(truth, trimesh.Trimesh)
    dark = np.zeros(len(truth.faces), dtype=bool)
    dark[len(scene.faces) :] = True
    caster = RayMeshIntersector(truth)
    volume = TSDFVolume(ROOM_LO - 0.1, ROOM_HI + 0.1, voxel_m=0.02, max_depth_m=6.0)
    rgb = np.full((H, W, 3), 128, dtype=np.uint8)
    for T in cameras():
        volume.integrate(depth_image(caster, T, dark), rgb, K, T)
    space = ObservedSpace.from_volume(volume)
    return ShelfWorld(truth, extract_mesh(volume), space.frontier(UnobservedConfig()))


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("tiago_dual")


@pytest.fixture(scope="module")
def source(robot: Robot) -> SourceTask:
    return make_source(robot)


def test_the_board_is_missing_from_the_mesh_and_closed_by_the_frontier(shelf: ShelfWorld) -> None:
    b = MeshBody.from_trimesh(board())
    inside = np.array([[1.05, -0.1, 0.995], [0.85, 0.3, 0.995], [1.3, -0.5, 0.995]])
    # no surface of the reconstruction near the board (it returned no depth) ...
    assert not spheres_collide(MeshBody.from_trimesh(shelf.mesh), np.eye(4), inside, 0.05)
    # ... but the frontier wraps it, and leaves the seen space around it free: the table top under the
    # board and the room above it, the box's place on the table
    assert spheres_collide(MeshBody.from_trimesh(shelf.frontier), np.eye(4), inside, 0.05)
    free = np.array([[1.05, -0.1, 1.25], [0.0, 0.0, 1.0], [-1.0, 1.0, 0.5], [0.3, -1.2, 1.2]])
    for p in free:
        assert not spheres_collide(MeshBody.from_trimesh(shelf.frontier), np.eye(4), p[None], 0.1), p
    # the frontier stays near the board: its area is that of a slab around it, not of the room
    near = np.all(
        (shelf.frontier.triangles_center > [0.6, -0.75, 0.85])
        & (shelf.frontier.triangles_center < [1.5, 0.55, 1.15]),
        axis=1,
    )
    assert shelf.frontier.area_faces[near].sum() > 1.0
    assert shelf.frontier.area_faces[~near].sum() < 0.5 * shelf.frontier.area_faces[near].sum()
    del b


def test_a_grasp_under_the_unseen_board_is_planned_clear_of_it_or_rejected(
    shelf: ShelfWorld, robot: Robot, source: SourceTask
) -> None:
    objects = {n: o.mesh for n, o in source.objects.items()}
    truth = TrajectoryChecker(robot, shelf.truth.vertices, shelf.truth.faces, objects)

    def plan(frontier: trimesh.Trimesh | None) -> object:
        world = build_planning_world("shelf", shelf.mesh, robot, PlannerConfig(), None, frontier)
        return TrajectoryPlanner(robot, world, source, PlannerConfig()).plan({0: PLACEMENT}, START, 0)

    try:
        # the old behaviour: the mesh alone has no board, so the replayed descent passes through it
        old = plan(None)
        assert not isinstance(old, PlanFailure), old
        old_check = truth.check(old, source)
        assert old_check.counts.get("robot_scene", 0) > 0, old_check.violations[:3]
        # with the frontier: clear of the true board, or not planned at all
        new = plan(shelf.frontier)
        if not isinstance(new, PlanFailure):
            new_check = truth.check(new, source)
            assert new_check.counts.get("robot_scene", 0) == 0, new_check.violations[:3]
    finally:
        truth.close()


def test_configure_skips_placements_whose_approach_enters_unobserved_space(
    shelf: ShelfWorld, robot: Robot, source: SourceTask
) -> None:
    approach = source_approaches(source, robot)
    assert len(approach[0]) > 0
    board_body = MeshBody.from_trimesh(board())

    def run(frontier: trimesh.Trimesh | None) -> tuple[dict[str, int], list[bool]]:
        world = build_planning_world("shelf", shelf.mesh, robot, PlannerConfig(), None, frontier)
        confs = configure_world(
            source,
            shelf.mesh,
            world.grid,
            swept_radius(robot, robot.new_data(), robot.navigation_joints()),
            24,
            np.random.default_rng(0),
            frontier=frontier,
            approach=approach,
        )
        through = [
            spheres_collide(
                board_body,
                np.eye(4),
                approach[0] @ c["placement"][0][:3, :3].T + c["placement"][0][:3, 3],
                0.05,
            )
            for c in confs.configurations
        ]
        return confs.failures, through

    old_failures, old_through = run(None)
    assert any(old_through)  # old: some placed box's approach passes through the real board
    new_failures, new_through = run(shelf.frontier)
    assert new_failures["unobserved_approach"] > 0
    assert not any(new_through)
    assert old_failures["unobserved_approach"] == 0


def test_approach_points_follow_the_hand_in_the_object_frame(robot: Robot, source: SourceTask) -> None:
    c = source.contacts[0]
    p = approach_points(robot, c)
    # the source hand comes down onto the box from above: its points lie above the box's top, within reach
    assert p[:, 2].min() > 0.04 and p[:, 2].max() < 0.6
    assert np.linalg.norm(p[:, :2], axis=1).min() < 0.05
    # the whole demo half a metre to the side: the same hand path relative to the object, the same points
    moved = c.T_world_obj.copy()
    moved[:, 0, 3] += 0.5
    shifted = dataclasses.replace(c, T_world_obj=moved, base=c.base + [0.5, 0.0, 0.0])
    np.testing.assert_allclose(approach_points(robot, shifted), p, atol=1e-9)
    # and the object alone moved: the hand no longer comes down onto it
    assert np.abs(approach_points(robot, dataclasses.replace(c, T_world_obj=moved)) - p).max() > 0.4


def test_hull_carving_and_ray_carving_mark_only_what_they_should() -> None:
    volume = TSDFVolume(np.zeros(3), np.ones(3), voxel_m=0.05)
    space = ObservedSpace.from_volume(volume)  # nothing observed
    assert space.unknown.all()
    cube = Hull.of_points(np.array(np.meshgrid([-0.1, 0.1], [-0.1, 0.1], [-0.1, 0.1])).reshape(3, -1).T)
    assert cube is not None
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.5, 0.5)
    n = space.carve_hull(cube, T, 0.0)
    centres = space.origin + np.argwhere(space.carved) * space.voxel_m
    assert n == len(centres) > 0
    assert np.all(np.abs(centres - 0.5) <= 0.1 + 1e-9)
    # a camera at x = -0.5 looking along +x with a reading at 1.3 m (x = 0.8): free up to x = 0.8 - margin
    Kc = intrinsics_matrix(20.0, 20.0, 9.5, 9.5)
    T_cam = np.eye(4)
    T_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_cam[:3, 3] = (-0.5, 0.5, 0.5)
    depth = np.zeros((20, 20), dtype=np.float32)
    depth[9:11, 9:11] = 1.3
    carved_before = space.carved.copy()
    assert carve_rays(space, [(depth, Kc, T_cam)], 0.08, 0.0) > 0
    new = np.argwhere(space.carved & ~carved_before)
    x = space.origin[0] + new[:, 0] * space.voxel_m
    assert x.max() < 0.8 - 0.08 + 1e-9 and x.min() >= 0.0
    assert np.all(np.abs(space.origin[1:] + new[:, 1:] * space.voxel_m - 0.5) < 0.1)


def test_planning_meshes_split_the_frontier_from_the_surfaces(tmp_path: Path) -> None:
    from services.reconstruction.completion import (
        COMPLETED_STRUCTURE,
        OBSERVED,
        UNOBSERVED,
        planning_meshes,
    )

    floor = trimesh.creation.box(extents=(2.0, 2.0, 0.02))  # completed floor, up-facing top at z = 0.01
    wall = _box((1.0, -1.0, 0.0), (1.1, 1.0, 1.5))
    shell = _box((0.0, 0.0, 0.5), (0.3, 0.3, 0.8))
    mesh = trimesh.util.concatenate([floor, wall, shell])
    assert isinstance(mesh, trimesh.Trimesh)
    prov = np.concatenate(
        [
            np.full(len(floor.vertices), COMPLETED_STRUCTURE),
            np.full(len(wall.vertices), OBSERVED),
            np.full(len(shell.vertices), UNOBSERVED),
        ]
    ).astype(np.uint8)
    mesh.vertex_attributes["provenance"] = prov
    mesh.export(tmp_path / "scene_mesh.ply")
    loaded = trimesh.load(tmp_path / "scene_mesh.ply", force="mesh", process=False)
    m = planning_meshes(loaded)
    assert len(m.frontier.faces) == len(shell.faces) and np.allclose(m.frontier.bounds, shell.bounds)
    assert len(m.surfaces.faces) == len(floor.faces) + len(wall.faces)
    # without the completed floor the frontier stays (it is not floor), without the frontier the floor stays
    no_floor = planning_meshes(loaded, completed_floor=False)
    assert len(no_floor.frontier.faces) == len(shell.faces)
    assert len(no_floor.surfaces.faces) < len(m.surfaces.faces)
    free = planning_meshes(loaded, unobserved_obstacles=False)
    assert len(free.frontier.faces) == 0 and len(free.surfaces.faces) == len(m.surfaces.faces)
