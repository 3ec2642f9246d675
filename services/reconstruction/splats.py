"""3D Gaussian splats seeded on a fused, coloured surface mesh.

Each Gaussian is a flat disc lying on the surface: area-uniform random positions on the triangles,
the Gaussian's local z axis along the face normal, in-plane standard deviation proportional to the
mean sample spacing, a thin normal axis. Colours come from the recorded views where the sample is seen
(sharper than the mesh's per-vertex colours, which are averaged over a whole voxel) and fall back to
the mesh's vertex colours elsewhere.

Frames: everything is in the mesh's frame (``world``: z up, metres). Views carry ``T_world_cam`` in the
OpenCV optical convention (x right, y down, z forward) and 3x3 pinhole ``K`` (OpenCV, pixel centres
at integer coordinates). Quaternions are (w, x, y, z), world <- Gaussian, as in the 3DGS PLY layout
(:mod:`services.rendering.splat_ply`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from services.reconstruction.views import View

FloatArray = NDArray[np.float64]


class SurfaceSamples(NamedTuple):
    face: NDArray[np.int64]  # (n,) sampled triangle
    bary: FloatArray  # (n, 3) barycentric coordinates in that triangle
    xyz: FloatArray  # (n, 3) positions
    normal: FloatArray  # (n, 3) unit face normals
    quat_wxyz: FloatArray  # (n, 4) disc orientation: local x along an edge, local z along the normal


def surface_samples(
    vertices: FloatArray, faces: NDArray[np.integer], per_m2: float, rng: np.random.Generator
) -> SurfaceSamples:
    """``round(area * per_m2)`` (at least 1) area-uniform samples on a triangle mesh (any frame).

    Degenerate (zero-area) triangles are never drawn. Raises :class:`ValueError` for a mesh without area.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    if not np.isfinite(double_area).all() or double_area.sum() <= 0:
        raise ValueError("the mesh has no surface area to sample splats on")
    n = max(1, int(round(float(double_area.sum()) / 2 * per_m2)))
    face = rng.choice(len(tri), size=n, p=double_area / double_area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    xyz = np.einsum("nk,nkd->nd", bary, tri[face])
    normal = cross[face] / double_area[face][:, None]
    t1 = tri[face, 1] - tri[face, 0]
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normal, t1)
    quat = Rotation.from_matrix(np.stack([t1, t2, normal], axis=2)).as_quat(scalar_first=True)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return SurfaceSamples(face, bary, xyz, normal, quat)


def disc_scales(n: int, spacing_m: float, sigma_per_spacing: float, thin_ratio: float) -> FloatArray:
    """Per-axis standard deviations (n, 3) of disc Gaussians ``spacing_m`` apart on average."""
    sigma = sigma_per_spacing * spacing_m
    return np.tile([sigma, sigma, sigma * thin_ratio], (n, 1))


def colour_from_views(
    xyz: FloatArray, normal: FloatArray, views: Sequence[View], depth_tol_m: float = 0.03
) -> tuple[FloatArray, NDArray[np.int32]]:
    """Colours (n, 3) in [0, 1] of surface points seen in ``views``, and how many views saw each.

    A point is seen by a view when it projects inside the image onto a scene pixel (not ignored) whose
    depth agrees with the point's within ``depth_tol_m`` and its face points towards the camera. Its
    colour is the mean over those views weighted by the facing cosine over the squared distance (a
    frontal, near view sees the finest detail). Unseen points get colour 0 and count 0.
    """
    n = len(xyz)
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    count = np.zeros(n, dtype=np.int32)
    for v in views:
        T_cam_world = np.linalg.inv(v.T_world_cam)
        p_cam = xyz @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = p_cam[:, 2]
        front = z > 1e-3
        uv = (p_cam[:, :2] / np.where(front, z, 1.0)[:, None]) * np.diag(v.K)[:2] + v.K[:2, 2]
        u, w = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, wd = v.depth.shape
        inside = front & (u >= 0) & (u < wd) & (w >= 0) & (w < h)
        idx = np.flatnonzero(inside)
        d = v.depth[w[idx], u[idx]]
        ok = (d > 0) & (np.abs(d - z[idx]) < depth_tol_m) & ~v.ignore[w[idx], u[idx]]
        ray = xyz[idx] - v.T_world_cam[:3, 3]
        dist2 = np.einsum("ij,ij->i", ray, ray)
        cos = -np.einsum("ij,ij->i", ray, normal[idx]) / np.sqrt(dist2)
        # a mesh from marching cubes may wind either way on thin parts: accept both faces
        cos = np.abs(cos)
        ok &= cos > 0.2
        idx, cos, dist2 = idx[ok], cos[ok], dist2[ok]
        weight = cos / np.maximum(dist2, 1e-4)
        acc[idx] += weight[:, None] * v.rgb[w[idx], u[idx]].astype(np.float64) / 255.0
        wsum[idx] += weight
        count[idx] += 1
    rgb = np.where(wsum[:, None] > 0, acc / np.maximum(wsum, 1e-12)[:, None], 0.0)
    return rgb, count


@dataclass(frozen=True)
class SplatSeedConfig:
    spacing_m: float = 0.01  # mean distance between neighbouring Gaussians
    sigma_per_spacing: float = 0.75  # in-plane standard deviation / spacing: neighbours overlap
    thin_ratio: float = 0.05  # normal-axis / in-plane standard deviation
    opacity: float = 0.97
    depth_tol_m: float = 0.04  # a view sees a sample when its depth agrees this well
    seed: int = 0


@dataclass
class SeededSplats:
    """Gaussians ready for :func:`services.rendering.splat_ply.write_splats_ply` (world frame)."""

    xyz: FloatArray
    normals: FloatArray
    rgb: FloatArray  # [0, 1]
    opacity: FloatArray
    scales: FloatArray  # standard deviations, metres
    quat_wxyz: FloatArray
    seen: NDArray[np.int32]  # views that coloured each Gaussian (0: mesh vertex colour)
    # per Gaussian: 0 observed, else how it was completed (services.reconstruction.completion); None = all
    # observed
    provenance: NDArray[np.uint8] | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    def provenance_or_observed(self) -> NDArray[np.uint8]:
        return np.zeros(len(self.xyz), dtype=np.uint8) if self.provenance is None else self.provenance


def seed_splats(
    mesh: trimesh.Trimesh, views: Sequence[View], cfg: SplatSeedConfig | None = None
) -> SeededSplats:
    """Disc Gaussians on ``mesh`` (world frame), coloured from ``views`` (see :func:`colour_from_views`)
    where seen and from the mesh's interpolated vertex colours elsewhere."""
    cfg = cfg or SplatSeedConfig()
    rng = np.random.default_rng([cfg.seed, 0x5EED])
    samples = surface_samples(mesh.vertices, mesh.faces, 1.0 / cfg.spacing_m**2, rng)
    rgb, seen = colour_from_views(samples.xyz, samples.normal, views, cfg.depth_tol_m)
    unseen = seen == 0
    if unseen.any():
        vc = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0  # type: ignore[union-attr]
        corners = vc[mesh.faces[samples.face[unseen]]]
        rgb[unseen] = np.einsum("nk,nkc->nc", samples.bary[unseen], corners)
    n = len(samples.xyz)
    return SeededSplats(
        xyz=samples.xyz,
        normals=samples.normal,
        rgb=np.clip(rgb, 0.0, 1.0),
        opacity=np.full(n, cfg.opacity),
        scales=disc_scales(n, cfg.spacing_m, cfg.sigma_per_spacing, cfg.thin_ratio),
        quat_wxyz=samples.quat_wxyz,
        seen=seen,
    )
