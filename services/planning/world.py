"""One target world as the planner queries it (:class:`PlanningWorld`) and the robot's planar extents.

Frames: the world frame of the target world (z up, metres); planar base poses ``(x, y, yaw)``. The
occupancy grid is the scene mesh's floor plan (:mod:`services.planning.occupancy`), the collider the scene
plus the frontier of space no camera saw (:mod:`services.planning.collision_world`), the ray caster the
observed and completed surfaces only (what the rendered views show).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from services.planning.body_path import body_discs
from services.planning.collision_world import CollisionWorld, driving_frontier, scene_collider
from services.planning.config import PlannerConfig
from services.planning.occupancy import OccupancyGrid2D, occupancy_from_mesh, with_known_floor
from services.planning.visibility import OcclusionRaycaster
from services.robots.model import FloatArray, Robot

DRIVEN_FLOOR_MARGIN_M = 0.12  # the floor a little beyond the demo robot's footprint was driven over too
SWEEP_MARGIN_M = 0.005  # the driving robot's clearance from everything (penetration guard; see sweep queries)


@dataclass
class PlanningWorld:
    """Everything about one target world the planner queries: mesh, occupancy grid, colliders, rays."""

    world_id: str
    mesh: trimesh.Trimesh
    grid: OccupancyGrid2D
    collision: CollisionWorld
    raycaster: OcclusionRaycaster


def planning_grid(
    mesh: trimesh.Trimesh,
    robot: Robot,
    cfg: PlannerConfig = PlannerConfig(),
    driven_base: FloatArray | None = None,
) -> OccupancyGrid2D:
    """The occupancy grid of a world's scene mesh (world frame, z up). ``driven_base`` (N, 3): base poses
    the demo's robot drove through (source world): the floor within the footprint radius plus
    ``DRIVEN_FLOOR_MARGIN_M`` of each is known to be floor, though no camera saw it (the robot hid it)."""
    grid = occupancy_from_mesh(mesh.vertices, mesh.faces, resolution_m=cfg.grid_resolution_m)
    if driven_base is not None and len(driven_base):
        radius = base_radius(robot) + DRIVEN_FLOOR_MARGIN_M
        grid = with_known_floor(grid, np.asarray(driven_base)[:, :2], radius)
    return grid


def build_planning_world(
    world_id: str,
    mesh: trimesh.Trimesh,
    robot: Robot,
    cfg: PlannerConfig = PlannerConfig(),
    driven_base: FloatArray | None = None,
    frontier: trimesh.Trimesh | None = None,
) -> PlanningWorld:
    """Occupancy grid (:func:`planning_grid`), collision tiles and ray caster of a world's scene mesh.

    ``frontier``: the closure of the space no camera saw (a reconstruction's,
    :mod:`services.reconstruction.unobserved`). It joins ``mesh`` in the collider (the world's ``mesh`` and
    its collision tiles: unknown space is not free, whatever touches it is checked in 3-D) and, as far as
    it blocks driving, in the occupancy grid (:func:`driving_frontier`); not in the ray caster (visibility
    is what the rendered views show, and they show the observed and completed surfaces)."""
    collider = scene_collider(mesh, frontier)
    driving = None if frontier is None else driving_frontier(frontier, robot)
    grid = planning_grid(scene_collider(mesh, driving), robot, cfg, driven_base)
    return PlanningWorld(
        world_id, collider, grid, CollisionWorld(robot, collider, cfg.collision), OcclusionRaycaster(mesh)
    )


def sweep_clear_slack(grid: OccupancyGrid2D) -> float:
    """Slack (m) by which a floor disc's grid clearance must exceed its radius for the disc to miss the grid's
    obstacle band by the sweep's margin: that margin plus a cell's diagonal (the grid measures between cell
    centres; the disc's centre and an obstacle's point lie anywhere in their cells)."""
    return SWEEP_MARGIN_M + math.sqrt(2.0) * grid.resolution_m


def base_radius(robot: Robot) -> float:
    return float(np.max(np.linalg.norm(np.asarray(robot.spec.base.footprint), axis=1)))


def swept_radius(robot: Robot, data: Any, joints: FloatArray, margin_m: float = 0.05) -> float:
    """Radius (m) of the disc about the base z axis that the whole robot stays in while it turns in place
    with ``joints`` held: the farthest bounding sphere of its collision geometries (frames without
    geometry, like virtual sensor frames, do not count; :func:`body_path.body_discs`) plus ``margin_m``
    (the occupancy grid measures clearance between cell centres), at least the footprint's radius."""
    r = body_discs(robot, data, joints, base_radius(robot), margin_m=0.0).turning_radius_m
    return max(base_radius(robot), r + margin_m)
