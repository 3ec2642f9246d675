"""Render processes for the simulated recorder: world + robot in pybullet, one frame at a time.

Each process owns one pybullet DIRECT client with the EGL plugin (TinyRenderer
fallback), the spawned layout and the robot. A frame job carries the true
state; the result holds, per camera, the noisy RGB (uint8), noisy depth
(uint16 mm), and the segmentation (int32 body ids). Camera poses come from
pinocchio FK (OpenCV optical frame) and are converted to OpenGL in
services.rendering.gl, the one place that knows both conventions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
from numpy.typing import NDArray

from services.demo.sim.layout import house_layout
from services.demo.sim.sensors import ideal_depth_mm, simulate_depth, simulate_rgb
from services.demo.sim.world import SpawnedWorld, render_kwargs, spawn_world
from services.rendering.egl import disable_egl, enable_egl, renderer
from services.rendering.gl import linearize_depth, projection_matrix_gl, to_pybullet, view_matrix_gl
from services.robots.kinematics import camera_pose
from services.robots.model import Robot, camera_intrinsics, load_robot
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state
from services.robots.spec import CameraMount

RNG_RENDER = 104  # leading tag of the per-frame sensor-noise streams (see record.RNG_SCRIPT)


@dataclass(frozen=True)
class CameraSetup:
    name: str
    mount: CameraMount  # resolution already set to the recording's
    # segmentation is an extra render pass (~50 ms at 640x400 on llvmpipe): only where masks are kept
    segmentation: bool = True


@dataclass(frozen=True)
class WorkerConfig:
    robot_id: str
    layout_id: int
    layout_seed: int
    asset_root: str
    cameras: tuple[CameraSetup, ...]
    noise_seed: int
    sensor_noise: bool = True


@dataclass(frozen=True)
class FrameJob:
    frame: int
    base: NDArray[np.float64]
    joints: NDArray[np.float64]
    grippers: dict[str, float]
    object_poses: dict[str, NDArray[np.float64]]
    gains: dict[str, NDArray[np.float64]]  # camera -> (3,) RGB gains of this frame (its own auto exposure)


@dataclass
class FrameResult:
    frame: int
    rgb: dict[str, NDArray[np.uint8]]
    depth_mm: dict[str, NDArray[np.uint16]]
    seg: dict[str, NDArray[np.int32]]  # only cameras with segmentation


class RobotScene:
    """A pybullet client holding the layout and the robot, posed per frame."""

    def __init__(self, cfg: WorkerConfig):
        self.cfg = cfg
        self.robot: Robot = load_robot(cfg.robot_id)
        self.data = self.robot.new_data()
        self.client = p.connect(p.DIRECT)
        try:
            enable_egl(self.client)
            layout = house_layout(cfg.layout_id, cfg.layout_seed)
            asset_dir = Path(cfg.asset_root) / f"worker-{os.getpid()}-{self.client}"
            self.world: SpawnedWorld = spawn_world(self.client, layout, asset_dir)
            self.robot_body, self.joint_index = load_pybullet_robot(self.client, self.robot)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        disable_egl(self.client)
        p.disconnect(self.client)

    def set_state(self, job: FrameJob) -> None:
        values = dict(zip(self.robot.joint_names, job.joints, strict=True))
        for arm, closure in job.grippers.items():
            values.update(self.robot.gripper_joint_values(arm, closure))
        set_pybullet_state(self.client, self.robot_body, self.joint_index, job.base, values)
        for name, T in job.object_poses.items():
            if name in self.world.objects:
                self.world.set_object_pose(name, T)

    def render_camera(
        self, cam: CameraSetup, T_world_cam: NDArray[np.float64], K: NDArray[np.float64] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB, z-depth (metres) and segmentation of ``cam`` at ``T_world_cam``; ``K`` overrides the mount's
        intrinsics (a ground truth for the render stage's cameras, whose pixels need not be square)."""
        m = cam.mount
        K = camera_intrinsics(m) if K is None else np.asarray(K, dtype=np.float64)
        view = to_pybullet(view_matrix_gl(T_world_cam))
        proj = to_pybullet(projection_matrix_gl(K, m.width, m.height, m.near_m, m.far_m))
        kwargs = render_kwargs(renderer(self.client))
        if not cam.segmentation:
            kwargs["flags"] = p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, seg = p.getCameraImage(
            m.width, m.height, viewMatrix=view, projectionMatrix=proj, physicsClientId=self.client, **kwargs
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(m.height, m.width, 4)[..., :3]
        depth = linearize_depth(np.asarray(zbuf).reshape(m.height, m.width), m.near_m, m.far_m)
        return rgb, depth, np.asarray(seg, dtype=np.int32).reshape(m.height, m.width)

    def render(self, job: FrameJob) -> FrameResult:
        self.set_state(job)
        q = self.robot.q(job.base, job.joints)
        out = FrameResult(job.frame, {}, {}, {})
        for k, cam in enumerate(self.cfg.cameras):
            T = camera_pose(self.robot, self.data, q, cam.name)
            rgb, depth, seg = self.render_camera(cam, T)
            rng = np.random.default_rng([RNG_RENDER, self.cfg.noise_seed, job.frame, k])
            fx = float(camera_intrinsics(cam.mount)[0, 0])
            if self.cfg.sensor_noise:
                out.rgb[cam.name] = simulate_rgb(rgb, job.gains[cam.name], rng)
                out.depth_mm[cam.name] = simulate_depth(
                    depth, fx, cam.mount.depth_min_m, cam.mount.depth_max_m, rng
                )
            else:
                out.rgb[cam.name] = rgb.copy()
                out.depth_mm[cam.name] = ideal_depth_mm(depth, cam.mount.depth_min_m, cam.mount.depth_max_m)
            if cam.segmentation:
                out.seg[cam.name] = seg
        return out


_scene: RobotScene | None = None


def init_worker(cfg: WorkerConfig) -> None:
    global _scene
    _scene = RobotScene(cfg)


def close_worker() -> None:
    global _scene
    if _scene is not None:
        _scene.close()
        _scene = None


def render_frame(job: FrameJob) -> FrameResult:
    assert _scene is not None, "init_worker was not called in this process"
    return _scene.render(job)
