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
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from services.planning.occupancy import OccupancyGrid2D
from services.planning.source_task import SourceTask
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

FLOOR_HEIGHT_M = 0.12  # a source support lower than this is the floor


@dataclass
class WorldConfigurations:
    """Sampled configurations of one world and how they were made."""

    configurations: list[dict[str, Any]]  # {"placement": {k: 4x4}, "start_base": (3,)}
    failures: dict[str, int]
    surfaces: list[SupportSurface]
    regions: dict[int, list[Region]]
    footprints: dict[int, ObjectFootprint]
    report: dict[str, Any] = field(default_factory=dict)


def contact_requests(source: SourceTask) -> dict[int, PlacementRequest]:
    """One placement request per contact segment: its object and the height it stood on in the demo."""
    out = {}
    for k, c in enumerate(source.contacts):
        obj = source.objects[c.object]
        fp = footprint_of(f"contact{k}", obj.mesh, obj.symmetric)
        height = float(c.T_world_obj_ref[2, 3] + fp.bottom_z_obj)
        out[k] = PlacementRequest(fp, height, height < FLOOR_HEIGHT_M, instruction=source.instruction)
    return out


def sample_start_base(
    grid: OccupancyGrid2D,
    target_xy: FloatArray,
    radius_m: float,
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (1.0, 4.0),
    tries: int = 500,
) -> FloatArray | None:
    """A free base pose ``(x, y, yaw)`` between ``distance_m`` from ``target_xy``, clear by ``radius_m``
    (the robot's sweep when it turns in place); ``None`` when none is found."""
    h, w = grid.shape
    free = np.argwhere(grid.clearance_m >= radius_m)
    if len(free) == 0:
        return None
    centres = np.column_stack(
        [
            grid.origin_xy[0] + (free[:, 1] + 0.5) * grid.resolution_m,
            grid.origin_xy[1] + (free[:, 0] + 0.5) * grid.resolution_m,
        ]
    )
    d = np.linalg.norm(centres - np.asarray(target_xy)[None], axis=1)
    pool = centres[(d >= distance_m[0]) & (d <= distance_m[1])]
    if len(pool) == 0:
        pool = centres
    for _ in range(tries):
        xy = pool[rng.integers(len(pool))]
        return np.array([xy[0], xy[1], rng.uniform(-math.pi, math.pi)])
    return None


def configure_world(
    source: SourceTask,
    mesh: trimesh.Trimesh,
    grid: OccupancyGrid2D,
    robot_radius_m: float,
    n: int,
    rng: np.random.Generator,
    proposer: RegionProposer | None = None,
    cfg: PlacementConfig | None = None,
) -> WorldConfigurations:
    """``n`` configurations of ``mesh``'s world for the task (see the module docstring)."""
    proposer = proposer or GeometricProposer()
    surfaces = detect_support_surfaces(mesh)
    requests = contact_requests(source)
    regions = {k: proposer.propose(surfaces, r) for k, r in requests.items()}
    scene = MeshBody.from_trimesh(mesh)
    bodies = {k: MeshBody.from_trimesh(source.objects[c.object].mesh) for k, c in enumerate(source.contacts)}
    # larger objects first: they are harder to fit
    order = sorted(requests, key=lambda k: -requests[k].object.radius_m)
    configs, failures = sample_configurations(
        [(requests[k].object, regions[k], bodies[k]) for k in order], n, rng, scene, cfg
    )
    failures = dict(failures)
    failures.setdefault("no_start_pose", 0)
    out = []
    for conf in configs:
        placement = {}
        for k, c in enumerate(source.contacts):
            p = conf[f"contact{k}"]
            T_src = c.T_world_obj_ref
            # keep the source's tilt, replace its yaw and position
            T = np.eye(4)
            T[:3, :3] = rot_z(p.yaw) @ rot_z(-yaw_of(T_src)) @ T_src[:3, :3]
            T[:3, 3] = p.T_world_obj[:3, 3]
            placement[k] = T
        start = sample_start_base(grid, placement[0][:2, 3], robot_radius_m, rng)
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
