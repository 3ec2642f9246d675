"""Level of detail for Gaussian splat scenes: merge the Gaussians of each world-frame voxel into one.

Why. At policy resolutions (224x224) the splats of a dense scene seen from a few metres are
pixel-sized or smaller and every 16x16 tile composites hundreds to thousands of them; the image
cannot show detail finer than a pixel, so a coarser scene renders nearly the same picture for less
work. The rasterizer is unchanged: :func:`lod_scene` and :func:`select_lod` return an ordinary
:class:`GaussianScene` that the caller renders instead of the full one (and caches: nothing here
keeps state).

Merging one voxel (all in the world frame, float64 internally, segment sums over all Gaussians at
once, no loop over Gaussians or voxels):

1. voxel ``floor((mean - min mean) / voxel_m)`` per Gaussian (axis-aligned world grid);
2. weights ``w_i = o_i A_i``, ``o_i = sigmoid(logit_i)``, ``A_i = s_1 s_2`` the product of the two
   largest standard deviations: ``2 pi o_i A_i`` is the Gaussian's integrated opacity seen face-on,
   how much it contributes to an image;
3. weighted moment matching: ``mu = sum w_i mu_i / W``, ``Sigma = sum w_i (Sigma_i + d_i d_i^T) / W``
   with ``d_i = mu_i - mu`` (centred, so no ``E[x x^T] - mu mu^T`` cancellation), ``W = sum w_i``;
   SH coefficients ``sum w_i sh_i / W``;
4. ``Sigma = V diag(lambda) V^T`` (``eigh``), scales ``sqrt(lambda)`` largest first (a flat merged disc
   keeps its normal as the third axis, as the exported and 2DGS splats do), ``V`` made right-handed
   by negating its third column where ``det V < 0``, quaternion (w, x, y, z), ``w >= 0``;
5. opacity and coverage, below;
6. a voxel holding one Gaussian keeps that Gaussian's parameters bit for bit.

Opacity and coverage. With ``A = s_1 s_2`` of the merged Gaussian, ``o = min(max_i o_i, W / A)``.
``W / A`` keeps the voxel's integrated opacity ``sum o_i A_i``: a sparse voxel (a few small
Gaussians spread over a large ellipse) becomes a faint Gaussian rather than a large opaque one that
would paint over what is behind it. The cap ``max_i o_i`` keeps a merged Gaussian from being more
opaque than any Gaussian it stands for (and ``o < 1`` for the logit). On a fully covered surface
the cap binds, because dense splats overlap: in the exported worlds (in-plane sigma 0.75 x the
sample spacing) the ratio ``r = W / (max_i o_i A)`` has median 2.0 in 2 cm voxels and 2.7 in 4 cm
ones. Pure moment matching (``coverage=0``) drops that excess, and merged Gaussians with sigma ~0.5
x their spacing leave see-through gaps: on the demo house at 224x224 (4 head views) the mean alpha
error was 0.6-2.0 % with 2 cm voxels and 4-12 % with 4 cm, PSNR 30-32 dB and 19-24 dB against
the full scene. So where ``r > 1`` the two largest scales grow by ``r^(coverage / 2)``.
``coverage = 1`` keeps the integrated opacity ``o s_1 s_2 = sum o_i A_i`` exactly, but over-covers:
it counts the overlap of originals whose union is already saturated (``1 - prod(1 - alpha_i) <
sum alpha_i``), fattening silhouettes and blurring; measured alpha error 0.2-0.7 % / 0.4-1.3 %,
PSNR 31-34 / 25-28 dB. The default ``coverage = 0.75`` came within 0.6 dB of the best mean PSNR
among 0, 0.5, 0.625, 0.75 and 1 at 2, 3, 4 and 6 cm voxels: alpha error 0.2-0.5 % / 0.5-1.2 %,
PSNR 33.5-37 / 26.5-30.7 dB. Growth is in the two largest axes only, so a flat merged disc stays
flat.

Level choice per view. One world voxel size is too coarse for near surfaces or too fine for far
ones; :func:`build_lod_levels` merges the scene at ``base, 2 base, 4 base, ...`` on nested grids
(cells from integer halving, so every fine voxel lies in exactly one coarse one), and
:func:`select_lod` picks, per coarsest voxel, the coarsest level whose voxel spans at most
``pixels`` pixels at that cell's nearest point to the camera. Every original Gaussian is then
represented exactly once. Cells that cannot reach the image are dropped first (an exact test,
:func:`cells_in_view`), so a view copies only what it can see: 4-8 ms per view for the demo house.

Measured figures (time and PSNR per level) are in ``docs/rendering.md``. The time left is mostly
compositing: coverage needs each pixel to overlap several Gaussians whatever their size, so near
surfaces cost about the same at every level and the gain comes from far, sub-pixel ones.

How close "close" is. The full scene's detail at 224x224 is largely sampling noise: the demo
house re-sampled with another seed (same textures and density) renders at only 24.2 (22.3) dB
against the original, so LOD renders at 27-30 dB are nearer to the full render than an equally
valid sampling of the same surfaces is.

Not done: the Mip-Splatting opacity compensation ``o sqrt(det Sigma2D / det(Sigma2D + 0.3 I))``
(it would change the rasterizer's output for the full scene too), and gradients (merging runs
without autograd: refine the full scene, then merge).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from services.rendering.splat_composite_numba import numba_enabled
from services.rendering.splat_lod_numba import select_rows
from services.rendering.splat_raster import ALPHA_MIN, DILATION, GUARD_BAND, quat_to_rotmat
from services.rendering.splats import GaussianScene, SplatCamera, SplatSceneError

DEFAULT_COVERAGE = 0.75  # exponent of the in-plane growth, see the module docstring
MIN_VARIANCE_M2 = 1e-16  # floor on merged eigenvalues (m^2): keeps log(scale) finite when degenerate
LOGIT_EPS = 1e-12  # opacity clamp to (eps, 1 - eps) before the logit


@dataclass(frozen=True)
class LodLevels:
    """A scene merged at nested voxel sizes, for per-view level selection (:func:`select_lod`).

    ``voxel_m[k]`` is level k's voxel edge (``voxel_m[0] = 0``: ``scenes[0]`` is the original scene),
    ``scenes[k]`` the merged scene with its Gaussians grouped by selection cell (a coarsest-level
    voxel): cell c's are rows ``cell_start[k][c] : cell_start[k][c + 1]`` (so ``scenes[0]`` is the
    original scene reordered). Per selection cell: ``cell_lo`` (C, 3) float64 its world-frame
    min corner (edge ``cell_m`` = ``voxel_m[-1]``) and ``cell_sigma_m`` (C,) the largest standard
    deviation of any Gaussian of any level in it (bounds how far its splats reach, for culling)."""

    voxel_m: tuple[float, ...]
    scenes: tuple[GaussianScene, ...]
    cell_start: tuple[Tensor, ...]
    cell_lo: Tensor
    cell_m: float
    cell_sigma_m: Tensor
    # every level's Gaussians in one scene, level after level (``scenes[k]`` are views into it): the
    # compiled selection copies its rows in one gather
    flat: GaussianScene | None = None

    @property
    def n(self) -> tuple[int, ...]:
        """Gaussians per level."""
        return tuple(s.n for s in self.scenes)


def lod_voxel_for(K: np.ndarray, distance_m: float, pixels: float = 4.0) -> float:
    """Voxel edge (m) that spans ``pixels`` pixels at ``distance_m`` metres from a camera with OpenCV
    intrinsics ``K`` (pixels; for the resolution that will be rendered, so K encodes the width):
    ``pixels * distance_m / max(fx, fy)``. Surfaces nearer than ``distance_m`` see the voxel larger.
    The default 4 px at a typical 1.5 m gives the 3 cm voxel that kept a mean PSNR >= 30 dB against
    the full exported houses at 224x224 (module docstring). Voxels below the scene's own sample
    spacing (2.2 cm in the exports) merge little: half a pixel at 1.5 m (3.7 mm) merges nothing."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not K[0, 0] > 0 or not K[1, 1] > 0:
        raise SplatSceneError(f"K must be a 3x3 pinhole matrix with fx, fy > 0, got {K.tolist()}")
    if not (distance_m > 0 and pixels > 0 and math.isfinite(distance_m * pixels)):
        raise SplatSceneError(f"distance_m and pixels must be positive, got {distance_m} and {pixels}")
    return float(pixels * distance_m / max(K[0, 0], K[1, 1]))


def rotmat_to_quat_wxyz(R: Tensor) -> Tensor:
    """Unit quaternions (M, 4) (w, x, y, z), ``w >= 0``, of rotation matrices (M, 3, 3). Shepperd's
    method: each of the four rows below is ``4 q_k q`` for one component k; the one with the largest
    ``q_k`` (largest diagonal entry) is well conditioned, and all four are computed and gathered so
    there is no branch per matrix."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R.reshape(-1, 9).unbind(-1)
    cand = torch.stack(
        [
            torch.stack([1 + r00 + r11 + r22, r21 - r12, r02 - r20, r10 - r01], -1),
            torch.stack([r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20], -1),
            torch.stack([r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21], -1),
            torch.stack([r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22], -1),
        ],
        1,
    )
    best = torch.diagonal(cand, dim1=1, dim2=2).argmax(-1)
    q = cand[torch.arange(len(cand), device=R.device), best]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[:, :1] < 0, -q, q)


def _grid_cells(means: Tensor, voxel_m: float) -> Tensor:
    """Integer voxel coordinates (N, 3) >= 0 of ``means`` on a world grid with a corner at the min."""
    if not (voxel_m > 0 and math.isfinite(voxel_m)):
        raise SplatSceneError(f"voxel_m must be a positive number of metres, got {voxel_m}")
    p = means.detach().to(torch.float64)
    return torch.floor((p - p.amin(dim=0)) / voxel_m).to(torch.int64)


def _segments(cells: Tensor) -> tuple[Tensor, Tensor]:
    """``inverse`` (N,) voxel index in ``0..V-1`` (voxels in (x, y, z) key order) and ``counts`` (V,)."""
    dims = cells.amax(dim=0) + 1
    if float(dims.to(torch.float64).prod()) >= 2.0**62:
        raise SplatSceneError(f"voxel grid {dims.tolist()} is too fine for this scene: use a larger voxel_m")
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    return inverse, counts


def _segment_sum(values: Tensor, inverse: Tensor, n_seg: int) -> Tensor:
    return values.new_zeros((n_seg, *values.shape[1:])).index_add_(0, inverse, values)


def _merge(scene: GaussianScene, inverse: Tensor, counts: Tensor, coverage: float) -> GaussianScene:
    """One Gaussian per segment of ``inverse`` (module docstring, steps 2-6), in segment order."""
    n_vox = len(counts)
    f64 = torch.float64
    with torch.no_grad():
        mu = scene.means.detach().to(f64)
        s = torch.exp(scene.log_scales.detach().to(f64))
        o = torch.sigmoid(scene.opacity_logits.detach().to(f64))
        s_sorted = torch.sort(s, dim=1).values
        w = (o * s_sorted[:, 1] * s_sorted[:, 2]).clamp_min(torch.finfo(f64).tiny)
        W = _segment_sum(w, inverse, n_vox)
        mu_v = _segment_sum(w[:, None] * mu, inverse, n_vox) / W[:, None]
        d = mu - mu_v.index_select(0, inverse)
        RS = quat_to_rotmat(scene.quats_wxyz.detach().to(f64)) * s[:, None, :]
        second = RS @ RS.transpose(1, 2) + d[:, :, None] * d[:, None, :]  # Sigma_i + d_i d_i^T
        cov = _segment_sum(w[:, None, None] * second, inverse, n_vox) / W[:, None, None]
        sh = _segment_sum(w[:, None, None] * scene.sh.detach().to(f64), inverse, n_vox) / W[:, None, None]
        o_max = o.new_zeros(n_vox).scatter_reduce_(0, inverse, o, reduce="amax")

        lam, V = torch.linalg.eigh(0.5 * (cov + cov.transpose(1, 2)))  # ascending
        lam, V = lam.flip(-1).clamp_min(MIN_VARIANCE_M2), V.flip(-1)  # largest first
        V[:, :, 2] *= torch.sign(torch.linalg.det(V))[:, None]  # right-handed: det V = +1
        scales = torch.sqrt(lam)
        if coverage > 0:
            ratio = (W / (o_max * scales[:, 0] * scales[:, 1])).clamp_min(1.0)
            scales[:, :2] *= (ratio ** (0.5 * coverage))[:, None]
        opacity = torch.minimum(o_max, W / (scales[:, 0] * scales[:, 1]))
        logits = torch.logit(opacity.clamp(LOGIT_EPS, 1.0 - LOGIT_EPS))
        merged = (mu_v, torch.log(scales), rotmat_to_quat_wxyz(V), logits, sh)
        out = [m.to(dtype=scene.dtype, device=scene.device) for m in merged]

        # Singletons: the original parameters exactly (no round trip through the covariance).
        src = torch.nonzero(counts.index_select(0, inverse) == 1).squeeze(1)
        dst = inverse.index_select(0, src)
        for t, orig in zip(out, scene.tensors(), strict=True):
            t.index_copy_(0, dst, orig.detach().index_select(0, src))
    return GaussianScene(*out)


def _check_coverage(coverage: float) -> None:
    if not 0.0 <= coverage <= 2.0:
        raise SplatSceneError(f"coverage must be in [0, 2] (0: pure moment matching), got {coverage}")


def lod_scene(scene: GaussianScene, voxel_m: float, *, coverage: float = DEFAULT_COVERAGE) -> GaussianScene:
    """``scene`` with the Gaussians of each ``voxel_m`` voxel (world frame, axis-aligned, corner at
    the minimum mean) merged into one by weighted moment matching; voxels holding one Gaussian keep
    it unchanged. ``coverage`` sets how much merged Gaussians grow in-plane to stay opaque (module
    docstring): 0 keeps the exact mixture covariance, 1 the voxel's integrated opacity.
    Returns a detached scene, same dtype and device, ordered by voxel; means in the world frame."""
    _check_coverage(coverage)
    inverse, counts = _segments(_grid_cells(scene.means, voxel_m))
    if len(counts) == scene.n:
        return scene.detach()
    return _merge(scene, inverse, counts, coverage)


def build_lod_levels(
    scene: GaussianScene, base_voxel_m: float, n_levels: int = 3, *, coverage: float = DEFAULT_COVERAGE
) -> LodLevels:
    """The original ``scene`` plus ``n_levels`` merged copies at voxel edges ``base_voxel_m * 2^k``
    (k = 0..n_levels-1) on nested world-frame grids (each level merges the originals, not the level
    below). Build once per scene and keep it (seconds for ~400k Gaussians); :func:`select_lod` picks
    from it per view."""
    if n_levels < 1:
        raise SplatSceneError(f"n_levels must be >= 1, got {n_levels}")
    _check_coverage(coverage)
    base = _grid_cells(scene.means, base_voxel_m)
    top = 1 << (n_levels - 1)
    top_inverse, top_counts = _segments(base // top)
    scenes, cell_of, voxel_m = [scene.detach()], [top_inverse], [0.0]
    for k in range(n_levels):
        inverse, counts = _segments(base // (1 << k))
        scenes.append(scene.detach() if len(counts) == scene.n else _merge(scene, inverse, counts, coverage))
        # All members of a level-k voxel share one selection cell (nested grids): copy any of them.
        cell_of.append(top_inverse.new_zeros(len(counts)).index_copy_(0, inverse, top_inverse))
        voxel_m.append(base_voxel_m * (1 << k))
    cell_m = base_voxel_m * top
    top_cells = (base // top).new_zeros((len(top_counts), 3)).index_copy_(0, top_inverse, base // top)
    origin = scene.means.detach().to(torch.float64).amin(dim=0)
    cell_lo = origin + cell_m * top_cells.to(torch.float64)
    sigma = torch.zeros(len(top_counts), dtype=torch.float64, device=cell_lo.device)
    grouped, cell_start = [], []
    for lvl, cells in zip(scenes, cell_of, strict=True):
        s_max = torch.exp(lvl.log_scales.detach().to(torch.float64).amax(dim=1))
        sigma.scatter_reduce_(0, cells, s_max, reduce="amax")
        order = torch.argsort(cells, stable=True)
        grouped.append(GaussianScene(*(t.index_select(0, order) for t in lvl.tensors())))
        counts = torch.bincount(cells, minlength=len(top_counts))
        cell_start.append(torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)]))
    flat = GaussianScene(*(torch.cat(cols) for cols in zip(*(g.tensors() for g in grouped), strict=True)))
    offsets = np.cumsum([0] + [g.n for g in grouped])
    views = tuple(
        GaussianScene(*(t.narrow(0, int(o), g.n) for t in flat.tensors()))
        for o, g in zip(offsets, grouped, strict=False)
    )
    return LodLevels(tuple(voxel_m), views, tuple(cell_start), cell_lo, cell_m, sigma, flat)


def lod_level_per_cell(levels: LodLevels, camera: SplatCamera, pixels: float = 3.0) -> Tensor:
    """Level (C,) int64 of each selection cell for ``camera`` (``T_world_cam``, OpenCV K): the
    coarsest k with ``voxel_m[k] <= pixels * r / max(fx, fy)``, r the world-frame distance from the
    camera centre to the cell's nearest point (0 inside it). Euclidean rather than camera-z distance,
    so the choice does not depend on where the camera looks."""
    if not pixels > 0:
        raise SplatSceneError(f"pixels must be positive, got {pixels}")
    eye = torch.as_tensor(camera.T_world_cam[:3, 3], dtype=torch.float64, device=levels.cell_lo.device)
    nearest = torch.minimum(torch.maximum(eye, levels.cell_lo), levels.cell_lo + levels.cell_m)
    footprint_m = pixels * (nearest - eye).norm(dim=1) / max(camera.K[0, 0], camera.K[1, 1])
    edges = torch.tensor(levels.voxel_m, dtype=torch.float64, device=footprint_m.device)
    # voxel_m is increasing from 0: the count of edges <= footprint, minus one, is the coarsest allowed.
    return torch.searchsorted(edges, footprint_m, right=True) - 1


def _view_planes(camera: SplatCamera) -> tuple[np.ndarray, float]:
    """:func:`cells_in_view`'s image-edge half-spaces (4, 3) (rows n: ``n . p_cam + reach >= 0`` for a
    Gaussian that can reach the image) and ``reach`` per metre of standard deviation."""
    fx, fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    cx, cy = float(camera.K[0, 2]), float(camera.K[1, 2])
    W, H = camera.width, camera.height
    tan_x, tan_y = 0.5 * W / fx, 0.5 * H / fy  # the rasterizer's guard-band clamp limits
    lim_x = max((W - 0.5 - cx) / fx, (cx + 0.5) / fx) + GUARD_BAND * tan_x
    lim_y = max((H - 0.5 - cy) / fy, (cy + 0.5) / fy) + GUARD_BAND * tan_y
    e = math.sqrt(-2.0 * math.log(ALPHA_MIN))
    pad = e * math.sqrt(DILATION)
    planes = np.array(
        [
            [fx, 0.0, cx + pad],
            [-fx, 0.0, W - 1 - cx + pad],
            [0.0, fy, cy + pad],
            [0.0, -fy, H - 1 - cy + pad],
        ]
    )
    return planes, e * max(fx, fy) * math.sqrt(1.0 + lim_x**2 + lim_y**2)


def cells_in_view(levels: LodLevels, camera: SplatCamera) -> Tensor:
    """Whether each selection cell (C,) bool may hold a Gaussian that adds to some pixel of
    ``camera``; ``False`` is exact: the rasterizer (:mod:`splat_raster`) would cull all of them or
    give them alpha < 1/255 at every pixel.

    Why it is exact. A kept Gaussian has camera depth ``z > near`` and reaches pixel centres within
    ``e sqrt(lambda_max(Sigma2D))`` of its centre ``u``, ``e = sqrt(2 ln 255)`` (alpha >= 1/255 with
    opacity <= 1); ``sqrt(lambda_max) <= |J| sigma_max + sqrt(0.3)`` and, with the rasterizer's
    clamped Jacobian, ``|J| <= f g / z``, ``f = max(fx, fy)``, ``g = sqrt(1 + lim_x^2 + lim_y^2)``.
    So reaching the left image edge (pixel centre u = 0) needs
    ``fx x + (cx + e sqrt(0.3)) z + e f g sigma_max >= 0`` in camera coordinates, a half-space; the
    same for the other three edges. A cell is out when its bounding sphere (all its Gaussians'
    centres lie in the cell: merged means are convex combinations) is outside one of them, or
    entirely at ``z <= near`` or ``z >= far``."""
    dt, dev = torch.float64, levels.cell_lo.device
    T_cam_world = torch.as_tensor(camera.T_cam_world, dtype=dt, device=dev)
    half = 0.5 * levels.cell_m
    c = (levels.cell_lo + half) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]  # (C, 3) camera frame
    rho = half * math.sqrt(3.0) + 1e-6  # + 1 um: float32 rounding of the Gaussians' means
    planes_np, reach_per_sigma = _view_planes(camera)
    reach = reach_per_sigma * levels.cell_sigma_m
    planes = torch.as_tensor(planes_np, dtype=dt, device=dev)
    best = c @ planes.T + rho * planes.norm(dim=1)  # (C, 4): max of n . p over the bounding sphere
    inside = (best + reach[:, None] >= 0).all(dim=1)
    return inside & (c[:, 2] + rho > camera.near) & (c[:, 2] - rho < camera.far)


def select_lod(levels: LodLevels, camera: SplatCamera, pixels: float = 3.0) -> GaussianScene:
    """A scene for ``camera``: from each selection cell that :func:`cells_in_view` keeps, the
    Gaussians of the level that :func:`lod_level_per_cell` picks (world frame, same dtype and device
    as the levels). Each original Gaussian that can reach the image is represented exactly once,
    by itself or by the merged Gaussian of its voxel. The default 3 px kept a mean PSNR >= 31 dB
    against the full exported houses at 224x224 (module docstring). On the CPU with numba the cell
    test and level choice run compiled (:mod:`services.rendering.splat_lod_numba`, same selection)."""
    if levels.flat is not None and levels.cell_lo.device.type == "cpu" and numba_enabled():
        return _select_compiled(levels, camera, pixels)
    level = lod_level_per_cell(levels, camera, pixels)
    level = torch.where(cells_in_view(levels, camera), level, -1).to(levels.cell_start[0].device)
    parts = []
    for k, (scene, start) in enumerate(zip(levels.scenes, levels.cell_start, strict=True)):
        cells = torch.nonzero(level == k).squeeze(1)
        first, counts = (
            start.index_select(0, cells),
            start.index_select(0, cells + 1) - start.index_select(0, cells),
        )
        # Concatenated ranges first[i] + (0 .. counts[i] - 1), without a loop over cells.
        offset = first - (torch.cumsum(counts, 0) - counts)
        idx = torch.arange(int(counts.sum()), device=start.device) + torch.repeat_interleave(offset, counts)
        parts.append([t.index_select(0, idx) for t in scene.tensors()])
    return GaussianScene(*(torch.cat(cols) for cols in zip(*parts, strict=True)))


def _select_compiled(levels: LodLevels, camera: SplatCamera, pixels: float) -> GaussianScene:
    if not pixels > 0:
        raise SplatSceneError(f"pixels must be positive, got {pixels}")
    assert levels.flat is not None
    planes, reach_per_sigma = _view_planes(camera)
    rows = select_rows(
        levels.cell_lo.numpy(),
        levels.cell_m,
        levels.cell_sigma_m.numpy(),
        np.asarray(camera.T_world_cam[:3, 3], dtype=np.float64),
        pixels / max(camera.K[0, 0], camera.K[1, 1]),
        np.asarray(levels.voxel_m, dtype=np.float64),
        camera.T_cam_world,
        planes,
        reach_per_sigma,
        camera.near,
        camera.far,
        torch.stack(levels.cell_start).numpy(),
        np.cumsum([0] + [s.n for s in levels.scenes[:-1]]).astype(np.int64),
    )
    index = torch.from_numpy(rows)
    return GaussianScene(*(t.index_select(0, index) for t in levels.flat.tensors()))
