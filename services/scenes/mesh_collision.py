"""Triangle-mesh collision and distance queries (coal BVHs built from vertex/face arrays).

Frames: a :class:`MeshBody` holds its triangles in its own frame; queries place it with a 4x4
``T_world_body``. Meshes are built from arrays (never ``coal.MeshLoader``, which mis-loads some OBJ
files, see DESIGN.md). Mesh-vs-mesh tests are surface tests: a body entirely inside a closed mesh does
not collide with it, which is fine for scene colliders (open TSDF surfaces) and placed objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def bvh_from_arrays(vertices: ArrayLike, faces: ArrayLike) -> coal.BVHModelOBBRSS:
    """A coal OBBRSS BVH of the triangles ``faces`` (M, 3) over ``vertices`` (N, 3)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"need (N, 3) vertices and (M >= 1, 3) faces, got {v.shape} and {f.shape}")
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(f), len(v))
    bvh.addVertices(v)
    bvh.addTriangles(f)
    bvh.endModel()
    return bvh


def coal_transform(T: ArrayLike) -> coal.Transform3s:
    T = np.asarray(T, dtype=np.float64)
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


@dataclass
class MeshBody:
    """A rigid triangle mesh (its own frame) with its coal BVH."""

    mesh: trimesh.Trimesh
    bvh: coal.BVHModelOBBRSS

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh) -> MeshBody:
        return cls(mesh, bvh_from_arrays(mesh.vertices, mesh.faces))

    def placed(self, T_world_body: ArrayLike | None = None) -> coal.CollisionObject:
        """A coal collision object of this body at ``T_world_body`` (identity by default)."""
        T = np.eye(4) if T_world_body is None else T_world_body
        return coal.CollisionObject(self.bvh, coal_transform(T))


def collide(
    a: MeshBody,
    T_world_a: ArrayLike,
    b: MeshBody,
    T_world_b: ArrayLike,
    margin_m: float = 0.0,
) -> bool:
    """True when the surfaces of ``a`` and ``b`` come closer than ``margin_m`` (m) or intersect."""
    req = coal.CollisionRequest()
    req.security_margin = float(margin_m)
    res = coal.CollisionResult()
    return bool(coal.collide(a.placed(T_world_a), b.placed(T_world_b), req, res) > 0)


def distance(a: MeshBody, T_world_a: ArrayLike, b: MeshBody, T_world_b: ArrayLike) -> float:
    """Smallest distance (m) between the surfaces of ``a`` and ``b``; <= 0 when they intersect."""
    req = coal.DistanceRequest()
    res = coal.DistanceResult()
    return float(coal.distance(a.placed(T_world_a), b.placed(T_world_b), req, res))


def spheres_collide(body: MeshBody, T_world_body: ArrayLike, centres: ArrayLike, radius_m: float) -> bool:
    """True when some sphere of ``radius_m`` about ``centres`` (M, 3, world frame) touches ``body``'s
    surface."""
    obj = body.placed(T_world_body)
    sphere = coal.Sphere(float(radius_m))
    req = coal.CollisionRequest()
    for c in np.asarray(centres, dtype=np.float64).reshape(-1, 3):
        res = coal.CollisionResult()
        placed = coal.CollisionObject(sphere, coal.Transform3s(np.eye(3), np.ascontiguousarray(c)))
        if coal.collide(obj, placed, req, res) > 0:
            return True
    return False
