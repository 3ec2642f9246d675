"""Compiled per-view level-of-detail selection (numba; optional): :func:`select_rows` is
:func:`services.rendering.splat_lod.select_lod`'s cell test and level choice as one loop over the
selection cells, returning the rows to copy. Same formulas, in float64, as the torch functions
``lod_level_per_cell`` and ``cells_in_view`` (their docstrings give the reasoning); ~10 tensor
operations over every cell cost 2-3 ms per view there (31k cells, the demo house), this ~0.2 ms.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba

    _njit = numba.njit(cache=True, nogil=True)
except ImportError:  # pragma: no cover - numba is a pinned dependency

    def _njit(f):
        return f


@_njit
def _select_rows(
    cell_lo: np.ndarray,  # (C, 3) float64 world-frame min corners
    cell_m: float,
    cell_sigma: np.ndarray,  # (C,) float64
    eye: np.ndarray,  # (3,) camera centre, world
    footprint_per_m: float,  # pixels / max(fx, fy)
    edges: np.ndarray,  # (L,) increasing voxel edges, edges[0] = 0
    R: np.ndarray,  # (3, 3) camera-from-world rotation
    t: np.ndarray,  # (3,)
    planes: np.ndarray,  # (4, 3) image-edge half-space normals (camera frame)
    reach_per_sigma: float,
    near: float,
    far: float,
    cell_start: np.ndarray,  # (L, C + 1) int64 rows of each cell per level, before the level offset
    level_offset: np.ndarray,  # (L,) int64 first row of each level in the flat arrays
) -> np.ndarray:
    C = cell_lo.shape[0]
    L = edges.shape[0]
    half = 0.5 * cell_m
    rho = half * math.sqrt(3.0) + 1e-6
    norms = np.empty(4)
    for p in range(4):
        norms[p] = math.sqrt(planes[p, 0] ** 2 + planes[p, 1] ** 2 + planes[p, 2] ** 2)
    level = np.full(C, -1, dtype=np.int64)
    total = 0
    for c in range(C):
        x0, y0, z0 = cell_lo[c, 0] + half, cell_lo[c, 1] + half, cell_lo[c, 2] + half
        cx = R[0, 0] * x0 + R[0, 1] * y0 + R[0, 2] * z0 + t[0]
        cy = R[1, 0] * x0 + R[1, 1] * y0 + R[1, 2] * z0 + t[1]
        cz = R[2, 0] * x0 + R[2, 1] * y0 + R[2, 2] * z0 + t[2]
        if not (cz + rho > near and cz - rho < far):
            continue
        reach = reach_per_sigma * cell_sigma[c]
        inside = True
        for p in range(4):
            best = planes[p, 0] * cx + planes[p, 1] * cy + planes[p, 2] * cz + rho * norms[p]
            if best + reach < 0.0:
                inside = False
                break
        if not inside:
            continue
        d2 = 0.0
        for a in range(3):
            lo = cell_lo[c, a]
            nearest = min(max(eye[a], lo), lo + cell_m)
            d2 += (nearest - eye[a]) ** 2
        footprint = footprint_per_m * math.sqrt(d2)
        k = 0
        while k + 1 < L and edges[k + 1] <= footprint:
            k += 1
        level[c] = k
        total += cell_start[k, c + 1] - cell_start[k, c]
    rows = np.empty(total, dtype=np.int64)
    n = 0
    for k in range(L):  # level by level, cells in order: the order of the torch selection
        for c in range(C):
            if level[c] != k:
                continue
            for r in range(cell_start[k, c], cell_start[k, c + 1]):
                rows[n] = level_offset[k] + r
                n += 1
    return rows


def select_rows(
    cell_lo: np.ndarray,
    cell_m: float,
    cell_sigma: np.ndarray,
    eye: np.ndarray,
    footprint_per_m: float,
    edges: np.ndarray,
    T_cam_world: np.ndarray,
    planes: np.ndarray,
    reach_per_sigma: float,
    near: float,
    far: float,
    cell_start: np.ndarray,
    level_offset: np.ndarray,
) -> np.ndarray:
    """Rows (into the levels concatenated in order) of the Gaussians one view selects (module
    docstring)."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    return np.asarray(
        _select_rows(
            np.ascontiguousarray(cell_lo, dtype=np.float64),
            float(cell_m),
            np.ascontiguousarray(cell_sigma, dtype=np.float64),
            np.ascontiguousarray(eye, dtype=np.float64),
            float(footprint_per_m),
            np.ascontiguousarray(edges, dtype=np.float64),
            np.ascontiguousarray(T[:3, :3]),
            np.ascontiguousarray(T[:3, 3]),
            np.ascontiguousarray(planes, dtype=np.float64),
            float(reach_per_sigma),
            float(near),
            float(far),
            np.ascontiguousarray(cell_start, dtype=np.int64),
            np.ascontiguousarray(level_offset, dtype=np.int64),
        )
    )
