"""Unobserved space is not free space: the frontier between what the cameras saw empty and what none saw.

Method
------
The TSDF knows per voxel whether a camera ever looked at it: a voxel in front of a depth reading (or up to
the truncation distance behind it) has weight; one that no ray reached, or that lies deeper behind a
surface, has none. The scene mesh is made only in cubes whose eight corners were observed
(:func:`services.reconstruction.tsdf.extract_mesh`), so it is open wherever observed free space meets
unobserved space: the underside of a shelf board seen from above, the back of a cabinet, the space past
the volume's bounds. A collision check against that mesh alone treats all of it as free.

The *frontier* closes it. On the field ``f = tsdf`` where observed, ``f = -1`` where unobserved (and in
a one-voxel shell around the volume), marching cubes at 0 in the cubes that have an unobserved corner
gives the surface between known-free and unknown space (the observed cubes are the mesh's, so the two
meet edge to edge). Mesh and frontier together bound the known-free space: a robot link that moves from
it into space no camera saw crosses a triangle, and a placement test or an IK goal sees it as a
collision. The frontier joins the scene collider with provenance :data:`UNOBSERVED`
(:mod:`services.reconstruction.completion`); support surfaces, rendering and visibility rays use the
observed and completed surfaces only.

Known free without a reading
----------------------------
Some space no depth reading passed through is nonetheless known to be empty, and is carved (its voxels
marked free before the frontier is made):

* **the robot's own body** during the demo: its pixels are masked out of every view, yet it stood there.
  Each collision geometry's convex hull (plus ``carve_margin_m``) at the recorded states, on the
  drift-corrected base path, carves its voxels;
* **the task objects' volumes** at their tracked poses: they stood there and have since been moved
  (:func:`carve_objects`, with the object tracks).

The floor layer is not this module's: below ``floor_layer_m`` the frontier is dropped. The base drives
on floor the 2-D grid knows (observed, driven over, or completed) and blocks what the cameras saw there; the
space right beside a robot's path at wheel height is what a head camera looking ahead never sees, and
blocking it would leave the robot no room to drive.

Frames: the volume, the hulls' world poses and the frontier are in the scene's world frame (the demo's
drift-corrected odometry frame for a source world; z up, metres).

Failure modes: a voxel observed only through a wrongly registered frame can be wrongly free (the mesh has
the same error); dynamic things in the demo (a person walking by) carve space that may be occupied later.
A tiny unobserved pocket (one voxel) makes a frontier speck: kept, it is conservative.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import coal
import numba
import numpy as np
import pinocchio as pin
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError
from skimage.measure import marching_cubes

from services.reconstruction.tsdf import TSDFVolume
from services.robots.model import Robot

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class UnobservedConfig:
    """Knobs of the unobserved-space frontier (lengths in metres)."""

    enabled: bool = True
    # readings the fusion leaves out still show free space in front of them (:func:`carve_rays`): those of
    # masked pixels and those beyond the fused range, up to the background's far_depth_m, less a margin
    carve_rays: bool = True
    ray_margin_m: float = 0.08
    ray_margin_rel: float = 0.01  # and this fraction of the reading (depth noise grows with range)
    carve_margin_m: float = 0.02  # the robot's hulls carve this far around themselves (joint noise)
    object_margin_m: float = 0.05  # an object's hull this far: its mesh is a partial shell of it
    carve_stride: int = 2  # every n-th recorded frame carves the robot's body
    # frontier faces entirely below this height are dropped: that layer is the base's, which drives on
    # observed, driven or completed floor (the occupancy grid's rule); a demo's camera rarely sees the floor
    # beside the robot, and the arms do not reach this low in navigation
    floor_layer_m: float = 0.35
    max_height_m: float = 2.3  # and those entirely above this are out of any robot's reach (dropped)


@dataclass(frozen=True)
class Hull:
    """A convex body as half-spaces ``A @ p <= b`` (unit normals) and its vertices, in its own frame."""

    A: FloatArray  # (F, 3)
    b: FloatArray  # (F,)
    vertices: FloatArray  # (V, 3)

    @staticmethod
    def of_points(points: FloatArray) -> Hull | None:
        """The convex hull of ``points`` (N, 3); None for fewer than 4 or coplanar points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) < 4:
            return None
        try:
            h = ConvexHull(p)
        except QhullError:
            return None
        eq = h.equations  # (F, 4): n . p + d <= 0 inside, n unit
        return Hull(eq[:, :3].copy(), -eq[:, 3].copy(), p[h.vertices].copy())


@dataclass
class ObservedSpace:
    """Which voxels of a fused volume are known free, known behind a surface, or unknown.

    ``sdf`` is the TSDF value where any camera observed the voxel (any weight) and -1 where none did
    (float32, the volume's dims); ``meshed`` marks the voxels with the mesh's ``min_weight`` (a cube of
    eight such corners is the mesh's, every other cube the frontier's: between them no gap); ``carved``
    marks unobserved voxels known free anyway (module docstring). ``origin`` is voxel (0, 0, 0)'s centre.
    """

    origin: FloatArray
    voxel_m: float
    sdf: NDArray[np.float32]
    observed: BoolArray
    meshed: BoolArray
    carved: BoolArray
    report: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def from_volume(volume: TSDFVolume, min_weight: float = 1.0) -> ObservedSpace:
        observed = volume.weight > 0
        f = np.where(observed, volume.tsdf, np.float32(-1.0)).astype(np.float32)
        meshed = volume.weight >= np.float32(min_weight)
        return ObservedSpace(
            volume.origin.copy(), volume.voxel_m, f, observed, meshed, np.zeros_like(observed)
        )

    @property
    def unknown(self) -> BoolArray:
        return np.asarray(~self.observed & ~self.carved)

    def carve_hull(self, hull: Hull, T_world_hull: FloatArray, margin_m: float) -> int:
        """Mark the unobserved voxels whose centres lie inside ``hull`` (placed at ``T_world_hull``, grown by
        ``margin_m``) as carved; returns how many were newly carved."""
        R, t = T_world_hull[:3, :3], T_world_hull[:3, 3]
        v = hull.vertices @ R.T + t
        dims = np.array(self.sdf.shape)
        lo = np.maximum(np.floor((v.min(axis=0) - margin_m - self.origin) / self.voxel_m).astype(int), 0)
        hi = np.minimum(
            np.ceil((v.max(axis=0) + margin_m - self.origin) / self.voxel_m).astype(int) + 1, dims
        )
        if np.any(hi <= lo):
            return 0
        box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
        todo = ~self.observed[box] & ~self.carved[box]
        ijk = np.argwhere(todo)
        if not len(ijk):
            return 0
        p_world = self.origin + (ijk + lo) * self.voxel_m
        p_local = (p_world - t) @ R  # R^T (p - t)
        inside = np.all(p_local @ hull.A.T <= hull.b + margin_m, axis=1)
        hit = ijk[inside] + lo
        self.carved[hit[:, 0], hit[:, 1], hit[:, 2]] = True
        return int(inside.sum())

    def frontier(self, cfg: UnobservedConfig) -> trimesh.Trimesh:
        """The surface between known-free and unknown space (module docstring), world metres, faces wound
        towards the free side."""
        f = np.full(np.array(self.sdf.shape) + 2, np.float32(-1.0), dtype=np.float32)
        inner = f[1:-1, 1:-1, 1:-1]
        inner[...] = self.sdf
        inner[self.carved] = np.float32(1.0)
        meshed = np.zeros(f.shape, dtype=bool)
        meshed[1:-1, 1:-1, 1:-1] = self.meshed
        # skimage tests a cube's mask at its far corner (see tsdf._observed_cubes): True in the cubes the
        # mesh leaves out (a corner below its weight) where some corner is free (else nothing to mesh)
        k = meshed
        all_meshed = k[:-1, :-1, :-1] & k[1:, :-1, :-1] & k[:-1, 1:, :-1] & k[:-1, :-1, 1:]
        all_meshed &= k[1:, 1:, :-1] & k[1:, :-1, 1:] & k[:-1, 1:, 1:] & k[1:, 1:, 1:]
        free = f > 0
        any_free = free[:-1, :-1, :-1] | free[1:, :-1, :-1] | free[:-1, 1:, :-1] | free[:-1, :-1, 1:]
        any_free |= free[1:, 1:, :-1] | free[1:, :-1, 1:] | free[:-1, 1:, 1:] | free[1:, 1:, 1:]
        mask = np.zeros(f.shape, dtype=bool)
        mask[1:, 1:, 1:] = ~all_meshed & any_free
        if not mask.any():
            return _empty_mesh()
        try:
            verts_idx, faces, _, _ = marching_cubes(f, level=0.0, mask=mask, allow_degenerate=False)
        except (RuntimeError, ValueError):
            return _empty_mesh()
        verts = self.origin + (verts_idx.astype(np.float64) - 1.0) * self.voxel_m
        mesh = trimesh.Trimesh(verts, faces.astype(np.int64), process=False)
        z = verts[mesh.faces, 2]
        mesh.update_faces((z.max(axis=1) >= cfg.floor_layer_m) & (z.min(axis=1) <= cfg.max_height_m))
        mesh.remove_unreferenced_vertices()
        return mesh


def _seen_free_kernel(
    p_world: NDArray[np.float32],
    R_cam_world: FloatArray,
    t_cam_world: FloatArray,
    K: FloatArray,
    free_depth: NDArray[np.float32],
    margin_m: float,
    margin_rel: float,
    out: BoolArray,
) -> None:
    """``out[n] |= `` point ``n`` projects (nearest pixel, OpenCV pinhole ``K``) onto a pixel whose free depth
    exceeds its z-depth by ``margin_m + margin_rel * depth``."""
    h, w = free_depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    for n in range(p_world.shape[0]):
        if out[n]:
            continue
        x, y, z = p_world[n, 0], p_world[n, 1], p_world[n, 2]
        zc = R_cam_world[2, 0] * x + R_cam_world[2, 1] * y + R_cam_world[2, 2] * z + t_cam_world[2]
        if zc <= 1e-3:
            continue
        xc = R_cam_world[0, 0] * x + R_cam_world[0, 1] * y + R_cam_world[0, 2] * z + t_cam_world[0]
        u = int(np.floor(xc / zc * fx + cx))
        if u < 0 or u >= w:
            continue
        yc = R_cam_world[1, 0] * x + R_cam_world[1, 1] * y + R_cam_world[1, 2] * z + t_cam_world[1]
        v = int(np.floor(yc / zc * fy + cy))
        if v < 0 or v >= h:
            continue
        d = free_depth[v, u]
        if d > 0 and zc < d - margin_m - margin_rel * d:
            out[n] = True


_seen_free = numba.njit(cache=True, nogil=True)(_seen_free_kernel)


def free_depth(
    depth: NDArray[np.float32],
    far_depth_m: float,
    left_out: NDArray[np.bool_] | None = None,
    max_depth_m: float = 0.0,
) -> NDArray[np.float32]:
    """The readings of ``depth`` up to ``far_depth_m`` (0 elsewhere); with ``left_out`` (a fused view's
    ``ignore``) only those the fusion left out: masked, or beyond ``max_depth_m``."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    keep = (d > 0) & (d <= far_depth_m)
    if left_out is not None:
        keep &= left_out | (d > max_depth_m)
    return np.where(keep, d, np.float32(0.0))


def carve_rays(
    space: ObservedSpace,
    views: Iterable[tuple[NDArray[np.float32], FloatArray, FloatArray]],
    margin_m: float,
    margin_rel: float,
) -> int:
    """Carve the unobserved voxels that lie in front of a depth reading the fusion left out: ``views`` are
    ``(free_depth (H, W) metres, K, T_world_cam)`` (OpenCV), ``free_depth`` 0 where there is nothing to
    carve. The fusion drops readings of masked pixels (the robot, the objects: the space in front of them
    was seen empty all the same) and beyond its range (too noisy for a surface, fine for free space).
    Returns the voxels carved."""
    ijk = np.argwhere(space.unknown).astype(np.int32)
    if not len(ijk):
        return 0
    p = (space.origin + ijk * space.voxel_m).astype(np.float32)
    hit = np.zeros(len(ijk), dtype=bool)
    for depth, K, T_world_cam in views:
        if not np.any(depth > 0):
            continue
        T_cam_world = np.linalg.inv(T_world_cam)
        _seen_free(
            p,
            np.ascontiguousarray(T_cam_world[:3, :3]),
            np.ascontiguousarray(T_cam_world[:3, 3]),
            np.asarray(K, dtype=np.float64),
            np.ascontiguousarray(depth, dtype=np.float32),
            float(margin_m),
            float(margin_rel),
            hit,
        )
    sel = ijk[hit]
    space.carved[sel[:, 0], sel[:, 1], sel[:, 2]] = True
    return int(hit.sum())


def _empty_mesh() -> trimesh.Trimesh:
    return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)


def _geometry_points(geom: coal.CollisionGeometry) -> FloatArray | None:
    """Points whose convex hull contains ``geom`` (in its own frame): a mesh's vertices, a box's corners, a
    sphere's or cylinder's bounding box corners."""
    if isinstance(geom, coal.BVHModelBase):
        return np.asarray(geom.vertices(), dtype=np.float64)
    if isinstance(geom, coal.Box):
        h = np.asarray(geom.halfSide, dtype=np.float64)
    elif isinstance(geom, coal.Sphere):
        h = np.full(3, float(geom.radius))
    elif isinstance(geom, coal.Cylinder | coal.Capsule):
        r = float(geom.radius)
        h = np.array([r, r, float(geom.halfLength) + (r if isinstance(geom, coal.Capsule) else 0.0)])
    else:
        return None
    return np.array(np.meshgrid(*[[-a, a] for a in h], indexing="ij")).reshape(3, -1).T


def robot_hulls(robot: Robot) -> list[tuple[int, FloatArray, Hull]]:
    """``(joint, T_joint_geom, hull)`` of every collision geometry of ``robot``, the hull in the geometry's
    own frame."""
    out = []
    for g in robot.collision_model.geometryObjects:
        pts = _geometry_points(g.geometry)
        hull = None if pts is None else Hull.of_points(pts)
        if hull is not None:
            out.append((int(g.parentJoint), g.placement.homogeneous.copy(), hull))
    return out


def carve_robot(
    space: ObservedSpace,
    robot: Robot,
    joints: FloatArray,
    T_odom_base: FloatArray,
    margin_m: float,
) -> int:
    """Carve the robot's body at each state: ``joints`` (N, J) in ``robot.joint_names`` order, base poses
    ``T_odom_base`` (N, 4, 4), drift-corrected; returns the voxels carved."""
    hulls = robot_hulls(robot)
    data = robot.new_data()
    q = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    carved = 0
    for T_base, joint_values in zip(T_odom_base, joints, strict=True):
        q[4:] = joint_values
        pin.forwardKinematics(robot.model, data, q)
        for jid, T_joint_geom, hull in hulls:
            carved += space.carve_hull(hull, T_base @ data.oMi[jid].homogeneous @ T_joint_geom, margin_m)
    return carved


def carve_objects(
    space: ObservedSpace, objects: Iterable[tuple[trimesh.Trimesh, FloatArray]], margin_m: float
) -> int:
    """Carve each object mesh (its own frame) at each of its poses ``T_world_obj`` (N, 4, 4)."""
    carved = 0
    for mesh, poses in objects:
        hull = Hull.of_points(np.asarray(mesh.vertices))
        if hull is None:
            continue
        for T in np.asarray(poses).reshape(-1, 4, 4):
            carved += space.carve_hull(hull, T, margin_m)
    return carved


def frontier_report(space: ObservedSpace, frontier: trimesh.Trimesh, seconds: float) -> dict[str, Any]:
    return {
        "frontier_faces": len(frontier.faces),
        "frontier_area_m2": round(float(frontier.area), 2),
        "unknown_fraction": round(float(space.unknown.mean()), 3),
        "carved_voxels": int(space.carved.sum()),
        "seconds": round(seconds, 2),
        **space.report,
    }
