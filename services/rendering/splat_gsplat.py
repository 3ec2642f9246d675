"""gsplat (CUDA) backend of the splat rasterizer: same inputs and outputs as
:func:`splat_raster.render_splats_torch`. ``gsplat`` is imported lazily and never required.

Mapping onto ``gsplat.rasterization`` (nerfstudio-project/gsplat, ``gsplat/rendering.py``):

* ``means`` (N, 3) world, ``quats`` (N, 4) wxyz (gsplat normalises), ``scales = exp(log_scales)``,
  ``opacities = sigmoid(logits)`` (N,), ``colors = sh`` (N, K, 3) with ``sh_degree``;
* ``viewmats`` (1, 4, 4) = world -> camera = ``inv(T_world_cam)`` (OpenCV optical, as gsplat expects);
* ``Ks`` (1, 3, 3): gsplat samples pixel (row j, column i) at ``(i + 0.5, j + 0.5)`` while our ``K``
  puts pixel centres at integer coordinates, so ``cx`` and ``cy`` are shifted by +0.5;
* ``render_mode="RGB+ED"`` (expected depth, like the torch backend), ``rasterize_mode="classic"``,
  ``eps2d=0.3`` (the 0.3 px^2 dilation), ``tile_size=16``, ``near_plane``/``far_plane`` from the camera;
* the background is composited here (``rgb + (1 - alpha) * background``), not by gsplat, because
  gsplat versions differ in the background shape they accept with depth channels.
"""

from __future__ import annotations

import importlib
import importlib.util
import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from services.rendering.splats import (
    GaussianScene,
    SplatCamera,
    SplatRender,
    active_sh_degree,
    background_colour,
)


class GsplatUnavailableError(RuntimeError):
    """The gsplat backend was asked for where it cannot run (no CUDA device, or gsplat not installed)."""


def gsplat_available() -> bool:
    """True when a CUDA device is visible to torch and the ``gsplat`` package is installed."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def _import_gsplat() -> Any:
    if not torch.cuda.is_available():
        raise GsplatUnavailableError(
            "the gsplat splat backend needs a CUDA GPU, but torch.cuda.is_available() is False "
            f"(torch {torch.__version__}); render with backend='torch' (CPU) or backend='auto'"
        )
    try:
        return importlib.import_module("gsplat")
    except ImportError as e:
        raise GsplatUnavailableError(
            f"the gsplat splat backend needs the 'gsplat' package ({e}); install it with "
            "'pip install gsplat' in an environment with a CUDA build of torch, or use backend='torch'"
        ) from e


def render_splats_gsplat(
    scene: GaussianScene,
    camera: SplatCamera,
    *,
    background: Tensor | Sequence[float] | None = None,
    sh_degree: int | None = None,
) -> SplatRender:
    """Render ``scene`` (world frame) from ``camera`` (OpenCV pinhole, ``T_world_cam``) with
    ``gsplat.rasterization`` on CUDA; outputs as :func:`splat_raster.render_splats_torch` (on the
    GPU). Raises :class:`GsplatUnavailableError` without CUDA or gsplat."""
    gsplat = _import_gsplat()
    degree = active_sh_degree(scene, sh_degree)
    t0 = time.perf_counter()
    dev = torch.device("cuda")
    s = scene.to(device=dev, dtype=torch.float32)
    bg = background_colour(background, s.means)
    viewmat = torch.as_tensor(camera.T_cam_world, dtype=torch.float32, device=dev)[None]
    K = torch.as_tensor(camera.K, dtype=torch.float32, device=dev).clone()
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    colors, alphas, meta = gsplat.rasterization(
        means=s.means,
        quats=s.quats_wxyz,
        scales=torch.exp(s.log_scales),
        opacities=torch.sigmoid(s.opacity_logits),
        colors=s.sh[:, : (degree + 1) ** 2],
        viewmats=viewmat,
        Ks=K[None],
        width=camera.width,
        height=camera.height,
        near_plane=camera.near,
        far_plane=camera.far,
        eps2d=0.3,
        sh_degree=degree,
        tile_size=16,
        render_mode="RGB+ED",
        rasterize_mode="classic",
        packed=False,
    )
    alpha = alphas[0, ..., 0]
    rgb = torch.clamp(colors[0, ..., :3] + (1.0 - alpha)[..., None] * bg, 0.0, 1.0)
    depth = colors[0, ..., 3]
    radii = meta.get("radii") if isinstance(meta, dict) else None
    n_visible = 0
    if isinstance(radii, Tensor):  # (1, N) in older gsplat, (1, N, 2) per axis in newer
        visible = radii > 0
        n_visible = int((visible.any(dim=-1) if visible.ndim == 3 else visible).sum())
    torch.cuda.synchronize()
    return SplatRender(
        rgb=rgb,
        alpha=alpha,
        depth=depth,
        backend="gsplat",
        n_visible=n_visible,
        n_pairs=int(meta.get("flatten_ids", torch.empty(0)).numel()) if isinstance(meta, dict) else 0,
        timings_ms={"total": 1e3 * (time.perf_counter() - t0)},
    )
