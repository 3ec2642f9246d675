"""Forward-only front-to-back compositing of binned splats, compiled with numba (optional fast path).

The same per-pixel math as :func:`services.rendering.splat_raster._rasterize_tiles` (steps 6 of that
module's docstring): for each pixel of a tile, the tile's depth-sorted Gaussians in order,
``alpha = min(0.99, opacity exp(-q/2))`` skipped below 1/255, the pixel ends before a Gaussian that would
take its transmittance below 1e-4, weights ``alpha T`` accumulate colour, depth and coverage. Written as
plain loops it does what the vectorised torch version cannot: a pixel stops at its own early termination
and a Gaussian that misses it costs one quadratic form, ~10x less work per view at the policy
resolution. No gradients: refinement uses the torch path. Used by ``render_splats_torch`` when numba is
importable, autograd is off and the tensors are on the CPU; ``WANDA_SPLAT_NUMBA=0`` disables it.
"""

from __future__ import annotations

import math
import os

import numpy as np

from services.rendering.splat_rows_numba import LANES, composite_rows

try:  # optional: the torch path computes the same image
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _HAVE_NUMBA = False


def numba_enabled() -> bool:
    return _HAVE_NUMBA and os.environ.get("WANDA_SPLAT_NUMBA", "1") != "0"


def _composite_tiles(
    table: np.ndarray,  # (M, 11) float32/64: u, v, conic a, b, c, log opacity, r, g, b, z, 1
    starts: np.ndarray,  # (n_tiles,) int64 first pair of each tile
    counts: np.ndarray,  # (n_tiles,) int64 pairs of each tile
    pair_gauss: np.ndarray,  # (P,) int64 Gaussian of each pair (sorted by tile, then depth)
    n_tiles_x: int,
    tile: int,
    width: int,
    height: int,
    alpha_min: float,
    log_alpha_max: float,
    t_min: float,
) -> np.ndarray:
    log_alpha_min = math.log(alpha_min)
    out = np.zeros((height, width, 5), dtype=table.dtype)
    trans = np.empty(tile * tile, dtype=np.float64)
    acc = np.empty((tile * tile, 5), dtype=np.float64)
    for t in range(len(starts)):
        n = counts[t]
        if n == 0:
            continue
        s0 = starts[t]
        ox = (t % n_tiles_x) * tile
        oy = (t // n_tiles_x) * tile
        alive = 0
        for p in range(tile * tile):
            inside = ox + p % tile < width and oy + p // tile < height
            trans[p] = 1.0 if inside else 0.0  # 0 = finished (or outside the image)
            alive += 1 if inside else 0
            for f in range(5):
                acc[p, f] = 0.0
        for k in range(n):
            row = pair_gauss[s0 + k]
            u, v = table[row, 0], table[row, 1]
            a, b, c = table[row, 2], table[row, 3], table[row, 4]
            lo = table[row, 5]
            # the alpha >= 1/255 ellipse d^T conic d <= q_max and its exact bounding box
            q_max = 2.0 * (lo - log_alpha_min)
            det = a * c - b * b
            if q_max <= 0.0 or det <= 0.0:
                continue
            hx = math.sqrt(q_max * c / det)
            hy = math.sqrt(q_max * a / det)
            i0 = max(ox, int(math.ceil(u - hx)))
            i1 = min(ox + tile - 1, width - 1, int(math.floor(u + hx)))
            j0 = max(oy, int(math.ceil(v - hy)))
            j1 = min(oy + tile - 1, height - 1, int(math.floor(v + hy)))
            for j in range(j0, j1 + 1):
                dy = j - v
                for i in range(i0, i1 + 1):
                    p = (j - oy) * tile + (i - ox)
                    T = trans[p]
                    if T == 0.0:
                        continue
                    dx = i - u
                    power = lo - 0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
                    if power < log_alpha_min:
                        continue
                    if power > log_alpha_max:
                        power = log_alpha_max
                    alpha = math.exp(power)
                    if alpha < alpha_min:
                        continue
                    t_next = T * (1.0 - alpha)
                    if t_next < t_min:  # this Gaussian would end the pixel: it and all behind are dropped
                        trans[p] = 0.0
                        alive -= 1
                        continue
                    w = alpha * T
                    acc[p, 0] += w * table[row, 6]
                    acc[p, 1] += w * table[row, 7]
                    acc[p, 2] += w * table[row, 8]
                    acc[p, 3] += w * table[row, 9]
                    acc[p, 4] += w
                    trans[p] = t_next
            if alive == 0:
                break
        for p in range(tile * tile):
            i = ox + p % tile
            j = oy + p // tile
            if i < width and j < height:
                for f in range(5):
                    out[j, i, f] = acc[p, f]
    return out


# compiled on its first call (numba.njit is lazy), cached on disk by numba
_compiled = numba.njit(cache=True, nogil=True)(_composite_tiles) if _HAVE_NUMBA else None


def composite_tiles(
    table: np.ndarray,
    starts: np.ndarray,
    counts: np.ndarray,
    pair_gauss: np.ndarray,
    n_tiles_x: int,
    tile: int,
    width: int,
    height: int,
    alpha_min: float,
    log_alpha_max: float,
    t_min: float,
) -> np.ndarray:
    """(H, W, 5) sums of weights times ``(r, g, b, z, 1)`` per pixel (see the module docstring). A float32
    ``table`` with ``tile == splat_rows_numba.LANES`` goes to the lane-vectorised row compositor
    (:mod:`services.rendering.splat_rows_numba`, same rule, ~3x faster); otherwise this module's kernel
    (float64 accumulation)."""
    if _compiled is None:
        raise RuntimeError("numba is not installed")
    if tile == LANES and table.dtype == np.float32:
        return composite_rows(
            table, starts, counts, pair_gauss, n_tiles_x, width, height, alpha_min, log_alpha_max, t_min
        )
    return np.asarray(
        _compiled(
            np.ascontiguousarray(table),
            np.ascontiguousarray(starts, dtype=np.int64),
            np.ascontiguousarray(counts, dtype=np.int64),
            np.ascontiguousarray(pair_gauss, dtype=np.int64),
            int(n_tiles_x),
            int(tile),
            int(width),
            int(height),
            float(alpha_min),
            float(log_alpha_max),
            float(t_min),
        )
    )
