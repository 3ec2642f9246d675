"""The source scene from one demo: background mesh (TSDF) + 3D Gaussian splats, checked against held-out
head-camera views.

Chain: :func:`services.reconstruction.background.fuse_background` (FK + odometry poses, drift-corrected,
robot and objects masked out, TSDF, mesh) -> :func:`services.reconstruction.splats.seed_splats` (disc
Gaussians on the mesh, coloured from the fused views) -> :func:`services.reconstruction.completion.
complete_scene` (object footprints, floor, walls and ceiling no camera saw; splats and mesh cells with
their provenance) -> render the splats at head-camera frames that were *not* fused and compare with the
recorded RGB (PSNR over scene pixels).

Frames: everything is in the demo's odometry frame ``odom`` (z up, metres, the robot's start pose),
which is the source scene's world frame. Cameras are OpenCV optical.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
import trimesh
from numpy.typing import NDArray

from services.demo.reader import Bundle
from services.reconstruction.background import BackgroundConfig, BackgroundResult, fuse_background
from services.reconstruction.camera_poses import base_trajectory, camera_trajectories, joints_in_model_order
from services.reconstruction.compare import ComparisonRow, comparison_sheet, psnr
from services.reconstruction.completion import (
    OBSERVED,
    PROVENANCE_NAMES,
    UNOBSERVED,
    Completion,
    CompletionConfig,
    StandingPlace,
    complete_scene,
    erode,
    standing_places,
)
from services.reconstruction.splat_refine import PhotometricRefineConfig, refine_splats, render_view
from services.reconstruction.splats import SeededSplats, SplatSeedConfig, disc_scales, seed_splats
from services.reconstruction.unobserved import (
    ObservedSpace,
    UnobservedConfig,
    carve_objects,
    carve_robot,
    frontier_report,
)
from services.reconstruction.views import head_views, scene_pixels
from services.rendering.splat_ply import write_splats_ply
from services.rendering.splats import GaussianScene
from services.robots.model import Robot
from services.spec import ReconstructionSpec

FloatArray = NDArray[np.float64]
Progress = Callable[[str], None]

SCENE_MESH = "scene_mesh.ply"
SPLATS = "splats.ply"
CAMERA_POSES = "camera_poses.npz"
COMPARISON = "comparison.png"
COMPLETION = "completion.png"
UNOBSERVED_PNG = "unobserved.png"
REPORT = "report.json"


@dataclass(frozen=True)
class SceneConfig:
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    splats: SplatSeedConfig = field(default_factory=SplatSeedConfig)
    refine: PhotometricRefineConfig = field(default_factory=PhotometricRefineConfig)  # off by default
    completion: CompletionConfig = field(default_factory=CompletionConfig)
    unobserved: UnobservedConfig = field(default_factory=UnobservedConfig)
    held_out_views: int = 10  # head views left out of fusion, rendered and compared (PSNR)
    render_backend: Literal["auto", "torch", "gsplat"] = "auto"

    @classmethod
    def from_spec(cls, spec: ReconstructionSpec, seed: int) -> SceneConfig:
        """The background, splat, completion and unobserved-space settings of the task spec's
        ``reconstruction`` section, field by field; ``seed`` seeds the splats and their refinement."""
        return cls(
            background=BackgroundConfig(
                voxel_m=spec.voxel_m,
                frame_stride=spec.frame_stride,
                refine_poses=spec.refine_poses,
                fuse_cameras=spec.fuse_cameras,
            ),
            splats=SplatSeedConfig(spacing_m=spec.splat_spacing_m, seed=seed),
            refine=PhotometricRefineConfig(iters=spec.refine_splat_iters, seed=seed),
            held_out_views=spec.held_out_views,
            completion=CompletionConfig(
                footprints=spec.complete_footprints,
                structure=spec.complete_structure,
                inpainter=spec.completion_inpainter,
            ),
            unobserved=UnobservedConfig(floor_layer_m=spec.unobserved_floor_layer_m),
        )


@dataclass
class HeldOutView:
    frame: int
    psnr_db: float
    recorded: NDArray[np.uint8]
    rendered: NDArray[np.uint8]
    mask: NDArray[np.bool_]  # compared pixels: scene (not robot/objects) with a depth reading in range


@dataclass
class SceneResult:
    background: BackgroundResult
    splats: SeededSplats
    held_out: list[HeldOutView]
    T_odom_cam_odometry: FloatArray  # fused frames' poses before drift correction
    drift: DriftCorrection
    report: dict[str, Any]
    completion: Completion | None = None
    mesh_provenance: NDArray[np.uint8] | None = None  # per vertex of background.mesh (0 = observed)
    # observed / unobserved voxels with the demo robot's body carved (cfg.unobserved.enabled), for the
    # frontier (:func:`add_frontier`, once the objects are known)
    space: ObservedSpace | None = None
    driven_xy: FloatArray | None = None  # the demo's drift-corrected base path (N, 2), for pictures


def held_out_frames(bundle: Bundle, fused: Sequence[int], n: int, segments: Sequence[str]) -> list[int]:
    """``n`` frames of the fused segment kinds, evenly spread, none of them fused (fewer if too few)."""
    if n <= 0:
        return []
    taken = set(fused)
    pool = [
        k
        for s in bundle.manifest.segments
        if s.kind in segments
        for k in range(s.start, s.end)
        if k not in taken
    ]
    if len(pool) <= n:
        return pool
    return [pool[int(i)] for i in np.linspace(0, len(pool) - 1, n).round().astype(int)]


@dataclass(frozen=True)
class DriftCorrection:
    """Planar odometry-drift correction per frame, ``C(k) = T_odom_cam_refined(k) inv(T_odom_cam_rec(k))``
    at the fused frames and held from the last fused frame at or before any other frame (the first fused
    frame's before it). Odometry drifts only while the base moves, and in a contact segment it barely
    does: holding the correction of the navigation frame before the segment keeps it constant over the
    whole segment (a nearest-frame rule would jump halfway through it, dragging the object's track).
    ``T_odom_base = C @ T_odom_base_recorded`` for every camera and link of the robot, since the
    correction acts on the base."""

    frames: NDArray[np.int64]  # (M,) fused frames
    C: FloatArray  # (M, 4, 4)

    @classmethod
    def from_poses(
        cls, frames: Sequence[int], T_recorded: FloatArray, T_refined: FloatArray
    ) -> DriftCorrection:
        return cls(np.asarray(frames, dtype=np.int64), T_refined @ np.linalg.inv(T_recorded))

    def __call__(self, frames: Sequence[int] | NDArray[np.int64]) -> FloatArray:
        """``C`` (N, 4, 4) at ``frames``."""
        held = np.searchsorted(self.frames, np.asarray(frames), side="right") - 1
        return np.asarray(self.C[np.clip(held, 0, len(self.frames) - 1)])


def splat_scene(splats: SeededSplats) -> GaussianScene:
    """The seeded splats as a renderable :class:`GaussianScene` (degree-0 SH)."""
    from services.rendering.splat_ply import rgb_to_sh_dc

    op = np.clip(splats.opacity, 1e-6, 1 - 1e-6)
    arrays = (
        splats.xyz,
        np.log(splats.scales),
        splats.quat_wxyz,
        np.log(op / (1 - op)),
        rgb_to_sh_dc(splats.rgb)[:, None, :],
    )
    return GaussianScene(*(torch.as_tensor(a, dtype=torch.float32) for a in arrays))


def splats_from_scene(scene: GaussianScene, like: SeededSplats) -> SeededSplats:
    """``like`` with the Gaussian parameters of ``scene`` (e.g. after refinement; SH degree 0 colours,
    which may leave [0, 1] slightly: the PLY stores SH coefficients, not clipped colours)."""
    from services.rendering.splat_ply import sh_dc_to_rgb

    means, log_scales, quats, opacity, sh = (t.detach().cpu().double().numpy() for t in scene.tensors())
    return SeededSplats(
        xyz=means,
        normals=like.normals,
        rgb=sh_dc_to_rgb(sh[:, 0]),
        opacity=1.0 / (1.0 + np.exp(-opacity)),
        scales=np.exp(log_scales),
        quat_wxyz=quats / np.linalg.norm(quats, axis=1, keepdims=True),
        seen=like.seen,
        provenance=like.provenance,
    )


def navigation_standing_places(
    bundle: Bundle, frames: Sequence[int], T_odom_cam: FloatArray, erode_px: int = 3, stride: int = 2
) -> list[StandingPlace]:
    """Where the annotated objects stood in the fused head frames: each object's mask (eroded by
    ``erode_px``: edge pixels mix object and background depth) back-projected with the recorded depth at
    the frame's pose ``T_odom_cam``, every ``stride``-th pixel, grouped by segment (an object stands still
    within a navigation segment)."""
    from services.reconstruction.self_mask import intrinsics_matrix

    m = bundle.manifest
    cam = m.head_camera
    K = intrinsics_matrix(m.cameras[cam])
    seg_of = {k: i for i, sg in enumerate(m.segments) for k in range(sg.start, sg.end)}
    points: dict[tuple[str, int], list[FloatArray]] = {}
    for k, T in zip(frames, T_odom_cam, strict=True):
        depth = None
        for obj in m.object_names():
            mask = bundle.mask(cam, obj, k)
            if mask is None or not mask.any():
                continue
            if depth is None:
                depth = np.nan_to_num(bundle.depth_m(cam, k), nan=0.0)
            sel = erode(mask, erode_px)[::stride, ::stride] & (depth[::stride, ::stride] > 0)
            v, u = np.nonzero(sel)
            z = depth[::stride, ::stride][v, u].astype(np.float64)
            p = np.stack([(u * stride - K[0, 2]) / K[0, 0] * z, (v * stride - K[1, 2]) / K[1, 1] * z, z], 1)
            points.setdefault((obj, seg_of.get(int(k), -1)), []).append(p @ T[:3, :3].T + T[:3, 3])
    return standing_places({key: np.concatenate(p) for key, p in points.items()})


def add_completion(
    splats: SeededSplats, mesh: trimesh.Trimesh, completion: Completion, cfg: SplatSeedConfig, cell_m: float
) -> tuple[SeededSplats, trimesh.Trimesh, NDArray[np.uint8]]:
    """``splats`` and ``mesh`` with the completed surfaces appended, and the mesh's per-vertex provenance."""
    xyz, normals, rgb, quat, prov = completion.splat_arrays()
    n = len(xyz)
    out = SeededSplats(
        xyz=np.concatenate([splats.xyz, xyz]),
        normals=np.concatenate([splats.normals, normals]),
        rgb=np.concatenate([splats.rgb, rgb]),
        opacity=np.concatenate([splats.opacity, np.full(n, cfg.opacity)]),
        scales=np.concatenate([splats.scales, disc_scales(n, cell_m, cfg.sigma_per_spacing, cfg.thin_ratio)]),
        quat_wxyz=np.concatenate([splats.quat_wxyz, quat]),
        seen=np.concatenate([splats.seen, np.zeros(n, dtype=np.int32)]),
        provenance=np.concatenate([splats.provenance_or_observed(), prov]),
    )
    extra, extra_prov = completion.mesh()
    mesh, mesh_prov = appended(mesh, np.full(len(mesh.vertices), OBSERVED, dtype=np.uint8), extra, extra_prov)
    return out, mesh, mesh_prov


def appended(
    mesh: trimesh.Trimesh,
    provenance: NDArray[np.uint8],
    extra: trimesh.Trimesh,
    extra_provenance: NDArray[np.uint8],
) -> tuple[trimesh.Trimesh, NDArray[np.uint8]]:
    """``mesh`` with ``extra``'s faces appended (vertex colours, ``mesh``'s metadata) and the vertices'
    provenance; ``mesh`` itself when ``extra`` has no faces."""
    if not len(extra.faces):
        return mesh, provenance
    colours = np.concatenate(
        [np.asarray(mesh.visual.vertex_colors), np.asarray(extra.visual.vertex_colors)]  # type: ignore[union-attr]
    )
    merged = trimesh.Trimesh(
        np.concatenate([mesh.vertices, extra.vertices]),
        np.concatenate([mesh.faces, extra.faces + len(mesh.vertices)]),
        vertex_colors=colours,
        process=False,
    )
    merged.metadata.update(mesh.metadata)
    return merged, np.concatenate([provenance, extra_provenance])


def add_frontier(
    result: SceneResult,
    objects: Sequence[tuple[trimesh.Trimesh, FloatArray]],
    cfg: UnobservedConfig,
    progress: Progress | None = None,
) -> None:
    """Append the unobserved-space frontier to ``result``'s mesh (provenance ``UNOBSERVED``), once the task
    objects are known: ``objects`` are ``(mesh, T_odom_obj (N, 4, 4))`` of each demo object, whose volumes
    at those poses are carved first (they stood there and were moved). Reports into
    ``result.report["unobserved"]``; the observed-space grids are dropped. No-op without them."""
    space, result.space = result.space, None
    if space is None:
        return
    (progress or (lambda _m: None))("closing the unobserved space")
    t0 = time.perf_counter()
    space.report["object_carved_voxels"] = carve_objects(space, objects, cfg.object_margin_m)
    frontier = space.frontier(cfg)
    result.report["unobserved"] = frontier_report(space, frontier, time.perf_counter() - t0)
    prov = result.mesh_provenance
    if prov is None:
        prov = np.full(len(result.background.mesh.vertices), OBSERVED, dtype=np.uint8)
    grey = np.tile(np.array([[128, 128, 128, 255]], dtype=np.uint8), (len(frontier.vertices), 1))
    frontier = trimesh.Trimesh(frontier.vertices, frontier.faces, vertex_colors=grey, process=False)
    result.background.mesh, result.mesh_provenance = appended(
        result.background.mesh, prov, frontier, np.full(len(frontier.vertices), UNOBSERVED, dtype=np.uint8)
    )


def reconstruct_scene(
    bundle: Bundle, robot: Robot, cfg: SceneConfig | None = None, progress: Progress | None = None
) -> SceneResult:
    """Background mesh + splats of the demo's scene and their held-out comparison (module docstring).

    ``progress`` is called with a short message between steps (it may raise to abort, e.g. on cancel).
    """
    cfg = cfg or SceneConfig()
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    say("fusing the background")
    bg = fuse_background(bundle, robot, cfg.background, cfg.unobserved)
    cam = bundle.manifest.head_camera
    T_fused_raw = camera_trajectories(bundle, robot, frames=bg.frames, cameras=[cam])[cam]
    drift = DriftCorrection.from_poses(bg.frames, T_fused_raw, bg.T_odom_cam)
    space, bg.space = bg.space, None
    uc = cfg.unobserved
    if space is not None and uc.enabled:
        say("carving the robot's body out of the unobserved space")
        t_carve = time.perf_counter()
        carve_frames = np.arange(0, bundle.n_frames, max(1, uc.carve_stride))
        T_odom_base = drift(carve_frames) @ base_trajectory(bundle.states.base[carve_frames])
        joints = joints_in_model_order(robot, bundle.states)[carve_frames]
        space.report["robot_carved_voxels"] = carve_robot(
            space, robot, joints, T_odom_base, uc.carve_margin_m
        )
        space.report["robot_carve_s"] = round(time.perf_counter() - t_carve, 2)
    else:
        space = None
    t1 = time.perf_counter()
    say(f"seeding splats on {len(bg.mesh.faces)} faces")
    views, bg.views = bg.views, []  # the scene result need not hold every frame's images
    splats = seed_splats(bg.mesh, views, cfg.splats)
    refine_report: dict[str, Any] = {"iters": 0}
    if cfg.refine.iters > 0:
        say(f"refining {len(splats)} splats photometrically ({cfg.refine.iters} steps)")
        refined, refine_report = refine_splats(splat_scene(splats), views, cfg.refine, say)
        splats = splats_from_scene(refined, splats)
    del views
    completion: Completion | None = None
    mesh_prov: NDArray[np.uint8] | None = None
    cc = cfg.completion
    t_completion = time.perf_counter()
    if cc.footprints or cc.structure:
        say("completing what no camera saw")
        places = navigation_standing_places(bundle, bg.frames, bg.T_odom_cam) if cc.footprints else []
        far_rgb = bg.far_rgb.astype(np.float64) / 255.0
        completion = complete_scene(
            bg.mesh, splats.xyz, splats.normals, splats.rgb, places, cc, bg.far_points, far_rgb
        )
        splats, bg.mesh, mesh_prov = add_completion(splats, bg.mesh, completion, cfg.splats, cc.cell_m)
    t_completion = time.perf_counter() - t_completion
    t2 = time.perf_counter()
    held = held_out_frames(bundle, bg.frames, cfg.held_out_views, cfg.background.segments)
    held_out: list[HeldOutView] = []
    if held:
        say(f"rendering {len(held)} held-out views")
        T_raw = camera_trajectories(bundle, robot, frames=held, cameras=[cam])[cam]
        T_held = drift(held) @ T_raw
        scene = splat_scene(splats)
        with torch.no_grad():
            bcfg = cfg.background
            held_views = head_views(bundle, robot, held, T_held, bcfg.renderer, bcfg.self_mask_dilate_px)
            for k, view in zip(held, held_views, strict=True):
                rendered = render_view(scene, view, cfg.render_backend)
                mask = scene_pixels(view, cfg.background.max_depth_m)
                held_out.append(HeldOutView(k, psnr(view.rgb, rendered, mask), view.rgb, rendered, mask))
    t3 = time.perf_counter()
    values = [h.psnr_db for h in held_out]
    report = {
        "background": bg.report,
        "splats": {
            "count": len(splats),
            "coloured_from_views": round(float((splats.seen > 0).mean()), 3) if len(splats) else 0.0,
            "config": asdict(cfg.splats),
            "photometric_refinement": refine_report,
            "provenance": {
                name: int((splats.provenance_or_observed() == code).sum())
                for code, name in PROVENANCE_NAMES.items()
            },
        },
        "completion": None if completion is None else completion.report,
        "held_out": {
            "frames": [h.frame for h in held_out],
            "psnr_db": [round(v, 2) for v in values],
            "psnr_db_mean": round(float(np.mean(values)), 2) if values else None,
            "psnr_db_median": round(float(np.median(values)), 2) if values else None,
        },
        "timings_s": {
            "background": round(t1 - t0, 2),
            "splats": round(t2 - t1, 2),
            "held_out": round(t3 - t2, 2),
            "completion": round(t_completion, 2),
            "total": round(t3 - t0, 2),
        },
    }
    driven_xy = (drift(np.arange(bundle.n_frames)) @ base_trajectory(bundle.states.base))[:, :2, 3]
    return SceneResult(
        bg, splats, held_out, T_fused_raw, drift, report, completion, mesh_prov, space, driven_xy
    )


def write_scene(result: SceneResult, out: Path, comparison_rows: int = 4) -> dict[str, Path]:
    """Write the scene's files into ``out`` and return them by name: the mesh (PLY with vertex colours,
    odom frame), the splats (3DGS PLY), the fused camera poses (npz: ``frames``, ``T_odom_cam``
    drift-corrected, ``T_odom_cam_odometry`` raw, both of the head, and ``T_odom_cam/<camera>`` of every
    other fused camera at the same frames), a comparison sheet of held-out views and the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {name: out / name for name in (SCENE_MESH, SPLATS, CAMERA_POSES, REPORT)}
    mesh = result.background.mesh
    if result.mesh_provenance is not None:
        mesh = mesh.copy()
        mesh.vertex_attributes["provenance"] = result.mesh_provenance
    mesh.export(files[SCENE_MESH])
    s = result.splats
    write_splats_ply(
        files[SPLATS],
        s.xyz,
        s.normals,
        s.rgb,
        s.opacity,
        s.scales,
        s.quat_wxyz,
        extra={"provenance": s.provenance_or_observed().astype(np.float32)},
    )
    if s.provenance is not None and (s.provenance != OBSERVED).any():
        files[COMPLETION] = out / COMPLETION
        cv2.imwrite(str(files[COMPLETION]), provenance_image(s)[..., ::-1])
    if result.mesh_provenance is not None and (result.mesh_provenance == UNOBSERVED).any():
        files[UNOBSERVED_PNG] = out / UNOBSERVED_PNG
        image = unobserved_image(mesh, result.mesh_provenance, result.driven_xy)
        cv2.imwrite(str(files[UNOBSERVED_PNG]), image[..., ::-1])
    poses: dict[str, NDArray[Any]] = {
        "frames": np.asarray(result.background.frames),
        "T_odom_cam": result.background.T_odom_cam,
        "T_odom_cam_odometry": result.T_odom_cam_odometry,
    }
    poses.update({f"T_odom_cam/{c}": T for c, T in result.background.other_cameras.items()})
    np.savez_compressed(files[CAMERA_POSES], **poses)  # type: ignore[arg-type]
    if result.held_out and comparison_rows > 0:
        picks = np.linspace(0, len(result.held_out) - 1, min(comparison_rows, len(result.held_out)))
        rows = [
            ComparisonRow(f"frame {h.frame}: {h.psnr_db:.1f} dB", h.recorded, h.rendered, h.mask)
            for h in (result.held_out[int(i)] for i in picks.round().astype(int))
        ]
        files[COMPARISON] = out / COMPARISON
        cv2.imwrite(str(files[COMPARISON]), comparison_sheet(rows)[..., ::-1])
    files[REPORT].write_text(json.dumps(result.report, indent=2) + "\n")
    return files


PROVENANCE_TINT = {1: (60, 110, 255), 2: (255, 60, 60)}  # completed structure blue, footprints red


def provenance_image(splats: SeededSplats, px_m: float = 0.02, max_z_m: float = 1.9) -> NDArray[np.uint8]:
    """Debug image of what was completed: two top-down views (world x right, y up) of the splats, the
    left in their colours, the right with completed splats tinted (structure blue, footprints red).
    Splats above ``max_z_m`` (the ceiling) are left out so the floor shows; the highest splat below it
    wins a pixel."""
    prov = splats.provenance_or_observed()
    keep = splats.xyz[:, 2] < max_z_m
    xyz, rgb, prov = splats.xyz[keep], splats.rgb[keep], prov[keep]
    if not len(xyz):
        return np.zeros((8, 16, 3), dtype=np.uint8)
    lo = xyz[:, :2].min(axis=0)
    ij = np.floor((xyz[:, :2] - lo) / px_m).astype(np.int64)
    w, h = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    order = np.argsort(xyz[:, 2])  # later (higher) splats overwrite lower ones
    col, row = ij[order, 0], h - 1 - ij[order, 1]
    colour = np.zeros((h, w, 3), dtype=np.uint8)
    colour[row, col] = np.clip(rgb[order] * 255, 0, 255).astype(np.uint8)
    tinted = colour.copy()
    for code, tint in PROVENANCE_TINT.items():
        sel = prov[order] == code
        base = np.clip(rgb[order][sel] * 255, 0, 255)
        tinted[row[sel], col[sel]] = (0.35 * base + 0.65 * np.array(tint)).astype(np.uint8)
    gap = np.full((h, 4, 3), 255, dtype=np.uint8)
    return np.concatenate([colour, gap, tinted], axis=1)


def unobserved_image(
    mesh: trimesh.Trimesh,
    provenance: NDArray[np.uint8],
    driven_xy: FloatArray | None = None,
    px_m: float = 0.02,
    max_z_m: float = 1.9,
) -> NDArray[np.uint8]:
    """Top-down picture (world x right, y up) of where the planner treats space as unknown: the scene's
    surfaces in grey (the highest below ``max_z_m`` wins a pixel, brighter higher), the frontier of
    unobserved space over them coloured by height (orange at the floor layer to yellow at ``max_z_m``),
    and the demo's base path (``driven_xy`` (N, 2)) in white."""
    centres = mesh.triangles_center
    frontier = (provenance[mesh.faces] == UNOBSERVED).any(axis=1)
    keep = centres[:, 2] < max_z_m
    if not keep.any():
        return np.zeros((8, 8, 3), dtype=np.uint8)
    lo = centres[keep, :2].min(axis=0)
    hi = centres[keep, :2].max(axis=0)
    w, h = (np.floor((hi - lo) / px_m).astype(np.int64) + 1).tolist()
    img = np.zeros((h, w, 3), dtype=np.uint8)
    for sel, colour in ((keep & ~frontier, None), (keep & frontier, "height")):
        c = centres[sel]
        order = np.argsort(c[:, 2])
        ij = np.floor((c[order, :2] - lo) / px_m).astype(np.int64)
        z = np.clip(c[order, 2] / max_z_m, 0.0, 1.0)
        if colour is None:
            g = (60 + 120 * z).astype(np.uint8)
            rgb = np.stack([g, g, g], axis=1)
        else:
            rgb = np.stack([np.full_like(z, 255), 90 + 165 * z, 20 + 0 * z], axis=1).astype(np.uint8)
        img[h - 1 - ij[:, 1], ij[:, 0]] = rgb
    if driven_xy is not None and len(driven_xy):
        ij = np.floor((np.asarray(driven_xy)[:, :2] - lo) / px_m).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij[:, 0] < w) & (ij[:, 1] < h)
        img[h - 1 - ij[ok, 1], ij[ok, 0]] = 255
    return img
