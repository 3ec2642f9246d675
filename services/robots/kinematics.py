"""Forward kinematics, camera poses and frame Jacobians on reduced models.

All poses are 4x4 homogeneous matrices ``T_world_<frame>`` (world frame z up).
Camera poses are ``T_world_cam`` with the camera in the OpenCV optical
convention (x right, y down, z forward). Jacobians are 6 x nv with rows
``[v; w]`` (linear then angular), expressed in ``LOCAL_WORLD_ALIGNED`` unless
asked otherwise; columns follow pinocchio's tangent space (base vx, vy, wz in
the base frame, then one per actuated joint).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from services.robots.model import FloatArray, Robot


def se3_to_matrix(M: pin.SE3) -> FloatArray:
    return np.asarray(M.homogeneous, dtype=float)


def forward_kinematics(robot: Robot, data: pin.Data, q: FloatArray) -> None:
    """Update joint and frame placements of ``data`` for pinocchio configuration ``q``."""
    pin.framesForwardKinematics(robot.model, data, q)


def frame_pose(robot: Robot, data: pin.Data, q: FloatArray | None, frame: str) -> FloatArray:
    """``T_world_frame``; pass ``q=None`` to reuse the placements of the last FK call on ``data``."""
    fid = robot.frame_id(frame)
    if q is not None:
        pin.forwardKinematics(robot.model, data, q)
    return se3_to_matrix(pin.updateFramePlacement(robot.model, data, fid))


def frame_poses(robot: Robot, data: pin.Data, q: FloatArray, frames: list[str]) -> dict[str, FloatArray]:
    forward_kinematics(robot, data, q)
    return {f: se3_to_matrix(data.oMf[robot.frame_id(f)]) for f in frames}


def camera_pose(robot: Robot, data: pin.Data, q: FloatArray | None, camera: str) -> FloatArray:
    """``T_world_cam`` (OpenCV optical camera frame) of a registry camera."""
    mount = robot.camera(camera)
    return frame_pose(robot, data, q, mount.frame) @ robot.T_frame_cam(camera)


def ee_pose(robot: Robot, data: pin.Data, q: FloatArray | None, arm: str) -> FloatArray:
    """``T_world_ee`` of an arm's end-effector (grasp) frame."""
    return frame_pose(robot, data, q, robot.spec.arms[arm].ee_frame)


def frame_jacobian(
    robot: Robot,
    data: pin.Data,
    q: FloatArray,
    frame: str,
    reference: pin.ReferenceFrame = pin.LOCAL_WORLD_ALIGNED,
) -> FloatArray:
    """6 x nv Jacobian of ``frame`` (rows ``[v; w]``) in ``reference``."""
    return np.asarray(pin.computeFrameJacobian(robot.model, data, q, robot.frame_id(frame), reference))


def base_pose_matrix(x: float, y: float, yaw: float) -> FloatArray:
    """``T_world_base`` of a planar base pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T
