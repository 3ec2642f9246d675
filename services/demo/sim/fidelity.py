"""Renders of a reconstructed source world against the simulator's ground truth of the same state.

Method: a state (robot base, joints, grippers, task-object poses) in the reconstructed world is rendered
twice at the render stage's own cameras (intrinsics from :mod:`services.rendering.cameras`, which need not
have square pixels): by the product's renderer (:class:`TrajectoryRenderer`: the world's splats, the robot
and the reconstructed object meshes, no colour jitter) and by the simulator (:class:`RobotScene`: the true
house, robot and object meshes, no sensor noise). The pair gives, per camera, the pixels to compare (not
the robot in either image), the render's holes (neither splats nor foreground cover the pixel) and the
demo's object footprints (pixels showing the true surface where a demo object stood, with no object there
now), pooled by :class:`services.rendering.image_metrics.ViewStats`.

Frames: the reconstruction's world ``src`` is the demo's odometry frame at its first frame (drift
corrected); the simulator's is ``world``; ``T_world_src`` is the sidecar's ``T_world_odom`` (odometry is
exact at frame 0). A task object's pose in ``src`` is given in its canonical frame (the first contact
segment's track, :mod:`services.planning.source_task`); the simulator poses its body frame:
``T_canon_sim = inv(T_src_canon(f0)) inv(T_world_src) T_world_sim(f0)`` at ``f0``, the first frame of the
object's first contact segment (a rigid offset, so it holds at every frame). Cameras are OpenCV optical.

Footprints: each demo object's pybullet bounding box (xy rectangle, bottom height) where it stood at the
demo's first and last frame; a yawed object's rectangle is a little larger than the object.

Failure modes: the object offset carries the tracker's error at ``f0``; objects of the house that are no
task object stay where they stood at the demo's first frame (the reconstruction has them in its
background); a state the robot cannot take in the true house (a planned path through an unobserved
wall) is rendered anyway: the comparison measures the images, not feasibility.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from shapely import contains_xy
from shapely.geometry import MultiPoint

from services.demo.sim.record import load_ground_truth
from services.demo.sim.render_worker import CameraSetup, FrameJob, RobotScene, WorkerConfig
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory
from services.rendering.foreground import DEFAULT_LIGHT, ROBOT_LABEL
from services.rendering.splats import GaussianScene
from services.rendering.trajectory_render import CameraFrame, RenderConfig, TrajectoryRenderer, holes
from services.robots.model import Robot

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FOOTPRINT_Z_TOL_M = 0.03  # a surface point this close to an object's standing height lies beneath it
GT_FAR_M = 30.0  # the simulator's far plane: beyond any room, unlike a depth sensor's range


@dataclass
class ViewPair:
    """One camera at one state: truth and ours (RGB uint8, z-depth metres, inf/0 = none) and masks."""

    camera: str
    truth_rgb: NDArray[np.uint8]
    ours_rgb: NDArray[np.uint8]
    truth_depth_m: NDArray[np.float32]
    ours_depth_m: NDArray[np.float32]
    compared: BoolArray  # not the robot in either image
    holes: BoolArray  # the render's uncovered pixels
    footprint: BoolArray  # compared pixels on the true surface beneath a demo object's standing place
    scene: BoolArray  # compared pixels that show the world itself: no object in either image


def planar(T: FloatArray) -> FloatArray:
    """``(x, y, yaw)`` of a z-up 4x4 pose."""
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def planar_matrix(b: FloatArray) -> FloatArray:
    c, s = np.cos(b[2]), np.sin(b[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = b[0], b[1]
    return T


@dataclass(frozen=True)
class Footprint:
    """Where a demo object stood: its convex hull in the world's xy plane and its bottom height."""

    name: str
    hull_xy: FloatArray  # (M, 2)
    bottom_z: float

    def contains(self, p_world: FloatArray) -> BoolArray:
        poly = MultiPoint([tuple(q) for q in self.hull_xy]).convex_hull
        near = np.abs(p_world[:, 2] - self.bottom_z) < FOOTPRINT_Z_TOL_M
        inside = np.zeros(len(p_world), dtype=bool)
        if near.any():
            inside[near] = contains_xy(poly, p_world[near, 0], p_world[near, 1])
        return inside


def canonical_to_sim(source: SourceTask, arrays: dict[str, np.ndarray]) -> dict[str, FloatArray]:
    """``T_canon_sim`` per task object (module docstring)."""
    T_world_src = arrays["T_world_odom"]
    out: dict[str, FloatArray] = {}
    for c in source.contacts:
        if c.object in out:
            continue
        f0 = int(c.frames[0])
        T_world_sim = arrays[f"T_world_obj/{c.object}"][f0]
        out[c.object] = np.linalg.inv(c.T_world_obj[0]) @ np.linalg.inv(T_world_src) @ T_world_sim
    return out


def demo_path_trajectory(
    robot: Robot, source: SourceTask, gt_dir: Path, grippers: dict[str, FloatArray], frames: list[int]
) -> Trajectory:
    """The demo's true states at ``frames`` as a trajectory in ``src`` (base and joints from the ground
    truth, objects mapped to their canonical frames), for rendering along the demo's own path."""
    _, arrays = load_ground_truth(gt_dir)
    T_src_world = np.linalg.inv(arrays["T_world_odom"])
    idx = np.asarray(frames, dtype=np.int64)
    base = np.stack([planar(T_src_world @ planar_matrix(b)) for b in arrays["base_world"][idx]])
    T_canon_sim = canonical_to_sim(source, arrays)
    objects = {
        name: np.stack([T_src_world @ T @ np.linalg.inv(T_cs) for T in arrays[f"T_world_obj/{name}"][idx]])
        for name, T_cs in T_canon_sim.items()
    }
    return Trajectory(
        robot_id=robot.id,
        world="source",
        fps=source.fps,
        seed=0,
        joint_names=list(robot.joint_names),
        base=base,
        joints=np.asarray(arrays["joints_true"][idx], dtype=np.float64),
        grippers={a: np.asarray(g[idx], dtype=np.float64) for a, g in grippers.items()},
        objects=objects,
        object_contact={n: np.zeros(len(idx), dtype=bool) for n in objects},
        cameras={},
        segments=[],
    )


def turned_trajectory(
    robot: Robot,
    source: SourceTask,
    gt_dir: Path,
    grippers: dict[str, FloatArray],
    frames: list[int],
    turns_deg: tuple[float, ...] = (90.0, 180.0, 270.0),
) -> Trajectory:
    """New viewpoints without planning: the demo's true states at ``frames`` with the base turned in place by
    each of ``turns_deg`` and the arms in the navigation posture (the wrists look up at the walls and the
    ceiling), objects where they were. For worlds where planning yields no trajectory to render."""
    demo = demo_path_trajectory(robot, source, gt_dir, grippers, frames)
    idx = np.repeat(np.arange(len(frames)), len(turns_deg))
    base = demo.base[idx].copy()
    base[:, 2] += np.radians(np.tile(turns_deg, len(frames)))
    return Trajectory(
        robot_id=robot.id,
        world="source",
        fps=demo.fps,
        seed=0,
        joint_names=list(robot.joint_names),
        base=base,
        joints=np.tile(robot.navigation_joints(), (len(idx), 1)),
        grippers={a: g[idx] for a, g in demo.grippers.items()},
        objects={n: T[idx] for n, T in demo.objects.items()},
        object_contact={n: c[idx] for n, c in demo.object_contact.items()},
        cameras={},
        segments=[],
    )


class GroundTruthComparer:
    """Renders states of the source world with the product's renderer and the simulator (module docstring).

    ``sizes``: camera -> (width, height); ``render``: the product renderer's settings (labels are turned
    on: the robot's pixels are left out of every comparison); ``asset_root``: a folder for the simulator's
    meshes and textures. Close it (or use it as a context manager)."""

    def __init__(
        self,
        robot: Robot,
        splats: GaussianScene,
        source: SourceTask,
        gt_dir: Path,
        render: RenderConfig,
        asset_root: Path,
    ):
        meta, arrays = load_ground_truth(gt_dir)
        self.robot = robot
        self.T_world_src = np.asarray(arrays["T_world_odom"], dtype=np.float64)
        self.T_canon_sim = canonical_to_sim(source, arrays)
        tracks = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("T_world_obj/")}
        self.rest = {name: T[0] for name, T in tracks.items()}
        cfg = RenderConfig(**{**render.__dict__, "labels": True})
        self.renderer = TrajectoryRenderer(robot, splats, {n: o.mesh for n, o in source.objects.items()}, cfg)
        self.setups = {
            c: CameraSetup(c, robot.camera(c).model_copy(update={"width": w, "height": h, "far_m": GT_FAR_M}))
            for c, (w, h) in cfg.sizes.items()
        }
        layout = meta["layout"]
        Path(asset_root).mkdir(parents=True, exist_ok=True)
        wcfg = WorkerConfig(
            robot.id,
            int(layout["id"]),
            int(layout["seed"]),
            str(asset_root),
            tuple(self.setups.values()),
            0,
            sensor_noise=False,
        )
        self.sim = RobotScene(wcfg)
        world = self.sim.world
        # a task object the simulator holds as a static body (the bin: part of the house) is moved by its
        # base, spawned at the identity while the object stood at its first pose
        self._bodies = {n: world.objects.get(n, world.static.get(n)) for n in tracks}
        self._static_rest = {n: self.rest[n] for n in tracks if n not in world.objects and n in world.static}
        self._object_bodies = {b for b in self._bodies.values() if b is not None}
        self.footprints = []
        for name, T in tracks.items():
            for pose in (T[0], T[-1]):
                self._pose_object(name, pose)
                self.footprints.append(self._footprint(name))
        for name, T in self.rest.items():
            self._pose_object(name, T)

    def _pose_object(self, name: str, T_world_obj: FloatArray) -> None:
        body = self._bodies.get(name)
        if body is None:
            return
        if name in self._static_rest:
            T_base = T_world_obj @ np.linalg.inv(self._static_rest[name])
            quat = Rotation.from_matrix(T_base[:3, :3]).as_quat()
            p.resetBasePositionAndOrientation(
                body, T_base[:3, 3].tolist(), quat.tolist(), physicsClientId=self.sim.client
            )
        else:
            self.sim.world.set_object_pose(name, T_world_obj)

    def _footprint(self, name: str) -> Footprint:
        """Where ``name`` stands now: its bounding box's xy rectangle and bottom (pybullet's AABB)."""
        lo, hi = p.getAABB(self._bodies[name], physicsClientId=self.sim.client)
        xy = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        return Footprint(name, xy, float(lo[2]))

    def close(self) -> None:
        self.renderer.close()
        self.sim.close()

    def __enter__(self) -> GroundTruthComparer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def compare(self, traj: Trajectory, k: int) -> dict[str, ViewPair]:
        """Every camera at frame ``k`` of ``traj`` (a trajectory in the source world)."""
        poses = self.renderer.pose_state(traj, k)
        ours: dict[str, CameraFrame] = {
            c: self.renderer.render_view(c, T, DEFAULT_LIGHT) for c, T in poses.items()
        }
        joints = dict(zip(traj.joint_names, traj.joints[k], strict=True))
        objects = dict(self.rest)
        for name, T_cs in self.T_canon_sim.items():
            if name in traj.objects:
                objects[name] = self.T_world_src @ traj.objects[name][k] @ T_cs
        job = FrameJob(
            k,
            planar(self.T_world_src @ planar_matrix(traj.base[k])),
            np.array([joints[n] for n in self.robot.joint_names]),
            {a: float(g[k]) for a, g in traj.grippers.items()},
            objects,
            {},
        )
        self.sim.set_state(job)
        for name, T in objects.items():
            if name in self._static_rest:
                self._pose_object(name, T)
        out = {}
        for c, f in ours.items():
            T_world_cam = self.T_world_src @ poses[c]
            K = self.renderer.cameras[c].K
            rgb, depth, seg = self.sim.render_camera(self.setups[c], T_world_cam, K=K)
            robot_px = (seg == self.sim.robot_body) | (f.labels == ROBOT_LABEL)
            compared = ~robot_px
            no_true_object = compared & ~np.isin(seg, list(self._object_bodies))
            scene = no_true_object & (f.labels < ROBOT_LABEL)
            footprint = no_true_object & self._beneath_objects(depth, K, T_world_cam)
            ours_depth = f.depth_mm.astype(np.float32) / 1000.0
            out[c] = ViewPair(c, rgb.copy(), f.rgb, depth, ours_depth, compared, holes(f), footprint, scene)
        return out

    def _beneath_objects(
        self, depth: NDArray[np.float32], K: FloatArray, T_world_cam: FloatArray
    ) -> BoolArray:
        h, w = depth.shape
        v, u = np.mgrid[0:h, 0:w]
        ok = np.isfinite(depth) & (depth > 0)
        z = np.where(ok, depth, 0.0).astype(np.float64)
        p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1).reshape(
            -1, 3
        )
        p = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        inside = np.zeros(h * w, dtype=bool)
        for fp in self.footprints:
            inside |= fp.contains(p)
        return inside.reshape(h, w) & ok
