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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pinocchio as pin
import shapely
import trimesh
from scipy import ndimage
from shapely import Polygon, contains_xy

from services.geometry.transforms import rot_z, yaw_of
from services.planning.base_candidates import object_relative_base
from services.planning.collision_world import scene_collider
from services.planning.occupancy import OccupancyGrid2D, with_obstacles
from services.planning.source_task import SourceContact, SourceTask, contact_window
from services.robots.model import Robot
from services.scenes.mesh_collision import MeshBody, spheres_collide
from services.scenes.placement import PlacementConfig, YawField, sample_configurations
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
# two hands on one object (the box) hold it square to the base: the feasible bases are the demo's pose
# relative to it give or take a few degrees of bearing (the planner's two-hand candidates, see
# PlannerConfig.two_hand_candidates)
TWO_HAND_FAN_RAD = math.radians(15.0)
TORSO_SLACK_M = 0.02  # vertical reach beyond the torso lift's range (torso_height_windows)
FINAL_APPROACH_M = 0.6  # as the planner's: the last leg to a base goal is driven straight in
REACH_OVERSAMPLE = 3
# the source hand's approach to its object, as spheres about its grasp frame, wrist and their midpoint at
# a few frames before the object moves (approach_points): none may enter space no camera saw
APPROACH_RADIUS_M = 0.05
APPROACH_SAMPLES = 8
APPROACH_STILL_M = 0.005  # the object is still (at its reference pose) while it moved less than this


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


def approach_points(robot: Robot, contact: SourceContact, samples: int = APPROACH_SAMPLES) -> FloatArray:
    """Points (M, 3) in the contact's object frame (its pose at the reference frame) that the source hands
    pass through while the object stands at its reference pose: each arm's grasp frame, wrist link and
    their midpoint at ``samples`` frames of that stretch, by forward kinematics of the source robot (the
    source task's own; the replay keeps these poses relative to the object wherever it is placed).
    A two-handed contact (the box) takes its replayed window (:func:`contact_window`), ``2 samples``
    frames, relative to the reference pose: the hands carry the object over the support, the whole
    relocated motion counts (the free-space motions around it are planned anew)."""
    p_ref = contact.T_world_obj_ref[:3, 3]
    two_handed = contact.two_handed
    still = (
        np.arange(*contact_window(contact))
        if two_handed
        else np.flatnonzero(np.linalg.norm(contact.T_world_obj[:, :3, 3] - p_ref, axis=1) < APPROACH_STILL_M)
    )
    if not len(still):
        return np.zeros((0, 3))
    n_picks = 2 * samples if two_handed else samples
    picks = still[np.unique(np.linspace(0, len(still) - 1, n_picks).round().astype(int))]
    data = robot.new_data()
    frames = [
        robot.frame_id(f)
        for a in contact.arms
        for f in (robot.spec.arms[a].ee_frame, robot.spec.arms[a].wrist_link)
    ]
    out = []
    for t in picks:
        pin.framesForwardKinematics(robot.model, data, robot.q(contact.base[t], contact.joints[t]))
        p = np.array([data.oMf[f].translation for f in frames]).reshape(-1, 2, 3)
        pts = np.concatenate([p[:, 0], p[:, 1], 0.5 * (p[:, 0] + p[:, 1])])
        T_obj_world = np.linalg.inv(contact.T_world_obj_ref if two_handed else contact.T_world_obj[t])
        out.append(pts @ T_obj_world[:3, :3].T + T_obj_world[:3, 3])
    return np.concatenate(out)


def source_approaches(source: SourceTask, robot: Robot) -> dict[int, FloatArray]:
    """:func:`approach_points` of every contact of ``source``; ``robot`` is the source robot's model."""
    return {k: approach_points(robot, c) for k, c in enumerate(source.contacts)}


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


def facing_open_floor(grid: OccupancyGrid2D, region: BoolArray, contact: SourceContact) -> YawField:
    """The yaw field (:data:`~services.scenes.placement.YawField`) turning contact's object so the demo's
    base, carried with it, stands toward the nearest cell of ``region`` (where a base can drive): the
    bearing the source base had in the object's frame, at the reference frame, pointed there."""
    _, (rows, cols) = ndimage.distance_transform_edt(~region, return_indices=True)
    T = contact.T_world_obj_ref
    b = contact.base[contact.ref]
    phi_rel = math.atan2(b[1] - T[1, 3], b[0] - T[0, 3]) - yaw_of(T)

    def field(xy: FloatArray) -> FloatArray:
        rc = grid.cell_of(np.asarray(xy, dtype=float))
        rc = np.clip(rc, 0, np.array(region.shape) - 1)
        d = grid.centre_of(np.stack([rows[rc[:, 0], rc[:, 1]], cols[rc[:, 0], rc[:, 1]]], axis=1)) - xy
        return np.arctan2(d[:, 1], d[:, 0]) - phi_rel

    return field


def reachable_parts(
    region: Region, reachable: Callable[[FloatArray, float], bool], reach: float, step_m: float = 0.05
) -> list[Region]:
    """``region`` with its object centres kept where they are ``reachable`` from ``reach`` away
    (:attr:`Region.centres`): the region's points on a ``step_m`` lattice that are, as squares of that size
    clipped to the region's outline, cut into pieces without holes. The footprint may still reach over
    the rest of the outline. ``[]`` when no part is reachable, ``[region]`` when all of it is."""
    poly = Polygon(np.asarray(region.polygon, dtype=float))
    lo, hi = np.asarray(poly.bounds[:2]), np.asarray(poly.bounds[2:])
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + step_m, step_m), np.arange(lo[1], hi[1] + step_m, step_m))
    lattice = np.stack([gx.ravel(), gy.ravel()], axis=1)
    lattice = lattice[contains_xy(poly, lattice[:, 0], lattice[:, 1])]
    ok = np.array([reachable(p, reach) for p in lattice], dtype=bool)
    if not ok.any():
        return []
    if ok.all():
        return [region]
    h = 0.5 * step_m + 1e-6
    squares = shapely.box(lattice[ok, 0] - h, lattice[ok, 1] - h, lattice[ok, 0] + h, lattice[ok, 1] + h)
    part = shapely.union_all(squares).intersection(poly)
    pieces = [
        np.asarray(s.exterior.coords)[:-1]
        for g in getattr(part, "geoms", [part])
        if isinstance(g, Polygon)
        for s in simply_connected(g)
        if s.area > 0.25 * step_m**2
    ]
    if not pieces:
        return []
    return [replace(region, centres=tuple(pieces), why=f"{region.why}; centres where a base can reach")]


def simply_connected(poly: Polygon) -> list[Polygon]:
    """``poly`` as pieces without holes, cut by vertical lines through its holes. A region is an outline
    (:class:`Region` keeps no holes): the reachable part of a large table is a ring along its edges, and
    its outline alone would hand the unreachable middle back to the sampler."""
    done: list[Polygon] = []
    todo = [poly]
    while todo:
        g = todo.pop()
        if not g.interiors:
            done.append(g)
            continue
        x = Polygon(g.interiors[0]).representative_point().x
        lo_x, lo_y, hi_x, hi_y = g.bounds
        for half in (
            shapely.box(lo_x - 1.0, lo_y - 1.0, x, hi_y + 1.0),
            shapely.box(x, lo_y - 1.0, hi_x + 1.0, hi_y + 1.0),
        ):
            cut = g.intersection(half)
            todo.extend(c for c in getattr(cut, "geoms", [cut]) if isinstance(c, Polygon) and not c.is_empty)
    return done


def demo_side_reachable(
    reachable: Callable[[FloatArray, float], bool],
    contact: SourceContact,
    T_world_obj: FloatArray,
    fan_rad: float = SIDE_FAN_RAD,
) -> bool:
    """Whether a base can stand (``reachable(xy, 0)``) at the source's base-object distance from the placed
    object ``T_world_obj`` within ``fan_rad`` of the bearing the source base had in the object's
    frame (world frame, the object's yaw applied)."""
    ref = object_relative_base(contact.T_world_obj_ref, contact.base[contact.ref], T_world_obj)
    o = np.asarray(T_world_obj, dtype=float)[:2, 3]
    rel = ref[:2] - o
    r, phi = float(np.hypot(rel[0], rel[1])), math.atan2(rel[1], rel[0])
    return any(
        reachable(o + r * np.array([math.cos(phi + a), math.sin(phi + a)]), 0.0)
        for a in np.linspace(-fan_rad, fan_rad, SIDE_FAN_RAYS)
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
    frontier: trimesh.Trimesh | None = None,
    approach: dict[int, FloatArray] | None = None,
) -> WorldConfigurations:
    """``n`` configurations of ``mesh``'s world for the task (see the module docstring). A configuration
    whose object lies farther from every cell a base of ``robot_radius_floor_m`` fits in than the source
    base stood from it (plus ``REACH_SLACK_M``) is out of reach and skipped ("reachable by the robot"):
    a can in the middle of a large table. An object that is not rotationally symmetric must leave a base
    room on the side the demo approached it from (:func:`demo_side_reachable`; else ``approach_blocked``): a
    bin turned with that side to the wall. ``height_windows`` (:func:`torso_height_windows`) limit the
    support heights per contact.

    ``frontier`` (a reconstruction's closure of the space no camera saw) joins ``mesh`` as an obstacle to
    objects, never as a surface to place on; with ``approach`` (per contact, :func:`approach_points` in the
    object's frame) a placement whose hand approach would enter it is skipped (``unobserved_approach``)."""
    proposer = proposer or GeometricProposer()
    surfaces = detect_support_surfaces(mesh)
    requests = contact_requests(source, height_windows)
    reach = {k: source_reach(c) + REACH_SLACK_M for k, c in enumerate(source.contacts)}
    # where the robot can drive with its arms held (it turns in place at waypoints, sweeping its whole
    # radius) and connected to the start: every object must be reachable from there by the final
    # straight-in leg (FINAL_APPROACH_M, footprint only) and the source's own base-object distance
    drivable = drivable_region(grid, robot_radius_m, start_near)
    reachable = reachable_from(grid, drivable, robot_radius_floor_m)
    proposed = {k: proposer.propose(surfaces, r) for k, r in requests.items()}
    # objects are placed where a base can reach them only (in a reconstruction that stops where the cameras
    # stopped, most of a house's floor and tables lie beyond the known space)
    parts = {k: [reachable_parts(r, reachable, reach[k]) for r in regs] for k, regs in proposed.items()}
    regions = {k: [p for ps in pieces for p in ps] for k, pieces in parts.items()}
    unreachable_regions = sum(not ps for pieces in parts.values() for ps in pieces)
    scene = MeshBody.from_trimesh(scene_collider(mesh, frontier))
    unknown = MeshBody.from_trimesh(frontier) if frontier is not None and len(frontier.faces) else None
    bodies = {k: MeshBody.from_trimesh(source.objects[c.object].mesh) for k, c in enumerate(source.contacts)}
    # larger objects first: they are harder to fit
    order = sorted(requests, key=lambda k: -requests[k].object.radius_m)
    # an object two hands hold is turned with the demo's side to open floor (the base must stand square
    # to it, TWO_HAND_FAN_RAD): drawn uniformly, few yaws would leave room for the robot there
    yaw_fields = {
        requests[k].object.name: facing_open_floor(grid, drivable, c)
        for k, c in enumerate(source.contacts)
        if c.two_handed and not source.objects[c.object].symmetric
    }
    configs, failures = sample_configurations(
        [(requests[k].object, regions[k], bodies[k]) for k in order],
        REACH_OVERSAMPLE * n,
        rng,
        scene,
        cfg,
        max_attempts=2 * REACH_OVERSAMPLE * n,
        yaw_fields=yaw_fields,
    )
    failures = dict(failures)
    failures.setdefault("no_start_pose", 0)
    failures.setdefault("out_of_reach", 0)
    failures.setdefault("approach_blocked", 0)
    failures.setdefault("unobserved_approach", 0)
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
            demo_side_reachable(
                reachable,
                c,
                placement[k],
                TWO_HAND_FAN_RAD if c.two_handed else SIDE_FAN_RAD,
            )
            for k, c in enumerate(source.contacts)
            if not source.objects[c.object].symmetric
        ):
            failures["approach_blocked"] += 1
            continue
        if (
            unknown is not None
            and approach
            and any(
                spheres_collide(unknown, np.eye(4), approach[k] @ T[:3, :3].T + T[:3, 3], APPROACH_RADIUS_M)
                for k, T in placement.items()
                if k in approach
            )
        ):
            failures["unobserved_approach"] += 1
            continue
        # two hands carry the object over the support at the demo's height above it: their whole path
        # must clear the scene (the can standing next to the box's spot on the table)
        if approach and any(
            spheres_collide(scene, np.eye(4), approach[k] @ T[:3, :3].T + T[:3, 3], APPROACH_RADIUS_M)
            for k, T in placement.items()
            if k in approach and source.contacts[k].two_handed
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
        "unreachable_regions": unreachable_regions,
        "configurations": len(out),
        "failures": failures,
    }
    return WorldConfigurations(
        out, failures, surfaces, regions, {k: r.object for k, r in requests.items()}, report
    )
