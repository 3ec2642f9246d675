"""A 2-D occupancy / clearance map of a scene mesh for base navigation (paper appendix, Navigation).

World frame: z up, metres. The grid lies in the world xy plane: cell ``(row, col)`` covers
``x in origin_x + [col, col + 1) * resolution`` and ``y in origin_y + [row, row + 1) * resolution``
(row = y index, col = x index). A cell is *blocked* when an obstacle's xy shadow touches it or,
by default, when no floor was observed there (the source scene is a partial TSDF reconstruction,
and unknown space is not driven through).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

# Candidate (triangle, cell) pairs tested per numpy batch: bounds memory to a few tens of MB.
_BATCH_CANDIDATES = 1 << 20
# Relative slack of the triangle/cell tests, so that touching counts and float noise does not flicker.
_EPS = 1e-6
# Floor triangles are near-horizontal: |n_z| of the unit normal above this.
_FLOOR_NORMAL_Z = 0.9


class PlanningInputError(ValueError):
    """A planning input (mesh, grid parameters, start/goal) the user must fix."""


@dataclass(frozen=True)
class OccupancyGrid2D:
    """Occupancy and clearance of the world xy plane for a round base.

    ``origin_xy`` is the world xy of cell (0, 0)'s lower-left corner; arrays are (H, W) with
    row = y index and col = x index. ``clearance_m`` is the Euclidean distance (m) from each cell
    centre to the nearest blocked cell centre (blocked = occupied or, if the floor was required,
    not known floor); the space outside the grid counts as blocked, so no cell's clearance reaches
    past the map edge. Blocked cells have clearance 0.
    """

    origin_xy: tuple[float, float]
    resolution_m: float
    occupied: BoolArray
    known_floor: BoolArray
    clearance_m: FloatArray
    # per radius: the 8-connected components of the cells free at that radius (see :meth:`connected`)
    _components: dict[float, IntArray] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.occupied.shape
        return int(h), int(w)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """World ``(xmin, ymin, xmax, ymax)`` covered by the grid."""
        h, w = self.shape
        x0, y0 = self.origin_xy
        return (x0, y0, x0 + w * self.resolution_m, y0 + h * self.resolution_m)

    def cell_of(self, xy: NDArray[np.floating]) -> IntArray:
        """(N, 2) integer ``(row, col)`` of world points ``xy`` (N, 2); may lie outside the grid."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((p[:, 0] - self.origin_xy[0]) / self.resolution_m)
        row = np.floor((p[:, 1] - self.origin_xy[1]) / self.resolution_m)
        return np.column_stack([row, col]).astype(np.int64)

    def contains(self, rc: IntArray) -> BoolArray:
        """(N,) whether the cells ``rc`` (N, 2) ``(row, col)`` lie inside the grid."""
        rc = np.asarray(rc).reshape(-1, 2)
        h, w = self.shape
        return np.asarray((rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w))

    def centre_of(self, rc: IntArray) -> FloatArray:
        """(N, 2) world xy of the centres of cells ``rc`` (N, 2) ``(row, col)``."""
        rc = np.asarray(rc).reshape(-1, 2)
        return np.column_stack(
            [
                self.origin_xy[0] + (rc[:, 1] + 0.5) * self.resolution_m,
                self.origin_xy[1] + (rc[:, 0] + 0.5) * self.resolution_m,
            ]
        )

    def clearance_at(self, xy: NDArray[np.floating]) -> FloatArray:
        """(N,) clearance (m) of the cells holding world points ``xy`` (N, 2); 0.0 outside the grid."""
        # cell_of / contains inlined: this is the planners' innermost test
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((p[:, 0] - self.origin_xy[0]) / self.resolution_m).astype(np.int64)
        row = np.floor((p[:, 1] - self.origin_xy[1]) / self.resolution_m).astype(np.int64)
        h, w = self.clearance_m.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        if inside.all():
            return np.asarray(self.clearance_m[row, col], dtype=np.float64)
        out = np.zeros(len(p))
        out[inside] = self.clearance_m[row[inside], col[inside]]
        return out

    def free(self, xy: NDArray[np.floating], radius_m: float) -> BoolArray:
        """(N,) whether a disc of ``radius_m`` centred at each world point ``xy`` (N, 2) is clear."""
        return self.clearance_at(xy) >= radius_m

    def connected(self, a_xy: NDArray[np.floating], b_xy: NDArray[np.floating], radius_m: float) -> bool:
        """Whether world points a and b lie in one 8-connected component of the cells :meth:`free` at
        ``radius_m``. Points sampled at most half a cell apart lie in the same or 8-neighbouring cells, so
        no path checked that densely (:meth:`segment_free`, the base planner's motion checks) joins two
        components: False rules every such path out. Components are labelled once per radius."""
        labels = self._components.get(radius_m)
        if labels is None:
            labels, _ = ndimage.label(self.clearance_m >= radius_m, structure=np.ones((3, 3), dtype=bool))
            self._components[radius_m] = labels
        rc = self.cell_of(np.stack([np.asarray(a_xy, dtype=np.float64), np.asarray(b_xy, dtype=np.float64)]))
        if not self.contains(rc).all():
            return False
        la, lb = labels[rc[:, 0], rc[:, 1]]
        return bool(la != 0 and la == lb)

    def segment_free(self, a_xy: NDArray[np.floating], b_xy: NDArray[np.floating], radius_m: float) -> bool:
        """Whether the straight world-xy segment a -> b is :meth:`free`, sampled every resolution / 2."""
        a = np.asarray(a_xy, dtype=np.float64).reshape(2)
        b = np.asarray(b_xy, dtype=np.float64).reshape(2)
        n = max(2, math.ceil(float(np.linalg.norm(b - a)) / (0.5 * self.resolution_m)) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.free(a + s * (b - a), radius_m)))


def _triangle_cells(tri_xy: FloatArray, res: float, shape: tuple[int, int], conservative: bool) -> BoolArray:
    """Rasterise triangles given in grid-relative xy (M, 3, 2) into an (H, W) mask.

    ``conservative``: mark every cell whose square touches the triangle (separating-axis test on
    x, y and the three edge normals; a vertical triangle projects to a segment and still marks the
    cells it crosses). Otherwise mark cells whose centre lies in the triangle (intersection of the
    three edge slabs). Each triangle only visits the cells of its bounding box, in numpy batches.
    """
    h, w = shape
    out = np.zeros(shape, dtype=bool)
    if len(tri_xy) == 0:
        return out
    lo = tri_xy.min(axis=1) / res
    hi = tri_xy.max(axis=1) / res
    if conservative:
        c0 = np.floor(lo - _EPS)
        c1 = np.floor(hi + _EPS)
    else:
        c0 = np.ceil(lo - 0.5 - _EPS)
        c1 = np.floor(hi - 0.5 + _EPS)
    c0 = np.clip(c0, 0, [w - 1, h - 1]).astype(np.int64)
    c1 = np.clip(c1, 0, [w - 1, h - 1]).astype(np.int64)
    keep = np.all(c1 >= c0, axis=1)
    tri_xy, c0, c1 = tri_xy[keep], c0[keep], c1[keep]
    if len(tri_xy) == 0:
        return out
    nx = c1[:, 0] - c0[:, 0] + 1
    counts = nx * (c1[:, 1] - c0[:, 1] + 1)

    # Per triangle and edge k: normal n_k, the triangle's projection interval [lo_k, hi_k] on n_k, and
    # the slack (half the cell's projected width when conservative, plus float tolerance).
    edges = np.roll(tri_xy, -1, axis=1) - tri_xy
    normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (M, 3, 2)
    p_edge = np.einsum("mkd,mkd->mk", normals, tri_xy)
    p_opp = np.einsum("mkd,mkd->mk", normals, np.roll(tri_xy, 1, axis=1))
    slack = _EPS * res * np.linalg.norm(normals, axis=-1)
    if conservative:
        slack = slack + 0.5 * res * np.abs(normals).sum(axis=-1)
    lo_k = np.minimum(p_edge, p_opp) - slack
    hi_k = np.maximum(p_edge, p_opp) + slack

    ends = np.cumsum(counts)
    starts = ends - counts
    first = 0
    while first < len(counts):
        # Triangles [first, last) whose candidates fit one batch (at least one triangle per batch).
        last = max(first + 1, int(np.searchsorted(ends, starts[first] + _BATCH_CANDIDATES, side="right")))
        idx = np.arange(first, last)
        tri = np.repeat(idx, counts[idx])
        local = np.arange(len(tri)) - np.repeat(starts[idx] - starts[first], counts[idx])
        col = c0[tri, 0] + local % nx[tri]
        row = c0[tri, 1] + local // nx[tri]
        cx = (col + 0.5) * res
        cy = (row + 0.5) * res
        ok = np.ones(len(tri), dtype=bool)
        for k in range(3):
            d = cx * normals[tri, k, 0] + cy * normals[tri, k, 1]
            ok &= (d >= lo_k[tri, k]) & (d <= hi_k[tri, k])
        out[row[ok], col[ok]] = True
        first = last
    return out


def occupancy_from_mesh(
    vertices: NDArray[np.floating],
    faces: NDArray[np.integer],
    *,
    resolution_m: float = 0.05,
    z_min_m: float = 0.05,
    z_max_m: float = 1.8,
    floor_z_m: float = 0.0,
    floor_tol_m: float = 0.04,
    require_floor: bool = True,
    padding_m: float = 0.5,
) -> OccupancyGrid2D:
    """Occupancy grid of a triangle mesh (world frame, z up, metres) for a base driving on the floor.

    Heights ``z_min_m``, ``z_max_m`` and ``floor_tol_m`` are measured above the floor plane
    ``z = floor_z_m`` (with the default floor at z = 0 they are world z). A triangle with any part
    in the band [z_min, z_max] is an obstacle: its whole xy projection is marked, conservatively
    (every cell it touches). Floor cells are those whose centre lies under a near-horizontal
    triangle (|unit normal z| > 0.9, either winding) with all vertices within ``floor_tol_m`` of the
    floor; holes narrower than 3 cells are closed so a noisy reconstructed floor stays drivable.
    With ``require_floor`` a cell without floor is blocked. Grid: the mesh's xy bounds plus
    ``padding_m`` on each side.

    Limitation: only the in-band surface is marked, so a solid whose top is above z_max (a tall
    cabinet) blocks its outline but not its interior; from outside it is equally impassable, and
    in a reconstruction the floor under it is unobserved, hence blocked with ``require_floor``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise PlanningInputError(f"vertices must be a non-empty (N, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise PlanningInputError(
            f"faces must be a non-empty (M, 3) array of vertex indices, got shape {f.shape}"
        )
    if not np.issubdtype(f.dtype, np.integer):
        raise PlanningInputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise PlanningInputError(f"faces index vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    if not np.all(np.isfinite(v)):
        raise PlanningInputError("vertices contain NaN or infinite coordinates")
    if not (resolution_m > 0 and padding_m >= 0 and floor_tol_m >= 0):
        raise PlanningInputError(
            f"need resolution_m > 0, padding_m >= 0, floor_tol_m >= 0; got {resolution_m}, {padding_m}, "
            f"{floor_tol_m}"
        )
    if not floor_tol_m < z_min_m < z_max_m:
        raise PlanningInputError(
            f"need floor_tol_m < z_min_m < z_max_m (else the floor itself is an obstacle); got "
            f"{floor_tol_m}, {z_min_m}, {z_max_m}"
        )

    tri = v[f]  # (M, 3, 3)
    xy_min = v[:, :2].min(axis=0) - padding_m
    xy_max = v[:, :2].max(axis=0) + padding_m
    w, h = (int(max(1, math.ceil(float(e) / resolution_m))) for e in (xy_max - xy_min))
    if h * w > 50_000_000:
        raise PlanningInputError(
            f"grid of {h}x{w} cells is too large: raise resolution_m or crop the mesh to the navigated area"
        )
    tri_xy = tri[:, :, :2] - xy_min  # grid-relative: keeps the edge tests well conditioned
    z = tri[:, :, 2] - floor_z_m

    in_band = (z.min(axis=1) <= z_max_m) & (z.max(axis=1) >= z_min_m)
    occupied = _triangle_cells(tri_xy[in_band], resolution_m, (h, w), conservative=True)

    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n_len = np.linalg.norm(n, axis=1)
    horizontal = np.abs(n[:, 2]) > _FLOOR_NORMAL_Z * np.maximum(n_len, 1e-300)
    at_floor = np.all(np.abs(z) <= floor_tol_m, axis=1)
    floor = _triangle_cells(tri_xy[horizontal & at_floor & (n_len > 0)], resolution_m, (h, w), False)
    # Close holes < 3 cells; padded so the closing's erosion does not eat floor at the map edge.
    closed = ndimage.binary_closing(np.pad(floor, 2), structure=np.ones((3, 3), dtype=bool))[2:-2, 2:-2]
    known_floor = floor | closed

    blocked = (occupied | ~known_floor) if require_floor else occupied
    return OccupancyGrid2D(
        origin_xy=(float(xy_min[0]), float(xy_min[1])),
        resolution_m=float(resolution_m),
        occupied=occupied,
        known_floor=known_floor,
        clearance_m=_clearance(blocked, resolution_m),
    )


def _clearance(blocked: BoolArray, resolution_m: float) -> FloatArray:
    # Outside the grid counts as blocked: a one-cell ring of blocked cells around the map.
    ring = np.pad(~blocked, 1, constant_values=False)
    return np.asarray(ndimage.distance_transform_edt(ring)[1:-1, 1:-1] * resolution_m, dtype=np.float64)


def with_known_floor(grid: OccupancyGrid2D, xy: NDArray[np.floating], radius_m: float) -> OccupancyGrid2D:
    """``grid`` with the floor within ``radius_m`` of the world points ``xy`` (N, 2) known (e.g. where the
    demo's robot drove: its own body hid that floor from its cameras); occupied cells stay occupied."""
    mark = np.zeros(grid.shape, dtype=bool)
    rc = grid.cell_of(xy)
    inside = grid.contains(rc)
    mark[rc[inside, 0], rc[inside, 1]] = True
    near = ndimage.distance_transform_edt(~mark) * grid.resolution_m <= radius_m
    known = grid.known_floor | near
    return OccupancyGrid2D(
        grid.origin_xy,
        grid.resolution_m,
        grid.occupied,
        known,
        _clearance(grid.occupied | ~known, grid.resolution_m),
    )


def with_obstacles(
    grid: OccupancyGrid2D,
    footprints: Sequence[NDArray[np.floating]],
    band_m: tuple[float, float] = (0.05, 1.8),
) -> OccupancyGrid2D:
    """``grid`` with more obstacles: each of ``footprints`` is a point set (N, 3) in the world frame (an
    object's mesh vertices at its pose); its points within the height band ``band_m`` (above z = 0, as
    :func:`occupancy_from_mesh`'s) mark the cells their xy convex hull touches (conservatively: cell
    centres within half a cell diagonal of the hull). Used for the objects a trajectory moves around
    (the relocated bin on the floor), which the scene mesh's grid does not hold."""
    occupied = grid.occupied.copy()
    res = grid.resolution_m
    half_diag = 0.5 * math.sqrt(2.0) * res
    for pts in footprints:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        p = p[(p[:, 2] >= band_m[0]) & (p[:, 2] <= band_m[1])][:, :2]
        if len(p) == 0:
            continue
        hull = _convex_hull_2d(p)
        lo = grid.cell_of((hull.min(axis=0) - res)[None])[0]
        hi = grid.cell_of((hull.max(axis=0) + res)[None])[0]
        h, w = grid.shape
        r0, c0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        r1, c1 = min(int(hi[0]), h - 1), min(int(hi[1]), w - 1)
        if r0 > r1 or c0 > c1:
            continue
        rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
        rc = np.column_stack([rr.ravel(), cc.ravel()])
        inside = _polygon_distance(grid.centre_of(rc), hull) <= half_diag
        occupied[rc[inside, 0], rc[inside, 1]] = True
    return OccupancyGrid2D(
        grid.origin_xy,
        res,
        occupied,
        grid.known_floor,
        _clearance(occupied | ~grid.known_floor, res),
    )


def _convex_hull_2d(p: FloatArray) -> FloatArray:
    """Counter-clockwise hull vertices (K, 2) of points (N, 2) (monotone chain; K = 1 or 2 for degenerate
    sets)."""
    pts = np.unique(np.round(p, 9), axis=0)
    if len(pts) <= 2:
        return pts
    if len(pts) > 64:  # the chain below on qhull's hull vertices only: the same hull (up to vertices of a
        # numerically flat sliver, which qhull merges), in the same order
        with contextlib.suppress(QhullError):  # collinear: the chain handles it
            pts = pts[np.sort(ConvexHull(pts).vertices)]

    def cross(o: FloatArray, a: FloatArray, b: FloatArray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[FloatArray] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[FloatArray] = []
    for q in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.asarray(lower[:-1] + upper[:-1])


def _polygon_distance(xy: FloatArray, hull: FloatArray) -> FloatArray:
    """(N,) distance of points ``xy`` (N, 2) to a convex polygon (K, 2), counter-clockwise; 0 inside."""
    if len(hull) == 1:
        return np.asarray(np.linalg.norm(xy - hull[0], axis=1))
    a = hull
    b = np.roll(hull, -1, axis=0)
    ab = b - a  # (K, 2)
    ap = xy[:, None, :] - a[None]  # (N, K, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0.0, 1.0)
    d_edge = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
    if len(hull) < 3:
        return np.asarray(d_edge)
    inside = ((ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]) >= 0).all(axis=1)
    return np.where(inside, 0.0, d_edge)
