"""Build the :class:`~services.planning.source_task.SourceTask` of a demo bundle and its reconstruction.

Frames: every pose is put in the source scene's world frame, the demo's odometry frame corrected by the
background reconstruction's planar drift correction (``camera_poses.npz``: ``C(k) = T_odom_cam(k)
inv(T_odom_cam_odometry(k))`` at the fused frames, held in between), the frame the scene mesh and the
object tracks are in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import trimesh

from services.demo.reader import Bundle
from services.geometry.transforms import base_of_matrix
from services.planning.source_task import (
    ContactInput,
    SourceSegment,
    SourceTask,
    SourceTaskError,
    assemble_source_task,
)
from services.reconstruction.camera_poses import base_trajectory, joints_in_model_order
from services.reconstruction.object_files import OBJECT_TRACKS
from services.reconstruction.scene import CAMERA_POSES, DriftCorrection
from services.robots.model import Robot

SMOOTHING_WINDOW_S = 0.3


def low_pass(x: np.ndarray, fps: float, window_s: float = SMOOTHING_WINDOW_S) -> np.ndarray:
    """Zero-phase Savitzky-Golay smoothing (cubic, ``window_s`` seconds) of per-frame signals (N, D) along
    time: the encoder and odometry noise of the recording, which per-frame replay IK would otherwise turn
    into joint jitter (second differences at 30 fps amplify a 0.2 mrad reading noise to ~1 rad/s^2), while
    teleoperated motion (< 2 Hz) passes unchanged. Signals shorter than the window are returned as is."""
    from scipy.signal import savgol_filter

    n = int(round(window_s * fps)) | 1
    if n < 5 or len(x) < n:
        return np.asarray(x, dtype=np.float64)
    return np.asarray(savgol_filter(x, n, 3, axis=0, mode="interp"), dtype=np.float64)


def drift_correction(scene_dir: Path) -> DriftCorrection:
    """The background's drift correction from its ``camera_poses.npz``."""
    with np.load(Path(scene_dir) / CAMERA_POSES) as z:
        return DriftCorrection.from_poses(z["frames"], z["T_odom_cam_odometry"], z["T_odom_cam"])


def source_task_from_demo(bundle: Bundle, robot: Robot, scene_dir: Path, objects_dir: Path) -> SourceTask:
    """The source task from a bundle (states, segments) and the reconstruct stage's scene and object files.

    Raises :class:`SourceTaskError` when a contact segment has no object track (reconstruct first)."""
    m = bundle.manifest
    drift = drift_correction(scene_dir)
    joints_all = low_pass(joints_in_model_order(robot, bundle.states), m.fps)
    base_all = np.array(bundle.states.base, dtype=np.float64)
    base_all[:, 2] = np.unwrap(base_all[:, 2])
    base_all = low_pass(base_all, m.fps)
    tracks_path = Path(objects_dir) / OBJECT_TRACKS
    with np.load(tracks_path) as z:
        tracks = {k: z[k] for k in z.files}
    segments = [SourceSegment(s.kind, s.start, s.end, s.label, list(s.arms), s.object) for s in m.segments]
    data = robot.new_data()
    contacts: list[ContactInput] = []
    for i, s in enumerate(m.segments):
        if s.kind != "contact" or s.object is None:
            continue
        key = f"{s.object}/seg{i}"
        if f"{key}/T_odom_obj" not in tracks:
            raise SourceTaskError(
                f"contact segment {i} ({s.label!r}): no track of {s.object!r} in {tracks_path.name}; run "
                "the reconstruct stage on this demo first"
            )
        frames = np.asarray(tracks[f"{key}/frames"], dtype=np.int64)
        C = drift(frames)
        T_world_base = C @ base_trajectory(base_all[frames])
        joints = joints_all[frames]
        ee = {a: np.empty((len(frames), 4, 4)) for a in robot.spec.arms}
        q = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
        fids = {a: robot.frame_id(arm.ee_frame) for a, arm in robot.spec.arms.items()}
        for n, jv in enumerate(joints):
            q[4:] = jv
            pin.forwardKinematics(robot.model, data, q)
            for a, fid in fids.items():
                ee[a][n] = T_world_base[n] @ pin.updateFramePlacement(robot.model, data, fid).homogeneous
        mesh = trimesh.load(Path(objects_dir) / f"object_{s.object}_seg{i}.ply", force="mesh", process=False)
        assert isinstance(mesh, trimesh.Trimesh)
        contacts.append(
            ContactInput(
                segment_index=i,
                label=s.label,
                object=s.object,
                arms=list(s.arms),
                frames=frames,
                T_world_obj_track=np.asarray(tracks[f"{key}/T_odom_obj"], dtype=float),
                mesh=mesh,
                T_world_ee=ee,
                gripper={a: np.asarray(g[frames], dtype=float) for a, g in bundle.states.grippers.items()},
                joints=joints,
                base=np.stack([base_of_matrix(T) for T in T_world_base]),
            )
        )
    every = np.arange(0, bundle.n_frames, max(1, int(round(m.fps / 5))))  # 5 Hz is dense enough
    driven = np.stack([base_of_matrix(T) for T in drift(every) @ base_trajectory(bundle.states.base[every])])
    return assemble_source_task(
        robot.id,
        m.fps,
        m.task_instruction,
        list(robot.joint_names),
        segments,
        contacts,
        {o.name: o.symmetric for o in m.objects},
        driven,
    )
