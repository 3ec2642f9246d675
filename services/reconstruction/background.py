"""Background (scene) reconstruction from one demo: FK + odometry camera poses, robot self-masks and
object masks removed, the remaining RGB-D fused into a TSDF, a vertex-coloured mesh extracted.

Cameras: the head camera drives the fusion (and the drift correction); with ``fuse_cameras="all"``
(default) every other camera of the bundle (the wrists) is fused after it at the same frames, posed by
FK + odometry and that frame's head drift correction (odometry drifts in the base only, so one planar
correction serves every camera on the robot). In the navigation posture the wrists look at upper walls
and the ceiling, which the head never sees. A camera whose bundle has no masks of an object it sees
would fuse that object into the scene: such a camera must come with masks (the recorder writes them
for every camera).

Frames: the mesh and the camera poses are in the bundle's odometry frame ``odom`` (z up, metres; the
robot's start pose, see :mod:`services.reconstruction.camera_poses`). With ``refine_poses`` (default) the
odometry's planar drift is corrected while fusing: each frame after the first is registered to the TSDF
fused so far by SE(2) point-to-plane ICP (:mod:`services.reconstruction.pose_refine`) and fused with its
corrected pose; without it the mesh inherits the drift.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.demo.reader import Bundle
from services.reconstruction.camera_poses import camera_trajectories
from services.reconstruction.pose_refine import DriftCorrector, PoseRefineConfig, TSDFSurface
from services.reconstruction.self_mask import intrinsics_matrix
from services.reconstruction.tsdf import TSDFVolume, bounds_from_frames, extract_mesh
from services.reconstruction.unobserved import ObservedSpace, UnobservedConfig, carve_rays, free_depth
from services.reconstruction.views import View, camera_views, head_views
from services.robots.model import Robot


@dataclass(frozen=True)
class BackgroundConfig:
    """Knobs of :func:`fuse_background` (lengths in metres)."""

    voxel_m: float = 0.02
    frame_stride: int = 4  # every n-th frame of the fused segments
    segments: tuple[str, ...] = ("navigation",)  # segment kinds whose head frames are fused
    self_mask_dilate_px: int = 2  # robot-mask margin for edge pixels and small joint errors
    max_depth_m: float = 4.0
    far_depth_m: float = 8.0  # readings in (max_depth_m, far_depth_m] are kept as far points, not fused
    far_stride_px: int = 6
    renderer: Literal["auto", "egl", "tiny"] = "auto"
    fuse_cameras: Literal["all", "head"] = "all"  # "all": the wrists too, after the head (module docstring)
    # TSDF weight of a non-head frame: where the head saw a surface it keeps it (its views are the
    # registered, farther and so less parallax-prone ones), where it never looked the wrists make it
    other_camera_weight: float = 0.25
    refine_poses: bool = True  # correct planar odometry drift by frame-to-model ICP while fusing
    refine: PoseRefineConfig = field(default_factory=PoseRefineConfig)


@dataclass
class BackgroundResult:
    mesh: trimesh.Trimesh  # odom frame, vertex colours
    frames: list[int]  # fused head-camera frames
    T_odom_cam: NDArray[np.float64]  # (len(frames), 4, 4), OpenCV optical; drift-corrected if refined
    views: list[View]  # the fused views (RGB-D, ignore masks) at the poses above; drop them when done
    report: dict[str, Any] = field(default_factory=dict)
    # the other fused cameras: name -> T_odom_cam (len(frames), 4, 4) at the same frames, drift-corrected
    other_cameras: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    # scene points (odom) and colours (uint8) seen beyond max_depth_m (up to far_depth_m), subsampled: too
    # noisy to fuse, enough to tell where far walls stand and what colour they are
    far_points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    far_rgb: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    # which voxels the cameras saw free, saw behind a surface, or never saw (the unobserved-space frontier's
    # input, :mod:`services.reconstruction.unobserved`); dropped once the frontier is made
    space: ObservedSpace | None = None


def fuse_background(
    bundle: Bundle,
    robot: Robot,
    cfg: BackgroundConfig | None = None,
    unobserved: UnobservedConfig | None = None,
) -> BackgroundResult:
    """Fuse the cameras' views of the static scene into a mesh (see the module docstring).

    Pixels of the robot (rendered at the recorded joint state) and of every annotated object are left
    out, so neither becomes part of the scene, nor of the drift registration. With ``cfg.refine_poses``
    each frame after the first is registered to the volume fused so far and fused at its corrected pose
    (:class:`services.reconstruction.pose_refine.DriftCorrector`); ``T_odom_cam`` then holds the refined
    poses and ``report["pose_refine"]`` the frames refined/rejected, the corrections and the ICP time.
    Raises :class:`ValueError` when no frame qualifies.
    """
    cfg = cfg or BackgroundConfig()
    m = bundle.manifest
    cam = m.head_camera
    info = m.cameras[cam]
    frames = [
        k for s in m.segments if s.kind in cfg.segments for k in range(s.start, s.end, cfg.frame_stride)
    ]
    if not frames:
        raise ValueError(f"no {'/'.join(cfg.segments)} frames to fuse in this bundle")
    t0 = time.perf_counter()
    others = [c for c in m.cameras if c != cam] if cfg.fuse_cameras == "all" else []
    T_raw = camera_trajectories(bundle, robot, frames=frames, cameras=[cam, *others])
    T_odom_cam = T_raw[cam].copy()
    K = intrinsics_matrix(info)
    views = head_views(bundle, robot, frames, T_odom_cam, cfg.renderer, cfg.self_mask_dilate_px)
    other_views = {
        c: camera_views(bundle, robot, c, frames, T_raw[c], cfg.renderer, cfg.self_mask_dilate_px)
        for c in others
    }
    masks_s = time.perf_counter() - t0
    every = [*views, *(v for vs in other_views.values() for v in vs)]
    lo, hi = bounds_from_frames([(v.depth, v.K, v.T_world_cam) for v in every], max_depth_m=cfg.max_depth_m)
    volume = TSDFVolume(lo, hi, voxel_m=cfg.voxel_m, max_depth_m=cfg.max_depth_m)
    corrector = DriftCorrector(cfg.refine) if cfg.refine_poses else None
    model = TSDFSurface(volume, min_weight=cfg.refine.min_weight)
    for n, v in enumerate(views):
        if corrector is not None and n > 0:  # the first frame seeds the model (odometry is exact there)
            T_odom_cam[n] = (
                corrector.correct(v.depth, K, T_odom_cam[n], model, ignore=v.ignore) @ T_odom_cam[n]
            )
            views[n] = v._replace(T_world_cam=T_odom_cam[n])
        volume.integrate(v.depth, v.rgb, K, T_odom_cam[n], ignore=v.ignore)
    # the head's planar correction per frame, C = T_refined inv(T_raw), moves every camera on the robot
    C = T_odom_cam @ np.linalg.inv(T_raw[cam])
    other_poses: dict[str, NDArray[np.float64]] = {}
    for c, vs in other_views.items():
        other_poses[c] = C @ T_raw[c]
        for n, v in enumerate(vs):
            vs[n] = v._replace(T_world_cam=other_poses[c][n])
            volume.integrate(
                v.depth, v.rgb, v.K, other_poses[c][n], ignore=v.ignore, weight=cfg.other_camera_weight
            )
        views.extend(vs)
    far, far_rgb = far_points(views, cfg.max_depth_m, cfg.far_depth_m, cfg.far_stride_px)
    mesh = extract_mesh(volume)
    space = None
    if unobserved is not None and unobserved.enabled:
        space = ObservedSpace.from_volume(volume)
        if unobserved.carve_rays:
            t_rays = time.perf_counter()
            rays = (
                (free_depth(v.depth, cfg.far_depth_m, v.ignore, cfg.max_depth_m), v.K, v.T_world_cam)
                for v in views
            )
            space.report["ray_carved_voxels"] = carve_rays(
                space, rays, unobserved.ray_margin_m, unobserved.ray_margin_rel
            )
            space.report["ray_carve_s"] = round(time.perf_counter() - t_rays, 2)
    report = {
        "camera": cam,
        "cameras": [cam, *others],
        "frames": len(frames),
        "voxel_m": cfg.voxel_m,
        "volume_dims": list(volume.dims),
        "volume_mb": round(volume.nbytes / 1e6, 1),
        "ignored_pixels_per_frame": round(
            sum(int(v.ignore.sum()) for v in views[: len(frames)]) / len(frames)
        ),
        "poses_and_masks_s": round(masks_s, 2),
        "integrate_s": round(volume.integrate_s, 2),
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        **{k: v for k, v in mesh.metadata.get("tsdf", {}).items() if k in ("watertight", "n_components")},
    }
    if corrector is not None:
        report["pose_refine"] = corrector.report()
    report["far_points"] = len(far)
    return BackgroundResult(mesh, frames, T_odom_cam, views, report, other_poses, far, far_rgb, space)


def far_points(
    views: list[View], near_m: float, far_m: float, stride: int
) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """World points and colours of every ``stride``-th scene pixel (not ignored) of ``views`` whose depth
    lies in ``(near_m, far_m]``."""
    pts, cols = [], []
    for v in views:
        d = np.nan_to_num(v.depth[::stride, ::stride], nan=0.0)
        sel = (d > near_m) & (d <= far_m) & ~v.ignore[::stride, ::stride]
        r, c = np.nonzero(sel)
        z = d[r, c].astype(np.float64)
        K = v.K
        p_cam = np.stack([(c * stride - K[0, 2]) / K[0, 0] * z, (r * stride - K[1, 2]) / K[1, 1] * z, z], 1)
        pts.append(p_cam @ v.T_world_cam[:3, :3].T + v.T_world_cam[:3, 3])
        cols.append(v.rgb[::stride, ::stride][r, c])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)
