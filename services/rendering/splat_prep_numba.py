"""Forward-only projection, colour and tile binning of splats in one compiled pass (numba; optional).

Steps 1-5 of :mod:`services.rendering.splat_raster`'s docstring, with the same math as its torch functions
(``project_gaussians``, ``eval_sh`` + 0.5 clamped at 0, ``_bin_tiles`` with the exact ellipse-tile test),
written as plain loops over Gaussians: on the policy-size views that the render stage draws (10k-40k
splats after level-of-detail selection), the torch version spends its time in the fixed cost of ~100
small tensor operations, not in arithmetic. This pass computes in float64 and writes the compositor's
table in the scene's dtype; the Gaussians are sorted by depth once (a radix sort) and their tile pairs
scattered stably by tile, so every tile's list comes out depth-sorted without sorting pairs. The result feeds
:func:`services.rendering.splat_composite_numba.composite_tiles`. No gradients (refinement uses torch).
"""

from __future__ import annotations

import math

import numpy as np

from services.rendering.sh import SH_C0, SH_C1, SH_C2, SH_C3

try:
    import numba

    _HAVE_NUMBA = True
    _njit = numba.njit(cache=True, nogil=True)
except ImportError:  # pragma: no cover - numba is a pinned dependency; plain Python then (slow, same result)
    _HAVE_NUMBA = False

    def _njit(f):
        return f


TABLE_COLUMNS = 11  # u, v, conic a, b, c, log opacity, r, g, b, z, 1


@_njit
def _sh_colour(
    sh: np.ndarray, g: int, x: float, y: float, z: float, degree: int, basis: np.ndarray, out: np.ndarray
) -> None:
    """``max(0, SH(x, y, z) + 0.5)`` per channel of Gaussian ``g`` into ``out`` (3,); ``basis`` (16,) is
    scratch."""
    basis[0] = SH_C0
    n = 1
    if degree >= 1:
        basis[1] = -SH_C1 * y
        basis[2] = SH_C1 * z
        basis[3] = -SH_C1 * x
        n = 4
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        basis[4] = SH_C2[0] * x * y
        basis[5] = SH_C2[1] * y * z
        basis[6] = SH_C2[2] * (2 * zz - xx - yy)
        basis[7] = SH_C2[3] * x * z
        basis[8] = SH_C2[4] * (xx - yy)
        n = 9
        if degree >= 3:
            basis[9] = SH_C3[0] * y * (3 * xx - yy)
            basis[10] = SH_C3[1] * x * y * z
            basis[11] = SH_C3[2] * y * (4 * zz - xx - yy)
            basis[12] = SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
            basis[13] = SH_C3[4] * x * (4 * zz - xx - yy)
            basis[14] = SH_C3[5] * z * (xx - yy)
            basis[15] = SH_C3[6] * x * (xx - 3 * yy)
            n = 16
    for ch in range(3):
        acc = 0.0
        for k in range(n):
            acc += basis[k] * sh[g, k, ch]
        out[ch] = max(acc + 0.5, 0.0)


@_njit
def _reaches(
    u: float, v: float, a: float, b: float, c: float, q_max: float, ox: float, oy: float, tile: int
) -> bool:
    """``_ellipse_reaches_tile`` for one pair: min of ``a dx^2 + 2 b dx dy + c dy^2`` over the tile's pixel
    centres' box is at most ``q_max``."""
    lo_x, hi_x = ox - u, ox + (tile - 1) - u
    lo_y, hi_y = oy - v, oy + (tile - 1) - v
    if lo_x <= 0.0 <= hi_x and lo_y <= 0.0 <= hi_y:
        return True
    best = math.inf
    for dx in (lo_x, hi_x):
        dy = min(max(-b * dx / c, lo_y), hi_y)
        best = min(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    for dy in (lo_y, hi_y):
        dx = min(max(-b * dy / a, lo_x), hi_x)
        best = min(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    return best <= q_max


@_njit
def _argsort_positive(z: np.ndarray) -> np.ndarray:
    """Stable argsort of positive float64 depths (m,): an LSD radix sort of their bit patterns (for
    positive IEEE floats the bits order like the values), four 16-bit digit passes, O(m); the same
    order as a stable comparison sort, at a fraction of numba's mergesort for 10k-100k depths."""
    m = z.shape[0]
    bits = np.ascontiguousarray(z).view(np.uint64)
    order = np.arange(m)
    tmp = np.empty(m, dtype=np.int64)
    count = np.empty(65537, dtype=np.int64)
    for shift in (0, 16, 32, 48):
        count[:] = 0
        for i in range(m):
            count[np.int64((bits[i] >> np.uint64(shift)) & np.uint64(0xFFFF)) + 1] += 1
        for d in range(65536):
            count[d + 1] += count[d]
        for i in range(m):
            g = order[i]
            digit = np.int64((bits[g] >> np.uint64(shift)) & np.uint64(0xFFFF))
            tmp[count[digit]] = g
            count[digit] += 1
        order, tmp = tmp, order
    return order


@_njit
def _prepare(
    means: np.ndarray,  # (N, 3) world
    quats: np.ndarray,  # (N, 4) w, x, y, z (not necessarily normalised)
    log_scales: np.ndarray,  # (N, 3)
    sh: np.ndarray,  # (N, K, 3)
    opacity_logits: np.ndarray,  # (N,)
    degree: int,
    R: np.ndarray,  # (3, 3) camera-from-world rotation
    t: np.ndarray,  # (3,) camera-from-world translation
    centre: np.ndarray,  # (3,) camera centre in the world
    intr: np.ndarray,  # fx, fy, cx, cy
    width: int,
    height: int,
    near: float,
    far: float,
    lims: np.ndarray,  # lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg
    tile: int,
    dilation: float,
    sigma_extent: float,
    log_alpha_min: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg = lims[0], lims[1], lims[2], lims[3]
    n_tx = (width + tile - 1) // tile
    n_ty = (height + tile - 1) // tile
    N = means.shape[0]
    rows = np.empty((N, TABLE_COLUMNS))
    rects = np.empty((N, 4), dtype=np.int64)
    index = np.empty(N, dtype=np.int64)
    colour = np.empty(3)
    basis = np.empty(16)
    m = 0
    for g in range(N):
        px, py, pz = means[g, 0], means[g, 1], means[g, 2]
        x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
        y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
        z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
        if not (near < z < far):
            continue
        rz = 1.0 / z
        u = fx * x * rz + cx
        v = fy * y * rz + cy
        xz = min(max(x * rz, -lim_x_neg), lim_x_pos)
        yz = min(max(y * rz, -lim_y_neg), lim_y_pos)
        qw, qx, qy, qz = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        Rg00 = 1 - 2 * (qy * qy + qz * qz)
        Rg01 = 2 * (qx * qy - qw * qz)
        Rg02 = 2 * (qx * qz + qw * qy)
        Rg10 = 2 * (qx * qy + qw * qz)
        Rg11 = 1 - 2 * (qx * qx + qz * qz)
        Rg12 = 2 * (qy * qz - qw * qx)
        Rg20 = 2 * (qx * qz - qw * qy)
        Rg21 = 2 * (qy * qz + qw * qx)
        Rg22 = 1 - 2 * (qx * qx + qy * qy)
        a = dilation
        b = 0.0
        c = dilation
        for j in range(3):  # column j of W R S, then row j of J (W R S) transposed
            if j == 0:
                r0, r1, r2 = Rg00, Rg10, Rg20
            elif j == 1:
                r0, r1, r2 = Rg01, Rg11, Rg21
            else:
                r0, r1, r2 = Rg02, Rg12, Rg22
            s = math.exp(log_scales[g, j])
            w0 = (R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2) * s
            w1 = (R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2) * s
            w2 = (R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2) * s
            jm0 = fx * rz * (w0 - xz * w2)
            jm1 = fy * rz * (w1 - yz * w2)
            a += jm0 * jm0
            b += jm0 * jm1
            c += jm1 * jm1
        det = a * c - b * b
        if det <= 0.0:
            continue
        mid = 0.5 * (a + c)
        lam_max = mid + math.sqrt(max(mid * mid - det, 0.1))
        radius = math.ceil(sigma_extent * math.sqrt(lam_max))
        if radius <= 0.0:
            continue
        i0 = min(max(math.ceil(u - radius), -1.0), float(width))
        i1 = min(max(math.floor(u + radius), -1.0), float(width))
        j0 = min(max(math.ceil(v - radius), -1.0), float(height))
        j1 = min(max(math.floor(v + radius), -1.0), float(height))
        if i1 < 0 or i0 > width - 1 or j1 < 0 or j0 > height - 1 or i0 > i1 or j0 > j1:
            continue
        rects[m, 0] = int(min(max(i0, 0.0), width - 1.0)) // tile
        rects[m, 1] = int(min(max(i1, 0.0), width - 1.0)) // tile + 1
        rects[m, 2] = int(min(max(j0, 0.0), height - 1.0)) // tile
        rects[m, 3] = int(min(max(j1, 0.0), height - 1.0)) // tile + 1
        dx, dy, dz = px - centre[0], py - centre[1], pz - centre[2]
        dn = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        _sh_colour(sh, g, dx / dn, dy / dn, dz / dn, degree, basis, colour)
        lg = opacity_logits[g]
        log_op = -math.log1p(math.exp(-lg)) if lg >= 0 else lg - math.log1p(math.exp(lg))
        rows[m, 0] = u
        rows[m, 1] = v
        rows[m, 2] = c / det
        rows[m, 3] = -b / det
        rows[m, 4] = a / det
        rows[m, 5] = log_op
        rows[m, 6] = colour[0]
        rows[m, 7] = colour[1]
        rows[m, 8] = colour[2]
        rows[m, 9] = z
        rows[m, 10] = 1.0
        index[m] = g
        m += 1

    # bin, front to back: each Gaussian's reached tiles in increasing depth (one ellipse-tile test per
    # tile of its rectangle), then a stable scatter by tile, so every tile's list is depth-sorted
    order = _argsort_positive(rows[:m, 9].copy())
    n_rect = 0
    for k in range(m):
        n_rect += (rects[k, 1] - rects[k, 0]) * (rects[k, 3] - rects[k, 2])
    pair_tile = np.empty(n_rect, dtype=np.int64)
    pair_row = np.empty(n_rect, dtype=np.int64)
    counts = np.zeros(n_tx * n_ty, dtype=np.int64)
    total = 0
    for o in range(m):
        k = order[o]
        q_max = 2.0 * (rows[k, 5] - log_alpha_min)
        for ty in range(rects[k, 2], rects[k, 3]):
            for tx in range(rects[k, 0], rects[k, 1]):
                if _reaches(
                    rows[k, 0],
                    rows[k, 1],
                    rows[k, 2],
                    rows[k, 3],
                    rows[k, 4],
                    q_max,
                    tx * tile,
                    ty * tile,
                    tile,
                ):
                    tid = ty * n_tx + tx
                    pair_tile[total] = tid
                    pair_row[total] = k
                    counts[tid] += 1
                    total += 1
    starts = np.empty(n_tx * n_ty, dtype=np.int64)
    acc = 0
    for i in range(n_tx * n_ty):
        starts[i] = acc
        acc += counts[i]
    fill = starts.copy()
    pair_gauss = np.empty(total, dtype=np.int64)
    for i in range(total):
        tid = pair_tile[i]
        pair_gauss[fill[tid]] = pair_row[i]
        fill[tid] += 1
    return rows[:m].copy(), starts, counts, pair_gauss, index[:m].copy()


def prepare_splats(
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    sh: np.ndarray,
    opacity_logits: np.ndarray,
    degree: int,
    T_cam_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    near: float,
    far: float,
    lims: tuple[float, float, float, float],
    tile: int,
    dilation: float,
    sigma_extent: float,
    alpha_min: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The compositor's inputs for one view: ``table`` (M, 11) float64 rows of the Gaussians that reach a
    tile (u, v, conic a, b, c, log opacity, r, g, b, z, 1), ``starts`` and ``counts`` (tiles,) into
    ``pair_gauss`` (P,) (rows of ``table``, depth-sorted per tile) and ``index`` (M,) (scene rows).
    ``lims`` = the guard-band limits (x+, x-, y+, y-) of ``splat_raster.project_gaussians``."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    centre = -R.T @ t
    intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=np.float64)
    return _prepare(
        np.ascontiguousarray(means),
        np.ascontiguousarray(quats),
        np.ascontiguousarray(log_scales),
        np.ascontiguousarray(sh),
        np.ascontiguousarray(opacity_logits),
        int(degree),
        R,
        t,
        centre,
        intr,
        int(width),
        int(height),
        float(near),
        float(far),
        np.asarray(lims, dtype=np.float64),
        int(tile),
        float(dilation),
        float(sigma_extent),
        math.log(alpha_min),
    )
