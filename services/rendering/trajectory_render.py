"""Observations of a planned trajectory: per time step and camera, splat background + mesh foreground.

For frame ``k`` of a trajectory (already at the render rate, see
:func:`services.planning.trajectory.resample`) every camera's pose comes from forward kinematics of the
target robot at that frame's base and joints (``T_world_cam``, OpenCV optical, from the registry
mount), so a wrist camera sees its own gripper exactly where the foreground draws it. The background is
the world's Gaussian splats rendered at the camera's resolution (for small images a per-view
level-of-detail selection, :func:`services.rendering.splat_lod.select_lod`, and 8-pixel tiles); the
foreground the robot and the task objects at
their planned poses, supersampled ``fg_supersample`` times per axis; :func:`composite` joins them.
Per-part wall times accumulate in :attr:`TrajectoryRenderer.timings_ms` (``bg``, ``fg``, ``composite``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import trimesh
from numpy.typing import NDArray

from services.planning.trajectory import Trajectory
from services.rendering.cameras import RenderCamera, render_camera
from services.rendering.composite import composite
from services.rendering.foreground import DEFAULT_LIGHT, ForegroundRenderer, Light, PybulletForegroundRenderer
from services.rendering.foreground_numba import NumbaForegroundRenderer
from services.rendering.splat_composite_numba import numba_enabled
from services.rendering.splat_lod import LodLevels, build_lod_levels, select_lod
from services.rendering.splat_raster import Backend, render_splats
from services.rendering.splat_rows_numba import LANES
from services.rendering.splats import GaussianScene
from services.robots.kinematics import camera_pose
from services.robots.model import Robot

PostProcess = Callable[[NDArray[np.uint8]], NDArray[np.uint8]]


@dataclass(frozen=True)
class CameraFrame:
    """One camera at one step: ``rgb`` (H, W, 3) uint8, ``depth_mm`` (H, W) uint16 (0 = nothing),
    ``labels`` (H, W) uint8 foreground labels (see :class:`ForegroundRenderer.labels`), the pose used,
    and what covers each pixel: ``bg_alpha`` (H, W) the splats' accumulated opacity and ``fg_coverage``
    (H, W) the fraction of foreground samples in front of them (both in [0, 1]; a pixel where both are
    low shows the empty background colour: a hole, see :func:`holes`)."""

    rgb: NDArray[np.uint8]
    depth_mm: NDArray[np.uint16]
    labels: NDArray[np.uint8]
    T_world_cam: NDArray[np.float64]
    bg_alpha: NDArray[np.float32] | None = None
    fg_coverage: NDArray[np.float32] | None = None


HOLE_ALPHA = 0.5  # a pixel less than half covered by splats and foreground shows mostly the empty colour


def holes(frame: CameraFrame) -> NDArray[np.bool_]:
    """(H, W) pixels of ``frame`` that neither the background splats nor the foreground cover (accumulated
    splat opacity and foreground coverage both below :data:`HOLE_ALPHA`): measured from the render alone,
    so it works on worlds without ground truth."""
    if frame.bg_alpha is None or frame.fg_coverage is None:
        raise ValueError("this frame was made without coverage (bg_alpha, fg_coverage)")
    return np.asarray((frame.bg_alpha < HOLE_ALPHA) & (frame.fg_coverage < HOLE_ALPHA), dtype=bool)


ForegroundBackend = Literal["pybullet", "numba"]

SMALL_IMAGE_PX = 320  # the torch compositor uses 8-pixel tiles up to this size per side (see tile_of)


# policy-resolution backgrounds: merged splats stand in for the originals up to this screen size (px);
# 3 px kept >= 31 dB against the full scene on the exported houses at 224x224 (services/rendering/splat_lod)
POLICY_LOD_PIXELS = 3.0


@dataclass(frozen=True)
class RenderConfig:
    """``sizes``: camera name -> (width, height) rendered. ``lod_pixels``: camera name -> the screen size
    (pixels) up to which merged splats may stand in for the originals (absent or 0 = the full scene); the
    levels are built once, ``lod_levels`` of them from ``lod_base_voxel_m``. ``tile``: camera name ->
    rasterizer tile edge (default: :meth:`tile_of`). ``fg_backend``: the foreground renderer
    (:class:`ForegroundRenderer`), pybullet's (EGL, :class:`PybulletForegroundRenderer`) or the CPU
    rasterizer (:class:`NumbaForegroundRenderer`, the same images at a fraction of the cost)."""

    sizes: dict[str, tuple[int, int]]
    fg_supersample: int = 2
    lod_pixels: dict[str, float] = field(default_factory=dict)
    lod_base_voxel_m: float = 0.02
    lod_levels: int = 3
    tile: dict[str, int] = field(default_factory=dict)
    labels: bool = True  # foreground labels (robot / object) in CameraFrame.labels; False skips a pass
    backend: Backend = "auto"
    background_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fg_backend: ForegroundBackend = "numba"

    @classmethod
    def for_resolution(cls, resolution: str, sizes: dict[str, tuple[int, int]], cuda: bool) -> RenderConfig:
        """The settings of the task spec's ``render.resolution`` mode: policy images get a level-of-detail
        background (on the CPU) and a 2x supersampled, anti-aliased foreground; full-resolution ones the
        full scene (gsplat on CUDA). No foreground labels: the videos need only the composite."""
        policy = resolution == "policy" and not cuda
        return cls(
            sizes=sizes,
            fg_supersample=2 if resolution == "policy" else 1,
            lod_pixels=dict.fromkeys(sizes, POLICY_LOD_PIXELS) if policy else {},
            labels=False,
            backend="gsplat" if cuda else "torch",
        )

    def tile_of(self, camera: str) -> int:
        """With the compiled compositor its lane width (8: the row-vectorised kernel, ~3x the 16-px scalar
        one at every size); for the torch one 8 for small images, else 16."""
        if camera in self.tile:
            return self.tile[camera]
        if numba_enabled():
            return LANES
        w, h = self.sizes[camera]
        return 8 if max(w, h) <= SMALL_IMAGE_PX else 16


def depth_to_mm(depth_m: NDArray[np.floating]) -> NDArray[np.uint16]:
    """Metres (0 or non-finite = nothing) to uint16 millimetres, 0 = nothing, clipped at 65.535 m."""
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0)
    return np.clip(np.rint(d * 1000.0), 0, 65535).astype(np.uint16)


class TrajectoryRenderer:
    """Renders frames of trajectories of one robot in one world (splats + object meshes)."""

    def __init__(
        self,
        robot: Robot,
        splats: GaussianScene,
        objects: dict[str, trimesh.Trimesh],
        config: RenderConfig,
    ):
        unknown = sorted(set(config.sizes) - set(robot.spec.cameras))
        if unknown:
            raise ValueError(
                f"robot {robot.id} has no camera(s) {unknown}; it has {sorted(robot.spec.cameras)}"
            )
        self.robot = robot
        self.data = robot.new_data()
        self.config = config
        self.cameras: dict[str, RenderCamera] = {
            name: render_camera(name, robot.camera(name), w, h) for name, (w, h) in config.sizes.items()
        }
        self.splats = splats.trimmed_sh()  # zero higher SH bands: same image, less to copy and evaluate
        self.levels: LodLevels | None = None
        if any(config.lod_pixels.get(c, 0.0) > 0 for c in self.cameras):
            self.levels = build_lod_levels(self.splats, config.lod_base_voxel_m, config.lod_levels)
        self._last_n: dict[str, int] = dict.fromkeys(self.cameras, splats.n)
        self.foreground: ForegroundRenderer = (
            NumbaForegroundRenderer(robot, objects)
            if config.fg_backend == "numba"
            else PybulletForegroundRenderer(robot, objects)
        )
        self.labels = self.foreground.labels
        self.timings_ms: dict[str, float] = {"bg": 0.0, "fg": 0.0, "composite": 0.0}
        self.n_views = 0

    def close(self) -> None:
        self.foreground.close()

    def reset_timings(self) -> None:
        """Start :attr:`timings_ms` and :attr:`n_views` afresh (a renderer kept for the next trajectory)."""
        self.timings_ms = dict.fromkeys(self.timings_ms, 0.0)
        self.n_views = 0

    def estimated_bytes(self) -> int:
        """The splats (and their level-of-detail copies) several times over, plus the foreground's meshes."""
        s = self.splats
        tensors = (s.means, s.log_scales, s.quats_wxyz, s.opacity_logits, s.sh)
        return int(3 * sum(t.element_size() * t.nelement() for t in tensors) + 64 * (1 << 20))

    def __enter__(self) -> TrajectoryRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def n_splats(self, camera: str) -> int:
        """Splats of ``camera``'s last background (after the level-of-detail selection)."""
        return self._last_n[camera]

    def _background_scene(self, name: str, T_world_cam: NDArray[np.float64]) -> GaussianScene:
        px = float(self.config.lod_pixels.get(name, 0.0))
        if px <= 0 or self.levels is None:
            return self.splats
        return select_lod(self.levels, self.cameras[name].splat_camera(T_world_cam), px)

    def pose_state(self, traj: Trajectory, k: int) -> dict[str, NDArray[np.float64]]:
        """Pose the foreground at frame ``k`` and return ``T_world_cam`` per camera (FK)."""
        if traj.robot_id != self.robot.id:
            raise ValueError(f"trajectory is for robot {traj.robot_id!r}, renderer for {self.robot.id!r}")
        joints = dict(zip(traj.joint_names, traj.joints[k], strict=True))
        q_joints = np.array([joints[n] for n in self.robot.joint_names])
        self.foreground.set_state(
            traj.base[k],
            joints,
            {a: float(g[k]) for a, g in traj.grippers.items()},
            {o: T[k] for o, T in traj.objects.items()},
        )
        q = self.robot.q(traj.base[k], q_joints)
        return {name: camera_pose(self.robot, self.data, q, name) for name in self.cameras}

    def render_view(self, name: str, T_world_cam: NDArray[np.float64], light: Light) -> CameraFrame:
        """Background, foreground (as posed by :meth:`pose_state`) and composite of one camera."""
        cam = self.cameras[name]
        t0 = time.perf_counter()
        with torch.no_grad():
            scene = self._background_scene(name, T_world_cam)
            self._last_n[name] = scene.n
            bg = render_splats(
                scene,
                cam.splat_camera(T_world_cam),
                background=self.config.background_rgb,
                backend=self.config.backend,
                tile=self.config.tile_of(name),
            )
        bg_rgb = bg.rgb.detach().cpu().numpy()
        bg_depth = bg.depth.detach().cpu().numpy()
        bg_alpha = bg.alpha.detach().cpu().numpy()
        t1 = time.perf_counter()
        s = max(1, int(self.config.fg_supersample))
        fg = self.foreground.render(
            cam.supersampled(s) if s > 1 else cam, T_world_cam, light, self.config.labels
        )
        t2 = time.perf_counter()
        comp = composite(bg_rgb, bg_depth, fg.rgb, fg.depth, fg.labels, factor=s)
        depth_mm = depth_to_mm(comp.depth)
        t3 = time.perf_counter()
        self.timings_ms["bg"] += (t1 - t0) * 1e3
        self.timings_ms["fg"] += (t2 - t1) * 1e3
        self.timings_ms["composite"] += (t3 - t2) * 1e3
        self.n_views += 1
        return CameraFrame(
            comp.rgb,
            depth_mm,
            comp.labels,
            np.asarray(T_world_cam),
            bg_alpha.astype(np.float32),
            comp.coverage,
        )

    def render_step(
        self, traj: Trajectory, k: int, light: Light = DEFAULT_LIGHT, post: PostProcess | None = None
    ) -> dict[str, CameraFrame]:
        """Every camera at frame ``k``; ``post`` (e.g. colour jitter) is applied to each RGB image."""
        poses = self.pose_state(traj, k)
        out = {}
        for name in self.cameras:
            f = self.render_view(name, poses[name], light)
            if post is not None:
                t0 = time.perf_counter()
                f = dataclasses.replace(f, rgb=post(f.rgb))
                self.timings_ms["composite"] += (time.perf_counter() - t0) * 1e3
            out[name] = f
        return out
