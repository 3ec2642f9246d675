"""Spatial configuration of a world: where each contact segment's object is, and where the robot starts.

Frames: the world frame of the target world (z up, metres). For every contact segment ``k`` of the source
task the configuration gives the new pose of its target object at the segment's reference frame
(``T_world_obj`` in the object's canonical frame; :mod:`services.planning.source_task`): the object's
footprint on a support surface chosen by the region proposer (its source support height tells the kind of
surface: floor, table-height...), yaw sampled (irrelevant for symmetric objects), the source tilt kept,
collision-free against the scene and the other objects. The robot starts at a free base pose on the
occupancy grid, 1-4 m from the first contact's object, with a random heading.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy import ndimage

from services.planning.base_candidates import object_relative_base
from services.planning.occupancy import OccupancyGrid2D, with_obstacles
from services.planning.source_task import SourceContact, SourceTask
from services.planning.transforms import rot_z, yaw_of
from services.scenes.mesh_collision import MeshBody
from services.scenes.placement import PlacementConfig, sample_configurations
from services.scenes.regions import (
    GeometricProposer,
    ObjectFootprint,
    PlacementRequest,
    Region,
    RegionProposer,
    footprint_of,
)
from services.scenes.support import SupportSurface, detect_support_surfaces

FloatArray = np.ndarray
BoolArray = np.ndarray

FLOOR_HEIGHT_M = 0.12  # a source support lower than this is the floor
REACH_SLACK_M = 0.03
# a placed object that is not rotationally symmetric keeps the demo's object-relative approach: a base must
# fit at the demo's distance within this of the demo's bearing from it (the replay keeps the hand's pose
# relative to the object, so from the far side the arm would have to turn the grasp around)
SIDE_FAN_RAD = math.radians(60.0)
SIDE_FAN_RAYS = 9
TORSO_SLACK_M = 0.02  # vertical reach beyond the torso lift's range (torso_height_windows)
FINAL_APPROACH_M = 0.6  # as the planner's: the last leg to a base goal is driven straight in
REACH_OVERSAMPLE = 3


@dataclass
class WorldConfigurations:
    """Sampled configurations of one world and how they were made."""

    configurations: list[dict[str, Any]]  # {"placement": {k: 4x4}, "start_base": (3,)}
    failures: dict[str, int]
    surfaces: list[SupportSurface]
    regions: dict[int, list[Region]]
    footprints: dict[int, ObjectFootprint]
    report: dict[str, Any] = field(default_factory=dict)


def contact_requests(
    source: SourceTask, height_windows: dict[int, tuple[float, float]] | None = None
) -> dict[int, PlacementRequest]:
    """One placement request per contact segment: its object, the height it stood on in the demo and
    (``height_windows``) how far above and below it the robot can work."""
    out = {}
    for k, c in enumerate(source.contacts):
        obj = source.objects[c.object]
        fp = footprint_of(f"contact{k}", obj.mesh, obj.symmetric)
        height = float(c.T_world_obj_ref[2, 3] + fp.bottom_z_obj)
        window = None if height_windows is None else height_windows.get(k)
        out[k] = PlacementRequest(
            fp, height, height < FLOOR_HEIGHT_M, instruction=source.instruction, height_window_m=window
        )
    return out


def torso_height_windows(
    robot: Any, source: SourceTask, slack_m: float = TORSO_SLACK_M
) -> dict[int, tuple[float, float]]:
    """Per contact, how far (m) below and above the demo's support height the target ``robot`` (a
    :class:`services.robots.model.Robot`) can replay the contact: the replay keeps the demo's grasp
    relative to the object, so a support at another height needs the torso lift to make up the
    difference, within its range from where the demo's torso stood at the contact's first frame (plus
    ``slack_m`` the arm's posture absorbs). A robot without a prismatic torso joint, or a torso the
    source did not record, gets ``(slack_m, slack_m)`` or no window. Measured why: on sim layout 1 a
    can 0.23 m above the demo's table (torso 0.15 of 0.35 m) failed whole-body IK from every base
    candidate, best error 0.14 m."""
    names = list(robot.spec.torso)
    out: dict[int, tuple[float, float]] = {}
    if len(names) != 1:
        return {k: (slack_m, slack_m) for k in range(len(source.contacts))} if not names else out
    name = names[0]
    if name not in source.joint_names:
        return out
    i_src = source.joint_names.index(name)
    j = robot.joint_index(name)
    lo, hi = float(robot.lower_limits[j]), float(robot.upper_limits[j])
    for k, c in enumerate(source.contacts):
        t = float(np.clip(c.joints[0][i_src], lo, hi))
        out[k] = (t - lo + slack_m, hi - t + slack_m)
    return out


def sample_start_base(
    grid: OccupancyGrid2D,
    target_xy: FloatArray,
    radius_m: float,
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (1.0, 4.0),
    near: FloatArray | None = None,
    region: BoolArray | None = None,
) -> FloatArray | None:
    """A base pose ``(x, y, yaw)`` on a cell clear by ``radius_m`` (the robot's sweep when it turns in
    place), ``distance_m`` from ``target_xy`` when possible, with a random heading; ``None`` when no cell is
    clear. With ``near`` (M, 2) only cells within 0.5 m of those points count (the source world: where the
    demo's robot drove, in the parts of the house it was seen to fit); with ``region`` only its cells."""
    clear = grid.clearance_m >= radius_m
    free = np.argwhere(clear & region if region is not None else clear)
    if len(free) == 0:
        return None
    centres = grid.centre_of(free)
    if near is not None and len(near):
        close = (
            np.min(np.linalg.norm(centres[:, None] - np.asarray(near)[None, :, :2], axis=2), axis=1) <= 0.5
        )
        if close.any():
            centres = centres[close]
    d = np.linalg.norm(centres - np.asarray(target_xy)[None], axis=1)
    pool = centres[(d >= distance_m[0]) & (d <= distance_m[1])]
    if len(pool) == 0:
        pool = centres
    xy = pool[rng.integers(len(pool))]
    return np.array([xy[0], xy[1], rng.uniform(-math.pi, math.pi)])


def source_reach(contact: SourceContact) -> float:
    """Planar distance (m) from the source base to the target object at the segment's reference frame."""
    i = contact.ref
    return float(np.linalg.norm(contact.base[i, :2] - contact.T_world_obj[i, :2, 3]))


def drivable_region(grid: OccupancyGrid2D, radius_m: float, near: FloatArray | None = None) -> BoolArray:
    """Cells a base of ``radius_m`` fits in and can drive between: the connected component of such cells
    holding most of the points ``near`` (M, 2) (the demo's base path in the source world), else the
    largest one. Objects placed out of reach of it could never be reached."""
    fits = grid.clearance_m >= radius_m
    labels, n = ndimage.label(fits)
    if n == 0:
        return fits
    counts = np.bincount(labels.reshape(-1), minlength=n + 1)
    counts[0] = 0
    if near is not None and len(near):
        rc = grid.cell_of(np.asarray(near)[:, :2])
        inside = grid.contains(rc)
        hit = np.bincount(labels[rc[inside, 0], rc[inside, 1]], minlength=n + 1)
        hit[0] = 0
        if hit.any():
            counts = hit
    return np.asarray(labels == int(np.argmax(counts)))


def reachable_from(
    grid: OccupancyGrid2D, region: BoolArray, base_radius_m: float
) -> Callable[[FloatArray, float], bool]:
    """``f(xy, reach)``: whether a base can stand ``reach`` (m) from the world point ``xy`` after driving
    straight in from the nearest cell of ``region`` (the leg must clear the footprint radius)."""
    if not region.any():
        return lambda xy, reach: False
    _, (rows, cols) = ndimage.distance_transform_edt(~region, return_indices=True)

    def f(xy: FloatArray, reach: float) -> bool:
        p = np.asarray(xy, dtype=float)[:2]
        rc = grid.cell_of(p[None])[0]
        if not grid.contains(rc)[0]:
            return False
        start = grid.centre_of(np.array([rows[rc[0], rc[1]], cols[rc[0], rc[1]]]))[0]
        d = float(np.linalg.norm(p - start))
        if d <= reach:
            return True
        if d > reach + FINAL_APPROACH_M:
            return False
        end = start + (p - start) * (d - reach) / d
        return bool(grid.segment_free(start, end, base_radius_m))

    return f


def demo_side_reachable(
    reachable: Callable[[FloatArray, float], bool],
    contact: SourceContact,
    T_world_obj: FloatArray,
) -> bool:
    """Whether a base can stand (``reachable(xy, 0)``) at the source's base-object distance from the placed
    object ``T_world_obj`` within ``SIDE_FAN_RAD`` of the bearing the source base had in the object's
    frame (world frame, the object's yaw applied)."""
    ref = object_relative_base(contact.T_world_obj_ref, contact.base[contact.ref], T_world_obj)
    o = np.asarray(T_world_obj, dtype=float)[:2, 3]
    rel = ref[:2] - o
    r, phi = float(np.hypot(rel[0], rel[1])), math.atan2(rel[1], rel[0])
    return any(
        reachable(o + r * np.array([math.cos(phi + a), math.sin(phi + a)]), 0.0)
        for a in np.linspace(-SIDE_FAN_RAD, SIDE_FAN_RAD, SIDE_FAN_RAYS)
    )


def configure_world(
    source: SourceTask,
    mesh: trimesh.Trimesh,
    grid: OccupancyGrid2D,
    robot_radius_m: float,
    n: int,
    rng: np.random.Generator,
    proposer: RegionProposer | None = None,
    cfg: PlacementConfig | None = None,
    robot_radius_floor_m: float = 0.3,
    start_near: FloatArray | None = None,
    height_windows: dict[int, tuple[float, float]] | None = None,
) -> WorldConfigurations:
    """``n`` configurations of ``mesh``'s world for the task (see the module docstring). A configuration
    whose object lies farther from every cell a base of ``robot_radius_floor_m`` fits in than the source
    base stood from it (plus ``REACH_SLACK_M``) is out of reach and skipped ("reachable by the robot"):
    a can in the middle of a large table. An object that is not rotationally symmetric must leave a base
    room on the side the demo approached it from (:func:`demo_side_reachable`; else ``approach_blocked``): a
    bin turned with that side to the wall. ``height_windows`` (:func:`torso_height_windows`) limit the
    support heights per contact."""
    proposer = proposer or GeometricProposer()
    surfaces = detect_support_surfaces(mesh)
    requests = contact_requests(source, height_windows)
    regions = {k: proposer.propose(surfaces, r) for k, r in requests.items()}
    scene = MeshBody.from_trimesh(mesh)
    bodies = {k: MeshBody.from_trimesh(source.objects[c.object].mesh) for k, c in enumerate(source.contacts)}
    # larger objects first: they are harder to fit
    order = sorted(requests, key=lambda k: -requests[k].object.radius_m)
    configs, failures = sample_configurations(
        [(requests[k].object, regions[k], bodies[k]) for k in order],
        REACH_OVERSAMPLE * n,
        rng,
        scene,
        cfg,
        max_attempts=2 * REACH_OVERSAMPLE * n,
    )
    failures = dict(failures)
    failures.setdefault("no_start_pose", 0)
    failures.setdefault("out_of_reach", 0)
    failures.setdefault("approach_blocked", 0)
    reach = {k: source_reach(c) + REACH_SLACK_M for k, c in enumerate(source.contacts)}
    # where the robot can drive with its arms held (it turns in place at waypoints, sweeping its whole
    # radius) and connected to the start: every object must be reachable from there by the final
    # straight-in leg (FINAL_APPROACH_M, footprint only) and the source's own base-object distance
    drivable = drivable_region(grid, robot_radius_m, start_near)
    reachable = reachable_from(grid, drivable, robot_radius_floor_m)
    out: list[dict[str, Any]] = []
    for conf in configs:
        if len(out) == n:
            break
        if not all(
            reachable(conf[f"contact{k}"].T_world_obj[:2, 3], reach[k]) for k in range(len(source.contacts))
        ):
            failures["out_of_reach"] += 1
            continue
        placement = {}
        for k, c in enumerate(source.contacts):
            p = conf[f"contact{k}"]
            T_src = c.T_world_obj_ref
            # keep the source's tilt, replace its yaw and position
            T = np.eye(4)
            T[:3, :3] = rot_z(p.yaw) @ rot_z(-yaw_of(T_src)) @ T_src[:3, :3]
            T[:3, 3] = p.T_world_obj[:3, 3]
            placement[k] = T
        if not all(
            demo_side_reachable(reachable, c, placement[k])
            for k, c in enumerate(source.contacts)
            if not source.objects[c.object].symmetric
        ):
            failures["approach_blocked"] += 1
            continue
        # the robot starts clear of the placed objects too (the planner's grids mark them: a bin placed on
        # the demo's path would otherwise stand where the robot starts)
        placed = [bodies[k].mesh.vertices @ T[:3, :3].T + T[:3, 3] for k, T in placement.items()]
        start = sample_start_base(
            with_obstacles(grid, placed),
            placement[0][:2, 3],
            robot_radius_m,
            rng,
            near=start_near,
            region=drivable,
        )
        if start is None:
            failures["no_start_pose"] += 1
            continue
        out.append(
            {
                "placement": placement,
                "start_base": start,
                "regions": {k: conf[f"contact{k}"].region_id for k in placement},
            }
        )
    report = {
        "support_surfaces": [
            {
                "height_m": round(float(s.height), 3),
                "area_m2": round(float(s.area), 2),
                "floor": bool(s.is_floor),
            }
            for s in surfaces
        ],
        "regions": {
            str(k): [{"id": r.id, "height_m": round(r.height, 3), "why": r.why} for r in regs]
            for k, regs in regions.items()
        },
        "requested": n,
        "configurations": len(out),
        "failures": failures,
    }
    return WorldConfigurations(
        out, failures, surfaces, regions, {k: r.object for k, r in requests.items()}, report
    )
