"""Camera poses of every recorded frame from the recorded joints and odometry (forward kinematics, no SLAM).

Frames:

* ``odom``: the bundle's odometry frame (z up, metres), in which ``states.parquet`` gives the base pose
  ``(base_x, base_y, base_yaw)``. Odometry drifts, so ``odom`` is only approximately a world frame; the
  simulated recorder puts its origin at the robot's true start pose (``T_world_odom`` in the sidecar).
* ``base``: the planar base frame (URDF ``base_footprint``, x forward, z up).
* ``cam``: a camera in the OpenCV optical convention (x right, y down, z forward), mounted at
  ``T_frame_cam`` on a URDF frame as the bundle's ``CameraInfo.mount`` says.

Everything returned is ``(N, 4, 4)`` float64 homogeneous matrices, one per frame, named ``T_<to>_<from>``
(``T_odom_cam`` maps camera coordinates to odometry coordinates).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from services.demo.reader import Bundle
from services.demo.schema import CameraInfo
from services.demo.states import StatesTable
from services.robots.model import FloatArray, Robot, offset_matrix

IntArray = NDArray[np.int64]


class ReconstructionInputError(ValueError):
    """The bundle does not fit the robot model it is reconstructed with (wrong robot, missing joints)."""


def base_trajectory(base_xyyaw: FloatArray) -> FloatArray:
    """``T_odom_base`` (N, 4, 4) of planar base poses ``(x, y, yaw)`` (N, 3) given in the odometry frame."""
    b = np.asarray(base_xyyaw, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    T = np.zeros((len(b), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = b[:, 0], b[:, 1]
    return T


def joints_in_model_order(robot: Robot, states: StatesTable) -> FloatArray:
    """The recorded joints (N, J) reordered to ``robot.joint_names`` (the bundle may order them otherwise).

    Raises :class:`ReconstructionInputError` when the bundle lacks one of the robot's actuated joints.
    """
    column = {name: k for k, name in enumerate(states.joint_names)}
    missing = [j for j in robot.joint_names if j not in column]
    if missing:
        raise ReconstructionInputError(
            f"the bundle's states lack joint(s) {', '.join(missing)} of robot {robot.id!r}; "
            "record every actuated joint or reconstruct with the robot the demo was recorded on"
        )
    return np.ascontiguousarray(states.joints[:, [column[j] for j in robot.joint_names]])


def mount_matrix(camera: CameraInfo) -> FloatArray:
    """``T_frame_cam`` of a bundle camera (its mount offset; camera in the OpenCV optical convention)."""
    return offset_matrix(camera.mount.xyz, camera.mount.rpy)


def camera_trajectories_in_base(
    robot: Robot, joints: FloatArray, cameras: dict[str, CameraInfo]
) -> dict[str, FloatArray]:
    """``T_base_cam`` (N, 4, 4) per camera from joint vectors (N, J) in ``robot.joint_names`` order.

    One forward-kinematics pass per frame (base at the identity, so the result does not depend on
    odometry) serves every camera; each camera is its mount frame's placement times ``T_frame_cam``
    from the bundle's ``CameraInfo.mount`` (which may differ from the registry's, e.g. a recalibrated
    mount). Raises :class:`services.robots.model.UnknownFrameError` for a mount frame the model lacks.
    """
    q_all = np.asarray(joints, dtype=np.float64).reshape(-1, robot.n_joints)
    frame_ids = {name: robot.frame_id(cam.mount.frame) for name, cam in cameras.items()}
    unique = sorted(set(frame_ids.values()))
    slot = {fid: k for k, fid in enumerate(unique)}
    T_base_frame = np.empty((len(unique), len(q_all), 4, 4))
    data = robot.new_data()
    q = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    for n, joint_values in enumerate(q_all):
        q[4:] = joint_values
        pin.forwardKinematics(robot.model, data, q)
        for fid in unique:
            T_base_frame[slot[fid], n] = pin.updateFramePlacement(robot.model, data, fid).homogeneous
    return {name: T_base_frame[slot[fid]] @ mount_matrix(cameras[name]) for name, fid in frame_ids.items()}


def _check_robot(bundle: Bundle, robot: Robot) -> None:
    if bundle.manifest.robot_id != robot.id:
        raise ReconstructionInputError(
            f"the bundle was recorded on robot {bundle.manifest.robot_id!r}, not {robot.id!r}; "
            f"load the model with load_robot({bundle.manifest.robot_id!r})"
        )


def _frame_indices(bundle: Bundle, frames: IntArray | list[int] | None) -> IntArray:
    idx = np.arange(bundle.n_frames) if frames is None else np.asarray(frames, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= bundle.n_frames):
        raise ReconstructionInputError(f"frames must lie in [0, {bundle.n_frames}) (the bundle's frames)")
    return idx


def base_poses(bundle: Bundle, frames: IntArray | list[int] | None = None) -> FloatArray:
    """``T_odom_base`` (N, 4, 4) of the bundle's recorded odometry, for ``frames`` (default: every frame)."""
    return base_trajectory(bundle.states.base[_frame_indices(bundle, frames)])


def camera_trajectories(
    bundle: Bundle,
    robot: Robot,
    frames: IntArray | list[int] | None = None,
    cameras: list[str] | None = None,
) -> dict[str, FloatArray]:
    """``T_odom_cam`` (N, 4, 4) of each camera at each frame: recorded odometry ``T_odom_base`` times
    ``T_base_cam`` from forward kinematics on the recorded joints.

    ``frames`` selects frames (default: all, in order); ``cameras`` selects cameras (default: every
    camera of the manifest). Cameras are in the OpenCV optical convention. The poses inherit the
    odometry's drift (they are exact at frame 0, where odometry starts at the identity, up to encoder
    noise). Raises :class:`ReconstructionInputError` when the bundle was recorded on another robot,
    lacks one of its joints, or names an unknown camera.
    """
    _check_robot(bundle, robot)
    idx = _frame_indices(bundle, frames)
    names = list(bundle.manifest.cameras) if cameras is None else list(cameras)
    unknown = [c for c in names if c not in bundle.manifest.cameras]
    if unknown:
        raise ReconstructionInputError(
            f"no camera(s) {', '.join(unknown)} in the bundle; use some of {sorted(bundle.manifest.cameras)}"
        )
    joints = joints_in_model_order(robot, bundle.states)[idx]
    T_base_cam = camera_trajectories_in_base(robot, joints, {c: bundle.manifest.cameras[c] for c in names})
    T_odom_base = base_trajectory(bundle.states.base[idx])
    return {name: T_odom_base @ T for name, T in T_base_cam.items()}
