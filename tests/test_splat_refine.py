"""Photometric refinement: wrong colours of seeded discs converge towards the views that recorded them."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from services.reconstruction.scene import splat_scene, splats_from_scene
from services.reconstruction.splat_refine import PhotometricRefineConfig, refine_splats, view_psnr
from services.reconstruction.splats import SplatSeedConfig, seed_splats
from services.reconstruction.views import View
from services.rendering.splat_raster import render_splats
from services.rendering.splats import GaussianScene, SplatCamera


def _wall_views(truth: GaussianScene, n: int = 4) -> list[View]:
    """Views of a textured wall at z = 1.5 m (camera looking along +z, OpenCV), rendered from ``truth``."""
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    views = []
    for x in np.linspace(-0.1, 0.1, n):
        T = np.eye(4)
        T[:3, 3] = (x, 0.0, 0.0)
        with torch.no_grad():
            out = render_splats(truth, SplatCamera(K, T, 64, 48), background=(0, 0, 0), backend="torch")
        rgb = (out.rgb.numpy() * 255 + 0.5).astype(np.uint8)
        depth = np.where(out.alpha.numpy() > 0.5, out.depth.numpy(), 0).astype(np.float32)
        views.append(View(rgb, depth, np.zeros(depth.shape, bool), K, T))
    return views


def test_refinement_recovers_colours_and_raises_psnr() -> None:
    torch.set_num_threads(1)
    wall = trimesh.Trimesh(
        vertices=[[-1.5, -1.2, 1.5], [1.5, -1.2, 1.5], [1.5, 1.2, 1.5], [-1.5, 1.2, 1.5]],
        faces=[[0, 2, 1], [0, 3, 2]],
    )
    wall.visual.vertex_colors = np.full((4, 4), 128, dtype=np.uint8)  # type: ignore[union-attr]
    seeded = seed_splats(wall, [], SplatSeedConfig(spacing_m=0.05))
    # ground truth: a colour pattern over the wall (stripes in x, gradient in y)
    truth = seeded.__class__(**{**seeded.__dict__})
    x, y = seeded.xyz[:, 0], seeded.xyz[:, 1]
    truth.rgb = np.stack([0.5 + 0.4 * np.sign(np.sin(6 * x)), 0.5 + 0.3 * y, np.full_like(x, 0.3)], axis=1)
    views = _wall_views(splat_scene(truth))
    start = splat_scene(seeded)  # uniform grey
    before = view_psnr(start, views[1])
    refined, report = refine_splats(start, views, PhotometricRefineConfig(iters=60, lr_colour=0.1))
    after = view_psnr(refined, views[1])
    print(f"\nPSNR {before:.1f} -> {after:.1f} dB; {report}")
    assert report["iters"] == 60 and report["l1_last"] < 0.5 * report["l1_first"]
    assert after > before + 6.0
    # the writer-side conversion keeps what was learned
    back = splat_scene(splats_from_scene(refined, seeded))
    assert abs(view_psnr(back, views[1]) - after) < 0.5


def test_zero_iterations_is_a_no_op() -> None:
    wall = trimesh.creation.box(extents=(1, 1, 1))
    wall.visual.vertex_colors = np.full((len(wall.vertices), 4), 200, dtype=np.uint8)
    scene = splat_scene(seed_splats(wall, [], SplatSeedConfig(spacing_m=0.1)))
    same, report = refine_splats(scene, [], PhotometricRefineConfig(iters=0))
    assert same is scene and report == {"iters": 0}
