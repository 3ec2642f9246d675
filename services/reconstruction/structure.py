"""The room's structure from a partial scene mesh: floor, ceiling and walls as planes, and the room's
bounds, for completing what no camera saw.

Method (the mesh is the observed TSDF surface, faces wound towards free space):

* floor: the area-weighted median height of near-horizontal upward faces below ``floor_max_z_m``;
* room frame: the yaw of the walls, the area-weighted circular mean of four times the angle of the
  near-vertical faces' normals (rooms are rectangular: walls meet at right angles);
* walls: per direction of the room frame (4 of them), faces whose normal lies within ``wall_normal_deg``
  of it, binned by their offset along it (``bin_m``); a bin run holding ``min_wall_area_m2`` is a wall
  plane. The outermost wall of each direction bounds the room; the room extends to the observed floor's
  extreme where a direction shows no wall;
* ceiling: near-horizontal downward faces above ``ceiling_min_z_m`` (median height), else the top of the
  highest observed outer wall when that reaches ``ceiling_min_z_m``; no ceiling otherwise.

Frames: the mesh's (``odom`` for the source scene: z up, metres, floor near z = 0). The room frame is
that frame turned by ``yaw`` about z.

Failure modes: furniture sides are vertical planes too; only the outer walls are taken as the room's
bounds, and inner walls (partitions) count only when observed to reach within ``partition_top_m`` of the
ceiling. A room seen through a doorway from outside, or an L-shaped room, gets a rectangle as its bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.reconstruction.plane_fill import Plane

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StructureConfig:
    floor_max_z_m: float = 0.15
    ceiling_min_z_m: float = 2.0
    wall_normal_deg: float = 15.0
    bin_m: float = 0.03
    min_wall_area_m2: float = 0.5
    min_ceiling_area_m2: float = 0.3
    partition_top_m: float = 0.4
    far_bin_m: float = 0.05
    min_far_points: int = 40


@dataclass(frozen=True)
class Wall:
    plane: Plane  # u horizontal along the wall, v = +z, normal into the room
    offset_m: float  # along the normal's direction in the room frame (normal . p)
    area_m2: float
    outer: bool
    s_range: tuple[float, float]  # observed extent along u
    top_z: float  # highest observed point


@dataclass
class RoomStructure:
    yaw: float  # room frame about z
    floor_z: float
    ceiling_z: float | None
    ceiling_observed: bool
    bounds: tuple[float, float, float, float]  # room frame (x0, y0, x1, y1)
    walls: list[Wall] = field(default_factory=list)

    def room_axes(self) -> tuple[FloatArray, FloatArray]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c, s, 0.0]), np.array([-s, c, 0.0])


def _weighted_median(x: FloatArray, w: FloatArray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def detect_structure(
    mesh: trimesh.Trimesh, cfg: StructureConfig | None = None, far_points: FloatArray | None = None
) -> RoomStructure | None:
    """The room's planes and bounds (module docstring); None for a mesh without a floor. ``far_points``
    (N, 3), seen beyond the fused range, place the outer wall of a direction the mesh shows none in: the
    outermost bin of ``far_bin_m`` along it holding ``min_far_points``, beyond the mesh's floor."""
    cfg = cfg or StructureConfig()
    if len(mesh.faces) == 0:
        return None
    n = mesh.face_normals
    c = mesh.triangles_center
    a = mesh.area_faces
    floor = (n[:, 2] > 0.9) & (c[:, 2] < cfg.floor_max_z_m)
    if a[floor].sum() < 0.2:
        return None
    floor_z = _weighted_median(c[floor, 2], a[floor])
    vert = np.abs(n[:, 2]) < 0.2
    theta = np.arctan2(n[vert, 1], n[vert, 0])
    w = a[vert]
    yaw = float(np.arctan2((w * np.sin(4 * theta)).sum(), (w * np.cos(4 * theta)).sum()) / 4.0)
    ex, ey = np.array([math.cos(yaw), math.sin(yaw), 0.0]), np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    floor_xy = np.stack([c[floor] @ ex, c[floor] @ ey], axis=1)
    # directions into the room: +x, +y, -x, -y of the room frame; a wall facing +x bounds it at x = d
    dirs = [ex, ey, -ex, -ey]
    cos_tol = math.cos(math.radians(cfg.wall_normal_deg))
    walls: list[Wall] = []
    outer_d: list[float | None] = []
    for d_vec in dirs:
        sel = vert.copy()
        sel[vert] = (n[vert] @ d_vec) > cos_tol
        d = c[sel] @ d_vec
        if not len(d):
            outer_d.append(None)
            continue
        lo = float(d.min())
        bins = np.floor((d - lo) / cfg.bin_m).astype(np.int64)
        hist = np.bincount(bins, weights=a[sel])
        found: list[Wall] = []
        # runs of 3 bins: a plane's faces spread over about one bin either side of its offset
        run = np.convolve(hist, np.ones(3), mode="same")
        taken = np.zeros(len(hist), dtype=bool)
        for b in np.argsort(run)[::-1]:
            if run[b] < cfg.min_wall_area_m2:
                break
            if taken[max(0, b - 2) : b + 3].any():
                continue
            taken[max(0, b - 1) : b + 2] = True
            member = np.abs(bins - b) <= 1
            offset = _weighted_median(d[member], a[sel][member])
            u = np.cross(np.array([0.0, 0.0, 1.0]), d_vec)  # u x v = d_vec with v = +z
            pts = c[sel][member]
            s = pts @ u
            plane = Plane(
                origin=offset * d_vec + floor_z * np.array([0.0, 0.0, 1.0]), u=u, v=np.array([0.0, 0.0, 1.0])
            )
            found.append(
                Wall(
                    plane,
                    offset,
                    float(run[b]),
                    False,
                    (float(np.percentile(s, 1)), float(np.percentile(s, 99))),
                    float(np.percentile(pts[:, 2], 99)),
                )
            )
        if not found and far_points is not None and len(far_points):
            wall = _far_wall(far_points, d_vec, floor_z, float((c[floor] @ d_vec).min()), cfg)
            if wall is not None:
                found.append(wall)
        if not found:
            outer_d.append(None)
            continue
        outer = min(found, key=lambda wl: wl.offset_m)
        walls += [Wall(wl.plane, wl.offset_m, wl.area_m2, wl is outer, wl.s_range, wl.top_z) for wl in found]
        outer_d.append(outer.offset_m)
    x0 = outer_d[0] if outer_d[0] is not None else float(floor_xy[:, 0].min())
    y0 = outer_d[1] if outer_d[1] is not None else float(floor_xy[:, 1].min())
    x1 = -outer_d[2] if outer_d[2] is not None else float(floor_xy[:, 0].max())
    y1 = -outer_d[3] if outer_d[3] is not None else float(floor_xy[:, 1].max())
    ceil = (n[:, 2] < -0.9) & (c[:, 2] > cfg.ceiling_min_z_m)
    observed = bool(a[ceil].sum() >= cfg.min_ceiling_area_m2)
    ceiling_z: float | None = _weighted_median(c[ceil, 2], a[ceil]) if observed else None
    if ceiling_z is None:
        tops = [wl.top_z for wl in walls if wl.outer]
        if tops and max(tops) >= cfg.ceiling_min_z_m:
            ceiling_z = max(tops)
    if ceiling_z is not None:
        walls = [wl for wl in walls if wl.outer or wl.top_z >= ceiling_z - cfg.partition_top_m]
    else:
        walls = [wl for wl in walls if wl.outer]
    return RoomStructure(yaw, floor_z, ceiling_z, observed, (x0, y0, x1, y1), walls)


def _far_wall(
    points: FloatArray, d_vec: FloatArray, floor_z: float, floor_min: float, cfg: StructureConfig
) -> Wall | None:
    """An outer wall facing ``d_vec`` from far points (see :func:`detect_structure`)."""
    d = points @ d_vec
    mid = (points[:, 2] > floor_z + 0.3) & (d < floor_min)  # off the floor, beyond the fused floor
    if mid.sum() < cfg.min_far_points:
        return None
    d, pts = d[mid], points[mid]
    lo = float(d.min())
    bins = np.floor((d - lo) / cfg.far_bin_m).astype(np.int64)
    counts = np.convolve(np.bincount(bins), np.ones(3), mode="same")
    dense = np.flatnonzero(counts >= cfg.min_far_points)
    if not len(dense):
        return None
    member = np.abs(bins - dense[0]) <= 1
    offset = float(np.median(d[member]))
    u = np.cross(np.array([0.0, 0.0, 1.0]), d_vec)
    s = pts[member] @ u
    plane = Plane(
        origin=offset * d_vec + floor_z * np.array([0.0, 0.0, 1.0]), u=u, v=np.array([0.0, 0.0, 1.0])
    )
    rng = (float(np.percentile(s, 1)), float(np.percentile(s, 99)))
    return Wall(plane, offset, 0.0, False, rng, float(np.percentile(pts[member, 2], 99)))
