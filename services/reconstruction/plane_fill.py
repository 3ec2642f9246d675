"""Filling unobserved parts of one plane: a texture raster of the observed splats on it, colour
synthesized into the cells to fill, and splats + mesh cells made there.

Method: a :class:`Plane` has an origin and two in-plane unit axes ``u, v`` (normal ``n = u x v``, towards
free space). Observed splats within ``on_plane_m`` of the plane are binned into a raster of ``cell_m``
cells in plane coordinates ``(s, t)``; each cell with a splat is *known* and holds their mean colour. The
caller says which cells to fill; an :class:`Inpainter` colours them from the known cells:

* :class:`TeleaInpainter` (default): OpenCV's fast-marching inpainting (Telea 2004), which propagates
  the colours at the hole's border inwards -- smooth, exact at the seam, no texture in large holes;
* :class:`ExemplarInpainter`: exemplar synthesis -- blocks of known texture copied into the hole
  (random fully known windows of the same plane), each block's mean shifted to the Telea result there,
  so it keeps the texture's grain and the smooth shading of the seam.

An external (e.g. generative) inpainting service plugs in through the :class:`Inpainter` protocol.

Frames: everything in the world frame of the splats (``odom`` for the source scene: z up, metres).

Failure modes: a plane with no known cell cannot be coloured from itself (the caller passes a fallback
colour); surfaces within ``on_plane_m`` of the plane but not on it (a box standing on the floor, its
bottom rim) lend it their colour; the raster is rectangular, so a plane's extent is a rectangle in
``(s, t)`` intersected with the caller's mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ImageU8 = NDArray[np.uint8]


@dataclass(frozen=True)
class Plane:
    """``p(s, t) = origin + s u + t v``; ``u``, ``v`` orthonormal, ``normal = u x v`` towards free space."""

    origin: FloatArray
    u: FloatArray
    v: FloatArray

    @property
    def normal(self) -> FloatArray:
        return np.asarray(np.cross(self.u, self.v))

    def coords(self, p: FloatArray) -> FloatArray:
        """``(s, t, distance along the normal)`` (N, 3) of world points ``p`` (N, 3)."""
        d = np.asarray(p, dtype=np.float64) - self.origin
        return np.stack([d @ self.u, d @ self.v, d @ self.normal], axis=1)

    def points(self, s: FloatArray, t: FloatArray) -> FloatArray:
        return np.asarray(self.origin + np.outer(s, self.u) + np.outer(t, self.v))


@dataclass(frozen=True)
class Raster:
    """A ``cell_m`` grid over ``s in [s0, s0 + w cell)``, ``t in [t0, t0 + h cell)`` of a plane; row = t."""

    plane: Plane
    s0: float
    t0: float
    cell_m: float
    width: int
    height: int

    def centres(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> FloatArray:
        s = np.asarray(self.s0 + (cols + 0.5) * self.cell_m, dtype=np.float64)
        t = np.asarray(self.t0 + (rows + 0.5) * self.cell_m, dtype=np.float64)
        return self.plane.points(s, t)


def raster_over(
    plane: Plane, s_range: tuple[float, float], t_range: tuple[float, float], cell_m: float
) -> Raster:
    w = max(1, int(np.ceil((s_range[1] - s_range[0]) / cell_m)))
    h = max(1, int(np.ceil((t_range[1] - t_range[0]) / cell_m)))
    return Raster(plane, float(s_range[0]), float(t_range[0]), float(cell_m), w, h)


def observed_texture(
    raster: Raster, xyz: FloatArray, rgb: FloatArray, on_plane_m: float
) -> tuple[ImageU8, BoolArray]:
    """The mean colour (H, W, 3 uint8) of the splats ``xyz`` (N, 3; colours (N, 3) in [0, 1]) within
    ``on_plane_m`` of the plane in each cell, and which cells have one (H, W)."""
    c = raster.plane.coords(xyz)
    col = np.floor((c[:, 0] - raster.s0) / raster.cell_m).astype(np.int64)
    row = np.floor((c[:, 1] - raster.t0) / raster.cell_m).astype(np.int64)
    ok = (
        (np.abs(c[:, 2]) < on_plane_m)
        & (col >= 0)
        & (col < raster.width)
        & (row >= 0)
        & (row < raster.height)
    )
    idx = row[ok] * raster.width + col[ok]
    n = raster.width * raster.height
    count = np.bincount(idx, minlength=n).astype(np.float64)
    tex = np.zeros((n, 3))
    for ch in range(3):
        tex[:, ch] = np.bincount(idx, weights=rgb[ok, ch], minlength=n)
    known = count > 0
    tex[known] /= count[known, None]
    img = np.clip(np.rint(tex * 255.0), 0, 255).astype(np.uint8).reshape(raster.height, raster.width, 3)
    return img, known.reshape(raster.height, raster.width)


class Inpainter(Protocol):
    """Colours the unknown pixels of a texture from its known ones (a generative service may stand in)."""

    @property
    def name(self) -> str: ...

    def inpaint(self, texture: ImageU8, known: BoolArray) -> ImageU8:
        """``texture`` (H, W, 3 uint8) with every pixel where ``known`` is False filled."""
        ...


@dataclass(frozen=True)
class TeleaInpainter:
    radius_px: int = 5
    name: str = "telea"

    def inpaint(self, texture: ImageU8, known: BoolArray) -> ImageU8:
        if known.all() or not known.any():
            return texture.copy()
        mask = (~known).astype(np.uint8)
        return np.asarray(cv2.inpaint(texture, mask, self.radius_px, cv2.INPAINT_TELEA), dtype=np.uint8)


@dataclass(frozen=True)
class ExemplarInpainter:
    """Blocks of ``block_px`` copied from random fully known windows of the texture, shifted to the smooth
    :class:`TeleaInpainter` result's block mean (module docstring); Telea alone without such a window."""

    block_px: int = 8
    seed: int = 0
    name: str = "exemplar"

    def inpaint(self, texture: ImageU8, known: BoolArray) -> ImageU8:
        smooth = TeleaInpainter().inpaint(texture, known)
        b = self.block_px
        h, w = known.shape
        if h < b or w < b or known.all():
            return smooth
        # fully known windows: the integral image of the unknown mask is 0 over the window
        integ = cv2.integral((~known).astype(np.uint8))
        unknown_sum = integ[b:, b:] - integ[:-b, b:] - integ[b:, :-b] + integ[:-b, :-b]
        rows, cols = np.nonzero(unknown_sum == 0)
        if not len(rows):
            return smooth
        rng = np.random.default_rng(self.seed)
        out = smooth.astype(np.float64)
        src = texture.astype(np.float64)
        for r0 in range(0, h, b):
            for c0 in range(0, w, b):
                hole = ~known[r0 : r0 + b, c0 : c0 + b]
                if not hole.any():
                    continue
                bh, bw = hole.shape
                k = int(rng.integers(len(rows)))
                patch = src[rows[k] : rows[k] + bh, cols[k] : cols[k] + bw]
                target = out[r0 : r0 + bh, c0 : c0 + bw]
                shifted = patch - patch.mean(axis=(0, 1)) + target[hole].mean(axis=0)
                target[hole] = shifted[hole]
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


INPAINTERS: dict[str, type[TeleaInpainter] | type[ExemplarInpainter]] = {
    "telea": TeleaInpainter,
    "exemplar": ExemplarInpainter,
}


@dataclass
class PlaneFill:
    """Splats and a coarse mesh covering the filled cells of one plane."""

    xyz: FloatArray  # (n, 3) splat centres
    normals: FloatArray
    rgb: FloatArray  # (n, 3) in [0, 1]
    quat_wxyz: FloatArray
    mesh_vertices: FloatArray  # (V, 3)
    mesh_faces: NDArray[np.int64]  # (F, 3), wound so the normal points along the plane's
    mesh_colours: NDArray[np.uint8]  # (V, 4)


def plane_quaternion(plane: Plane) -> FloatArray:
    """(w, x, y, z) of the frame whose x, y, z are ``u, v, normal`` (a splat disc lying in the plane)."""
    R = np.stack([plane.u, plane.v, plane.normal], axis=1)
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return np.asarray(q / np.linalg.norm(q))


def fill_cells(raster: Raster, fill: BoolArray, colours: ImageU8, mesh_cell_px: int) -> PlaneFill:
    """Splats at the centres of the ``fill`` cells coloured from ``colours`` (H, W, 3), and mesh quads of
    ``mesh_cell_px`` x ``mesh_cell_px`` cells where at least half their cells are filled."""
    rows, cols = np.nonzero(fill)
    xyz = raster.centres(rows, cols)
    n = len(xyz)
    rgb = colours[rows, cols].astype(np.float64) / 255.0
    plane = raster.plane
    q = plane_quaternion(plane)
    m = max(1, int(mesh_cell_px))
    hh, ww = -(-raster.height // m), -(-raster.width // m)
    pad = np.zeros((hh * m, ww * m), dtype=bool)
    pad[: raster.height, : raster.width] = fill
    share = pad.reshape(hh, m, ww, m).mean(axis=(1, 3))
    qr, qc = np.nonzero(share >= 0.5)
    cimg = np.zeros((hh * m, ww * m, 3))
    cimg[: raster.height, : raster.width] = colours
    cmean = cimg.reshape(hh, m, ww, m, 3).sum(axis=(1, 3)) / np.maximum(share[..., None] * m * m, 1)
    step = raster.cell_m * m
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    s = raster.s0 + (qc[:, None] + corners[None, :, 0]) * step
    t = raster.t0 + (qr[:, None] + corners[None, :, 1]) * step
    verts = plane.points(s.ravel(), t.ravel())
    base = 4 * np.arange(len(qr))[:, None]
    # (s, t) counter-clockwise seen from +normal: the faces' normals point along the plane's normal
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.int64)
    vc = np.full((len(verts), 4), 255, dtype=np.uint8)
    vc[:, :3] = np.repeat(np.clip(np.rint(cmean[qr, qc]), 0, 255).astype(np.uint8), 4, axis=0)
    return PlaneFill(
        xyz=xyz,
        normals=np.tile(plane.normal, (n, 1)),
        rgb=rgb,
        quat_wxyz=np.tile(q, (n, 1)),
        mesh_vertices=verts,
        mesh_faces=faces,
        mesh_colours=vc,
    )
