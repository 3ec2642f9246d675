"""CPU rasterizer for standard 3D Gaussian Splatting, vectorised in torch and differentiable.

The math is the reference 3DGS forward pass (Kerbl et al. 2023, ``diff-gaussian-rasterization``) with
gsplat's generalisation of the field-of-view guard band to off-centre principal points:

1. centres to the OpenCV camera frame, culled by ``near < z < far``;
2. 3D covariance ``R S S^T R^T`` (R from the normalised quaternion, S = diag(exp(log_scales)));
3. 2D covariance ``J W Sigma W^T J^T`` with the EWA Jacobian of the perspective projection evaluated at
   ``x/z, y/z`` clamped to the image plus ``GUARD_BAND`` of the half field of view on each side, plus
   ``DILATION`` (0.3 px^2) on the diagonal (the reference's low-pass filter);
4. colour from spherical harmonics (degree <= 3) for the view direction ``mean - camera centre`` (world
   frame), ``+ 0.5`` and clamped at 0, as the reference does;
5. screen radius ``ceil(3 sqrt(lambda_max))``; each Gaussian is duplicated to every 16x16 tile its
   pixel bounding square ``|u - i|, |v - j| <= radius`` overlaps, less the tiles its
   ``alpha >= 1/255`` ellipse cannot reach (an exact test: such a pair adds nothing to any pixel), and
   the (tile, Gaussian) pairs get one sort by the key ``tile << 32 | float-bits(depth)`` (the
   reference's key: positive floats sort like their bits);
6. per pixel, front to back: ``alpha = min(0.99, opacity exp(-0.5 d^T Sigma2D^-1 d))``, skipped when
   below 1/255; a Gaussian that would take the transmittance below 1e-4 ends the pixel (it and all
   behind it are dropped, as in the reference); ``rgb = sum w_i c_i + T_final * background``, clamped
   to [0, 1] (as the reference's renderer does).

Pixel centres are at integer coordinates (OpenCV): pixel (row j, column i) samples ``(u, v) = (i, j)``.

How it is vectorised. Tiles are processed in chunks (``chunk_elements`` / (16 x 256) tiles, longest
pair lists first); each tile's depth-sorted list is read as "layers", 16 at a time, as one
(tiles, 16, 256) array: ``log(opacity) - q/2`` is a rank-3 product per (tile, layer) (column terms,
row terms and the ``-b dx dy`` outer product: one batched matmul, exact sums); transmittance is one
``cumprod`` along the layer axis with the carried-in transmittance as its first element; weights are
differences of consecutive transmittances; colour, depth and alpha accumulate with one ``baddbmm``.
Every 4 steps the tiles whose pixels have all terminated, or whose lists are exhausted, leave the
chunk, so early termination saves real work in opaque scenes. Why layers and not a loop over tiles:
a tile has 256 pixels and typically 50-700 Gaussians here, far too little work per torch call; why
not one padded (tile, k_max) array: its size follows the worst tile's depth complexity. Small
chunks keep the per-step arrays (~0.5 MB) in L2 cache. Memory is bounded by the chunk plus the pair
list (int64, ~8 entries per visible Gaussian at 1280x800): measured +170 MB for 1e6 Gaussians at
1280x800. With autograd the activations of every step are kept for backward: refine at small
resolutions.

Speed. About 80% of a frame is the per-pixel compositing (~16 elementwise passes per
pixel-Gaussian pair), the rest projection, SH and binning. These splats are only ~97% opaque per surface,
so pixels rarely reach T < 1e-4 and every tile composites its whole list. Two torch threads help only on
idle cores: with other processes on the machine OpenMP's barriers made them several times slower than
one. Measured times: ``docs/rendering.md``.

Depth. We return the expected depth ``sum w_i z_i / sum w_i`` (camera z of the Gaussian centres),
0 where nothing is hit. It is what gsplat's ``RGB+ED`` mode returns (so both backends agree), it is
differentiable with respect to every parameter (the median depth is piecewise constant), and
divide-by-alpha keeps half-covered pixels at the depth of what covers them. Its flaws: at
silhouettes it averages foreground and background (weight composites by ``alpha``), and on surfaces
seen obliquely it is biased towards the camera, because the nearer of the overlapping splats are
composited first and get the larger weights: a few cm on the demo house's floor at 2000 splats/m^2,
nothing measurable on a wall seen head-on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from services.rendering.sh import SH_C0, sh_rest_terms
from services.rendering.splat_composite_numba import composite_tiles, numba_enabled
from services.rendering.splats import (
    GaussianScene,
    SplatCamera,
    SplatRender,
    SplatSceneError,
    active_sh_degree,
    background_colour,
)

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
DILATION = 0.3  # px^2 added to the 2D covariance diagonal
GUARD_BAND = 0.3  # Jacobian clamp margin beyond the image edge, as a fraction of tan(half fov)
SIGMA_EXTENT = 3.0  # screen radius in standard deviations of the larger 2D eigenvalue
MAX_LAYERS_PER_STEP = 16  # see the transmittance carry in _rasterize_tiles
DEFAULT_LAYERS_PER_STEP = 16
DEFAULT_CHUNK_ELEMENTS = 1 << 17  # per step: 32 tiles x 16 layers x 256 px, stays in L2

Backend = Literal["auto", "torch", "gsplat"]


@dataclass
class ProjectedGaussians:
    """Screen-space Gaussians of one view: ``index`` (M,) into the scene, ``means2d`` (M, 2) pixels
    (u right, v down), ``cov2d`` (M, 3) dilated covariance (a, b, c) = [[a, b], [b, c]] px^2,
    ``conic`` (M, 3) its inverse in the same packing, ``depth`` (M,) camera z, ``radius`` (M,) integer
    pixels and the tile rectangle ``tiles`` (M, 4) = (x0, x1, y0, y1), half-open, in tile units."""

    index: Tensor
    means2d: Tensor
    cov2d: Tensor
    conic: Tensor
    depth: Tensor
    radius: Tensor
    tiles: Tensor


def quat_to_rotmat(quats_wxyz: Tensor) -> Tensor:
    """Rotation matrices (M, 3, 3) of quaternions (M, 4) (w, x, y, z), normalised first."""
    return _quat_rows(quats_wxyz.T).permute(2, 0, 1)


def _quat_rows(q_t: Tensor) -> Tensor:
    """Rotation matrices as (3, 3, M) of quaternions given as rows (4, M) = (w, x, y, z), normalised."""
    q_t = q_t.contiguous()
    w, x, y, z = q_t / q_t.norm(dim=0, keepdim=True)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(r) for r in rows])


def eval_sh(sh: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """Real spherical harmonics of the reference 3DGS (``utils/sh_utils.py`` basis and signs):
    coefficients ``sh`` (M, K, 3), unit view directions ``dirs`` (M, 3) in the world frame; returns
    the raw value (M, 3) of bands 0..``degree`` (the rasterizer adds 0.5 and clamps at 0)."""
    x, y, z = dirs.unbind(-1)
    basis = [torch.full_like(x, SH_C0), *sh_rest_terms(x, y, z, degree)]
    b = torch.stack(basis, dim=-1)
    return torch.einsum("mk,mkc->mc", b, sh[:, : b.shape[-1]])


def _conservative_cull(
    scene: GaussianScene, camera: SplatCamera, R_cw: Tensor, t_cw: Tensor, lim_x: float, lim_y: float
) -> Tensor:
    """Indices of the Gaussians with ``near < z < far`` whose screen square can reach the image, by
    an upper bound on the radius that :func:`project_gaussians` computes: with the clamped Jacobian
    ``|J|_2 <= f/z sqrt(1 + lim_x^2 + lim_y^2)``, so ``radius <= 3 sqrt(|J|^2 s_max^2 + 0.3 + 0.32) + 1``
    (0.32 covers the reference's ``max(0.1, .)`` under the square root). Cheap on all N Gaussians;
    spares the full projection of those far outside the view."""
    p = torch.addmm(t_cw, scene.means.detach(), R_cw.T)  # (N, 3) camera frame
    z = p[:, 2]
    in_depth = (z > camera.near) & (z < camera.far)
    z_safe = torch.where(in_depth, z, camera.far)
    f = max(float(camera.K[0, 0]), float(camera.K[1, 1]))
    s_max = torch.exp(scene.log_scales.detach().amax(dim=1))
    j_norm = f * math.sqrt(1.0 + lim_x * lim_x + lim_y * lim_y) / z_safe
    r = SIGMA_EXTENT * torch.sqrt((j_norm * s_max) ** 2 + DILATION + 0.32) + 1.0
    u = float(camera.K[0, 0]) * p[:, 0] / z_safe + float(camera.K[0, 2])
    v = float(camera.K[1, 1]) * p[:, 1] / z_safe + float(camera.K[1, 2])
    reach = (u + r >= -1.0) & (u - r <= camera.width) & (v + r >= -1.0) & (v - r <= camera.height)
    return torch.nonzero(in_depth & reach).squeeze(1)


def guard_band_limits(camera: SplatCamera) -> tuple[float, float, float, float]:
    """``x/z`` and ``y/z`` limits (+x, -x, +y, -y) of the Jacobian clamp: the image, which spans
    ``u in [-0.5, W - 0.5]`` (integer pixel centres), plus ``GUARD_BAND`` of the half field of view."""
    fx, fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    cx, cy = float(camera.K[0, 2]), float(camera.K[1, 2])
    W, H = camera.width, camera.height
    tan_x, tan_y = 0.5 * W / fx, 0.5 * H / fy
    return (
        (W - 0.5 - cx) / fx + GUARD_BAND * tan_x,
        (cx + 0.5) / fx + GUARD_BAND * tan_x,
        (H - 0.5 - cy) / fy + GUARD_BAND * tan_y,
        (cy + 0.5) / fy + GUARD_BAND * tan_y,
    )


def project_gaussians(scene: GaussianScene, camera: SplatCamera, tile: int = TILE) -> ProjectedGaussians:
    """Steps 1-3 and 5 of the module docstring for ``scene`` (world frame) seen by ``camera``; only
    Gaussians that reach at least one tile are returned. Differentiable in ``means2d``, ``cov2d``,
    ``conic`` and ``depth``. Per-Gaussian quantities are kept as contiguous (M,) rows: strided views
    of (M, 3) arrays and batches of tiny matmuls are several times slower on CPU."""
    dt, dev = scene.dtype, scene.device
    T_cam_world = torch.as_tensor(camera.T_cam_world, dtype=dt, device=dev)
    R_cw, t_cw = T_cam_world[:3, :3], T_cam_world[:3, 3]
    fx, fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    cx, cy = float(camera.K[0, 2]), float(camera.K[1, 2])
    W, H = camera.width, camera.height
    lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg = guard_band_limits(camera)
    with torch.no_grad():
        index = _conservative_cull(
            scene, camera, R_cw, t_cw, max(lim_x_pos, lim_x_neg), max(lim_y_pos, lim_y_neg)
        )
    p_cam = torch.addmm(t_cw[:, None], R_cw, scene.means.index_select(0, index).T)  # (3, M)
    x, y, z = p_cam[0], p_cam[1], p_cam[2]
    rz = 1.0 / z
    u = fx * x * rz + cx
    v = fy * y * rz + cy
    xz = torch.clamp(x * rz, -lim_x_neg, lim_x_pos)
    yz = torch.clamp(y * rz, -lim_y_neg, lim_y_pos)

    # M = W R S as (3, 3, M) (row i, column j, Gaussian m); then J M with J = [[fx/z, 0, -fx xz/z],
    # [0, fy/z, -fy yz/z]] row by row, and the dilated 2D covariance (J M)(J M)^T.
    R_wg = _quat_rows(scene.quats_wxyz.index_select(0, index).T)  # (3, 3, M)
    WR = (R_cw @ R_wg.reshape(3, -1)).reshape(3, 3, -1)
    WRS = WR * torch.exp(scene.log_scales.index_select(0, index).T.contiguous())[None]
    jm0 = (fx * rz) * (WRS[0] - xz * WRS[2])  # (3, M)
    jm1 = (fy * rz) * (WRS[1] - yz * WRS[2])
    a = (jm0 * jm0).sum(0) + DILATION
    b = (jm0 * jm1).sum(0)
    c = (jm1 * jm1).sum(0) + DILATION
    det = a * c - b * b

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam_max = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        radius = torch.ceil(SIGMA_EXTENT * torch.sqrt(lam_max))
        # Tiles overlapped by the pixel square |u - i| <= r, |v - j| <= r, clipped to the image.
        ud, vd = u.detach(), v.detach()
        i0 = torch.clamp(torch.ceil(ud - radius), -1, W).long()
        i1 = torch.clamp(torch.floor(ud + radius), -1, W).long()
        j0 = torch.clamp(torch.ceil(vd - radius), -1, H).long()
        j1 = torch.clamp(torch.floor(vd + radius), -1, H).long()
        ok = (det > 0) & (radius > 0) & (i1 >= 0) & (i0 <= W - 1) & (j1 >= 0) & (j0 <= H - 1) & (i0 <= i1)
        ok &= j0 <= j1
        keep = torch.nonzero(ok).squeeze(1)
        tiles = torch.stack([i0, i1, j0, j1]).index_select(1, keep)
        tiles = torch.stack(
            [
                torch.clamp(tiles[0], 0, W - 1) // tile,
                torch.clamp(tiles[1], 0, W - 1) // tile + 1,
                torch.clamp(tiles[2], 0, H - 1) // tile,
                torch.clamp(tiles[3], 0, H - 1) // tile + 1,
            ],
            dim=-1,
        )
    u, v, a, b, c, det, z = torch.stack([u, v, a, b, c, det, z]).index_select(1, keep)
    return ProjectedGaussians(
        index=index.index_select(0, keep),
        means2d=torch.stack([u, v], dim=-1),
        cov2d=torch.stack([a, b, c], dim=-1),
        conic=torch.stack([c / det, -b / det, a / det], dim=-1),
        depth=z,
        radius=radius.index_select(0, keep),
        tiles=tiles,
    )


def _ellipse_reaches_tile(
    mean: Tensor, conic: Tensor, q_max: Tensor, ox: Tensor, oy: Tensor, tile: int = TILE
) -> Tensor:
    """Whether ``min d^T conic d`` over the box of pixel centres ``[ox, ox + 15] x [oy, oy + 15]``
    (d = pixel - mean; 15 = ``tile - 1``) is at most ``q_max`` (all (P,) rows; conic packed (a, b, c)).
    A pair failing this has alpha < 1/255 at every pixel of the tile, so dropping it changes nothing.
    The minimum of a convex quadratic over a box is 0 inside it, else on an edge, where it is a 1D
    quadratic minimised by clamping."""
    a, b, c = conic.unbind(-1)
    lo_x, hi_x = ox - mean[:, 0], ox + (tile - 1) - mean[:, 0]  # dx range over the box
    lo_y, hi_y = oy - mean[:, 1], oy + (tile - 1) - mean[:, 1]
    inside = (lo_x <= 0) & (hi_x >= 0) & (lo_y <= 0) & (hi_y >= 0)
    best = torch.full_like(a, math.inf)
    for dx in (lo_x, hi_x):  # vertical edges: minimise over dy
        dy = torch.clamp(-b * dx / c, lo_y, hi_y)
        best = torch.minimum(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    for dy in (lo_y, hi_y):  # horizontal edges: minimise over dx
        dx = torch.clamp(-b * dy / a, lo_x, hi_x)
        best = torch.minimum(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    return inside | (best <= q_max)


def _bin_tiles(
    tiles: Tensor,
    depth: Tensor,
    means2d: Tensor,
    conic: Tensor,
    log_opacity: Tensor,
    n_tiles_x: int,
    tile: int = TILE,
) -> tuple[Tensor, Tensor]:
    """(tile, Gaussian) pairs: every tile of each rectangle ``tiles`` (M, 4) that the Gaussian's
    ``alpha >= 1/255`` ellipse reaches, sorted by tile then depth with one sort. Returns
    ``pair_tile`` and ``pair_gauss`` (P,) int64."""
    widths = tiles[:, 1] - tiles[:, 0]
    counts = widths * (tiles[:, 3] - tiles[:, 2])
    gauss = torch.repeat_interleave(torch.arange(len(tiles), device=tiles.device), counts)
    first = torch.cumsum(counts, 0) - counts
    offset = torch.arange(len(gauss), device=tiles.device) - first.index_select(0, gauss)
    w = widths.index_select(0, gauss)
    tiles_g = tiles.index_select(0, gauss)
    tx, ty = tiles_g[:, 0] + offset % w, tiles_g[:, 2] + offset // w
    # alpha = opacity exp(-q/2) >= 1/255  <=>  q <= 2 (log opacity + log 255)
    q_max = 2.0 * (log_opacity - math.log(ALPHA_MIN))
    per_gauss = torch.cat([means2d, conic, q_max[:, None]], dim=1).index_select(0, gauss)
    reach = _ellipse_reaches_tile(
        per_gauss[:, 0:2],
        per_gauss[:, 2:5],
        per_gauss[:, 5],
        (tx * tile).to(conic.dtype),
        (ty * tile).to(conic.dtype),
        tile,
    )
    sel = torch.nonzero(reach).squeeze(1)
    gauss, tile_id = gauss.index_select(0, sel), (ty * n_tiles_x + tx).index_select(0, sel)
    depth_bits = depth.to(torch.float32).view(torch.int32).to(torch.int64)  # depth > 0: bits sort as floats
    order = torch.argsort((tile_id << 32) | depth_bits.index_select(0, gauss))
    return tile_id.index_select(0, order), gauss.index_select(0, order)


def _rasterize_tiles(
    table: Tensor,
    pair_tile: Tensor,
    pair_gauss: Tensor,
    n_tiles_x: int,
    n_tiles_y: int,
    width: int,
    height: int,
    layers: int,
    chunk_elements: int,
    steps_per_check: int = 4,
    tile: int = TILE,
) -> Tensor:
    """Front-to-back compositing of every tile. ``table`` (M + 1, 11) holds per Gaussian
    ``u, v, conic a, b, c, log opacity, r, g, b, z, 1`` with a last all-transparent row; returns
    (n_tiles, tile^2, 5) sums of weights times ``(r, g, b, z, 1)``.

    CPU notes (measured): ``torch.where`` with a scalar and boolean comparisons cost 2-7 ns per
    element against ~0.3 ns for ``threshold``/``clamp``/``exp``, so the masks are built from
    ``threshold`` and ``ceil``; ``exp`` producing denormals (or of -inf) is ~30x slower, hence the
    clamp before it."""
    dev, dt = table.device, table.dtype
    n_tiles = n_tiles_x * n_tiles_y
    n_pairs = len(pair_tile)
    counts = torch.bincount(pair_tile, minlength=n_tiles)
    starts = torch.cumsum(counts, 0) - counts
    pair_gauss = torch.cat([pair_gauss, pair_gauss.new_full((1,), len(table) - 1)])
    ar_px = torch.arange(tile, device=dev)
    log_alpha_min, log_alpha_max = math.log(ALPHA_MIN), math.log(ALPHA_MAX)
    zero = torch.zeros((), dtype=dt)
    # threshold() keeps x > th: the largest value below the bound keeps x >= bound.
    alpha_th = float(torch.nextafter(torch.tensor(ALPHA_MIN, dtype=dt), zero))
    trans_th = float(torch.nextafter(torch.tensor(T_MIN, dtype=dt), zero))

    occupied = torch.nonzero(counts).squeeze(1)
    # Longest lists first, so a chunk's tiles tend to retire at similar steps.
    occupied = occupied[torch.argsort(counts[occupied], descending=True)]
    per_chunk = max(1, chunk_elements // (layers * tile * tile))
    ar_span_max = torch.arange(layers * steps_per_check, device=dev)
    done_ids: list[Tensor] = []
    done_acc: list[Tensor] = []
    for c0 in range(0, len(occupied), per_chunk):
        active = occupied[c0 : c0 + per_chunk]
        ox, oy = (active % n_tiles_x) * tile, (active // n_tiles_x) * tile
        inside = ((ox[:, None] + ar_px) < width)[:, None, :] & ((oy[:, None] + ar_px) < height)[:, :, None]
        trans = inside.reshape(len(active), tile * tile).to(dt)  # transmittance, 0 = pixel finished
        acc = torch.zeros(len(active), 5, tile * tile, dtype=dt, device=dev)
        k0 = 0
        while len(active):
            n_act = len(active)
            # Up to steps_per_check steps, no more than the longest remaining list needs.
            span = layers * min(steps_per_check, -(-(int(counts[active].max()) - k0) // layers))
            ar_span = ar_span_max[:span]
            # Everything per (tile, layer) for the next `span` layers at once; per pixel per step.
            pidx = torch.where(
                k0 + ar_span < counts[active, None], starts[active, None] + k0 + ar_span, n_pairs
            )
            prm = table.index_select(0, pair_gauss.index_select(0, pidx.reshape(-1))).reshape(n_act, span, 11)
            dx = (ox[:, None, None] + ar_px).to(dt) - prm[..., 0:1]  # (C, span, 16): pixel column - u
            dy = (oy[:, None, None] + ar_px).to(dt) - prm[..., 1:2]  # pixel row - v
            qx = prm[..., 5:6] - 0.5 * prm[..., 2:3] * dx * dx  # log opacity - a dx^2 / 2
            qy = -0.5 * prm[..., 4:5] * dy * dy
            ones = torch.ones_like(dx)
            # log(opacity) - q/2 at pixel (row j, column i) = qx_i + qy_j + (-b dx_i) dy_j: a rank-3
            # product U_j . V_i, one bmm per step (exact sums, no cancellation).
            U = torch.stack([ones, qy, dy], dim=-1)  # (C, span, 16 rows, 3)
            V = torch.stack([qx, ones, -prm[..., 3:4] * dx], dim=-2)  # (C, span, 3, 16 columns)
            feats = prm[..., 6:11].transpose(1, 2)  # (C, 5, span)
            for s0 in range(0, span, layers):
                sl = slice(s0, s0 + layers)
                power = torch.matmul(U[:, sl], V[:, sl]).reshape(n_act, layers, tile * tile)
                # alpha = min(0.99, opacity exp(-q/2)), 0 below 1/255. The lower clamp keeps exp out of
                # denormals; the upper one is min() with the same (zero) gradient.
                alpha = torch.exp(torch.clamp(power, log_alpha_min - 1.0, log_alpha_max))
                alpha = torch.nn.functional.threshold(alpha, alpha_th, 0.0)
                q = torch.cumprod(torch.cat([trans[:, None, :], 1.0 - alpha], dim=1), dim=1)
                q_next = q[:, 1:]
                # 1 while the transmittance after this Gaussian stays >= T_MIN, else 0 (a prefix).
                keep = torch.ceil(torch.nn.functional.threshold(q_next.detach(), trans_th, 0.0))
                weight = (q[:, :-1] - q_next) * keep
                acc = torch.baddbmm(acc, feats[:, :, sl], weight)
                # Finished pixels carry exactly 0, so products never leave float32's normal range:
                # from >= T_MIN, at most MAX_LAYERS_PER_STEP factors >= 1 - ALPHA_MAX stay > 1e-38.
                trans = q[:, -1] * keep[:, -1]
            k0 += span
            with torch.no_grad():
                finished = (trans.amax(dim=1) == 0) | (counts[active] <= k0)
            if bool(finished.any()):
                done_ids.append(active[finished])
                done_acc.append(acc[finished].transpose(1, 2))
                stay = ~finished
                active, ox, oy, trans, acc = active[stay], ox[stay], oy[stay], trans[stay], acc[stay]
    out = torch.zeros(n_tiles, tile * tile, 5, dtype=dt, device=dev)
    if done_ids:
        out = out.index_copy(0, torch.cat(done_ids), torch.cat(done_acc))
    return out


def render_splats_torch(
    scene: GaussianScene,
    camera: SplatCamera,
    *,
    background: Tensor | Sequence[float] | None = None,
    sh_degree: int | None = None,
    layers_per_step: int = DEFAULT_LAYERS_PER_STEP,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    tile: int = TILE,
    fast: bool = True,
) -> SplatRender:
    """Render ``scene`` (world frame) from ``camera`` (OpenCV pinhole, ``T_world_cam``) with the torch
    rasterizer of this module, on the scene's device. ``background`` is an RGB colour in [0, 1] (a
    tensor may require grad); ``sh_degree`` limits the SH bands used (default: all the scene has).
    ``layers_per_step`` depth layers of up to ``chunk_elements / (256 layers_per_step)`` tiles are
    evaluated per step (memory knob). ``tile`` is the square tile edge in pixels: 16 as in the reference;
    smaller tiles pay off for small images, where most Gaussians cover a few pixels and a 16-pixel tile
    evaluates each against 256 pixels it mostly misses. Autograd records the graph when any scene tensor
    requires grad. Without autograd on the CPU the compositing runs in a compiled per-pixel loop
    (:mod:`services.rendering.splat_composite_numba`, same math, early termination per pixel) unless
    ``fast`` is False or numba is missing."""
    if tile not in (4, 8, 16, 32):
        raise SplatSceneError(f"tile must be 4, 8, 16 or 32 pixels, got {tile}")
    if not 1 <= layers_per_step <= MAX_LAYERS_PER_STEP or chunk_elements < 1:
        raise SplatSceneError(
            f"layers_per_step must be in 1..{MAX_LAYERS_PER_STEP} and chunk_elements >= 1, "
            f"got {layers_per_step} and {chunk_elements}"
        )
    degree = active_sh_degree(scene, sh_degree)
    bg = background_colour(background, scene.means)
    grad = torch.is_grad_enabled() and (any(t.requires_grad for t in scene.tensors()) or bg.requires_grad)
    if not grad and scene.means.device.type == "cpu" and fast and numba_enabled():
        return _render_compiled(scene, camera, bg, degree, tile)
    timings: dict[str, float] = {}
    with torch.set_grad_enabled(grad):
        t0 = time.perf_counter()
        proj = project_gaussians(scene, camera, tile)
        t1 = time.perf_counter()
        idx = proj.index
        T_world_cam = torch.as_tensor(camera.T_world_cam, dtype=scene.dtype, device=scene.device)
        dirs = scene.means.index_select(0, idx) - T_world_cam[:3, 3]
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        colors = torch.clamp_min(eval_sh(scene.sh.index_select(0, idx), dirs, degree) + 0.5, 0.0)
        t2 = time.perf_counter()
        n_tx = (camera.width + tile - 1) // tile
        n_ty = (camera.height + tile - 1) // tile
        log_op = torch.nn.functional.logsigmoid(scene.opacity_logits.index_select(0, idx))
        with torch.no_grad():
            pair_tile, pair_gauss = _bin_tiles(
                proj.tiles,
                proj.depth.detach(),
                proj.means2d.detach(),
                proj.conic.detach(),
                log_op.detach(),
                n_tx,
                tile,
            )
        t3 = time.perf_counter()
        table = torch.cat(
            [
                proj.means2d,
                proj.conic,
                log_op[:, None],
                colors,
                proj.depth[:, None],
                torch.ones_like(log_op)[:, None],
            ],
            dim=1,
        )
        empty = torch.zeros(1, table.shape[1], dtype=table.dtype, device=table.device)
        empty[0, 5] = -1e4  # log opacity of the padding row: alpha exactly 0
        table = torch.cat([table, empty])
        # (the forward-only CPU case returned above, through the compiled pass)
        tiles = _rasterize_tiles(
            table,
            pair_tile,
            pair_gauss,
            n_tx,
            n_ty,
            camera.width,
            camera.height,
            layers_per_step,
            chunk_elements,
            tile=tile,
        )
        img = tiles.reshape(n_ty, n_tx, tile, tile, 5).permute(0, 2, 1, 3, 4)
        img = img.reshape(n_ty * tile, n_tx * tile, 5)[: camera.height, : camera.width]
        t4 = time.perf_counter()
        alpha = img[..., 4]
        rgb = torch.clamp(img[..., :3] + (1.0 - alpha)[..., None] * bg, 0.0, 1.0)
        depth = img[..., 3] / alpha.clamp_min(1e-10)
        t5 = time.perf_counter()
    timings.update(
        project=1e3 * (t1 - t0),
        sh=1e3 * (t2 - t1),
        bin=1e3 * (t3 - t2),
        raster=1e3 * (t4 - t3),
        compose=1e3 * (t5 - t4),
    )
    return SplatRender(
        rgb=rgb,
        alpha=alpha,
        depth=depth,
        backend="torch",
        n_visible=len(idx),
        n_pairs=len(pair_tile),
        timings_ms=timings,
    )


def _render_compiled(
    scene: GaussianScene, camera: SplatCamera, bg: Tensor, degree: int, tile: int
) -> SplatRender:
    """Forward-only CPU path: projection, colour and binning in one compiled pass
    (:mod:`services.rendering.splat_prep_numba`), then the compiled compositor; same math as the torch
    functions above."""
    from services.rendering.splat_prep_numba import prepare_splats

    t0 = time.perf_counter()
    table, starts, counts, pair_gauss, index = prepare_splats(
        scene.means.detach().numpy(),
        scene.quats_wxyz.detach().numpy(),
        scene.log_scales.detach().numpy(),
        scene.sh.detach().numpy(),
        scene.opacity_logits.detach().numpy(),
        degree,
        camera.T_cam_world,
        camera.K,
        camera.width,
        camera.height,
        camera.near,
        camera.far,
        guard_band_limits(camera),
        tile,
        DILATION,
        SIGMA_EXTENT,
        ALPHA_MIN,
    )
    t1 = time.perf_counter()
    dtype = scene.means.dtype
    n_tx = (camera.width + tile - 1) // tile
    img = torch.from_numpy(
        composite_tiles(
            table.astype(np.float32) if dtype == torch.float32 else table,
            starts,
            counts,
            pair_gauss,
            n_tx,
            tile,
            camera.width,
            camera.height,
            ALPHA_MIN,
            math.log(ALPHA_MAX),
            T_MIN,
        )
    ).to(dtype)
    t2 = time.perf_counter()
    alpha = img[..., 4]
    rgb = torch.clamp(img[..., :3] + (1.0 - alpha)[..., None] * bg.to(dtype), 0.0, 1.0)
    depth = img[..., 3] / alpha.clamp_min(1e-10)
    t3 = time.perf_counter()
    return SplatRender(
        rgb=rgb,
        alpha=alpha,
        depth=depth,
        backend="torch",
        n_visible=len(index),
        n_pairs=len(pair_gauss),
        timings_ms={"prepare": 1e3 * (t1 - t0), "raster": 1e3 * (t2 - t1), "compose": 1e3 * (t3 - t2)},
    )


def render_splats(
    scene: GaussianScene,
    camera: SplatCamera,
    *,
    background: Tensor | Sequence[float] | None = None,
    sh_degree: int | None = None,
    backend: Backend = "auto",
    tile: int = TILE,
) -> SplatRender:
    """Render ``scene`` (world frame) from ``camera`` (OpenCV pinhole, ``T_world_cam``): RGB in [0, 1],
    alpha and expected depth (see the module docstring). ``backend``: ``"torch"`` (this module, any
    device), ``"gsplat"`` (CUDA only; :class:`splat_gsplat.GsplatUnavailableError` otherwise) or
    ``"auto"`` (gsplat when CUDA and gsplat are present, else torch). ``tile`` (torch backend): tile edge
    in pixels, see :func:`render_splats_torch`."""
    from services.rendering import splat_gsplat  # lazy: CUDA only

    if backend == "auto":
        backend = "gsplat" if splat_gsplat.gsplat_available() else "torch"
    if backend == "torch":
        return render_splats_torch(scene, camera, background=background, sh_degree=sh_degree, tile=tile)
    if backend == "gsplat":
        return splat_gsplat.render_splats_gsplat(scene, camera, background=background, sh_degree=sh_degree)
    raise SplatSceneError(f"backend must be 'auto', 'torch' or 'gsplat', got {backend!r}")
