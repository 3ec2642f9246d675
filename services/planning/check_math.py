"""The independent checker's own numpy math: pybullet quaternions, pose stacks and their distances, angle
wrapping, the dense interpolation between frames, the pinhole view test and the floor's triangles.

Kept apart from the planner's geometry (:mod:`services.geometry.transforms`) on purpose: the checker
re-verifies the planner's trajectories, so a bug in one path is caught by the other.
Frames: poses are 4x4 ``T_a_b`` stacks (..., 4, 4); cameras in the OpenCV optical convention.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.robots.spec import CameraMount

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def quat_xyzw_to_matrix(quat_xyzw: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) in pybullet's ``(x, y, z, w)`` order."""
    q = np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_xyzw(rotation: ArrayLike) -> FloatArray:
    """Unit quaternion ``(x, y, z, w)`` of one rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(rotation, dtype=float)
    tr = float(np.trace(R))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [
            float(R[2, 1] - R[1, 2]) / s,
            float(R[0, 2] - R[2, 0]) / s,
            float(R[1, 0] - R[0, 1]) / s,
            0.25 * s,
        ]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        v = np.empty(3)
        v[i] = 0.25 * s
        v[j] = (R[j, i] + R[i, j]) / s
        v[k] = (R[k, i] + R[i, k]) / s
        q = [float(v[0]), float(v[1]), float(v[2]), float(R[k, j] - R[j, k]) / s]
    out = np.asarray(q, dtype=float)
    return out / np.linalg.norm(out)


def poses_from_pybullet(pos: ArrayLike, quat_xyzw: ArrayLike) -> FloatArray:
    """4x4 poses (..., 4, 4) from positions (..., 3) and pybullet quaternions (..., 4)."""
    p_world = np.asarray(pos, dtype=float)
    T = np.zeros((*p_world.shape[:-1], 4, 4))
    T[..., :3, :3] = quat_xyzw_to_matrix(quat_xyzw)
    T[..., :3, 3] = p_world
    T[..., 3, 3] = 1.0
    return T


def pose_distance(T_a: ArrayLike, T_b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Position error (m) and rotation error (deg) between pose stacks (..., 4, 4).

    The angle of ``R_a^T R_b`` is taken with atan2 of the skew and symmetric parts, accurate near zero."""
    A, B = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    dp = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    R = np.swapaxes(A[..., :3, :3], -1, -2) @ B[..., :3, :3]
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    ang = np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0))
    return np.asarray(dp), np.asarray(np.degrees(ang))


def wrap(a: ArrayLike) -> FloatArray:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi)


def dense_substeps(
    base: FloatArray, joints: FloatArray, max_joint_step_rad: float, max_base_step_m: float
) -> NDArray[np.int64]:
    """(N - 1,) number of sub-steps between consecutive frames so no two checked states differ by more
    than ``max_joint_step_rad`` in any joint or in base yaw (wrapped) nor ``max_base_step_m`` in base xy."""
    if len(base) < 2:
        return np.zeros(0, dtype=np.int64)
    dq = np.abs(np.diff(joints, axis=0)).max(axis=1, initial=0.0)
    dxy = np.linalg.norm(np.diff(base[:, :2], axis=0), axis=1)
    dyaw = np.abs(wrap(np.diff(base[:, 2])))
    steps = np.maximum.reduce(
        [dq / max_joint_step_rad, dxy / max_base_step_m, dyaw / max_joint_step_rad, np.ones_like(dxy)]
    )
    return np.ceil(steps - 1e-9).astype(np.int64)


def interpolate_states(
    base_a: FloatArray, base_b: FloatArray, joints_a: FloatArray, joints_b: FloatArray, n: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The ``n - 1`` states strictly between two frames at fractions ``k / n``: base straight in xy with the
    shortest yaw, joints linear. Returns fractions (n - 1,), bases (n - 1, 3), joints (n - 1, J)."""
    s = np.arange(1, n, dtype=float) / n
    d = base_b - base_a
    d = np.array([d[0], d[1], float(wrap(d[2]))])
    return s, base_a + s[:, None] * d, joints_a + s[:, None] * (joints_b - joints_a)


def in_camera_view(p_cam: FloatArray, mount: CameraMount) -> BoolArray:
    """(N,) points (N, 3) in the camera's OpenCV optical frame that are in front of the camera and project
    inside its centred pinhole image (``hfov_deg`` across the full width, square pixels)."""
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    tan_h = math.tan(math.radians(mount.hfov_deg) / 2)
    tan_v = tan_h * mount.height / mount.width
    zs = np.where(z > 0, z, 1.0)
    return np.asarray((z > 0) & (np.abs(x / zs) <= tan_h) & (np.abs(y / zs) <= tan_v))


def floor_faces(vertices: FloatArray, faces: NDArray[np.int64], clearance_m: float) -> BoolArray:
    """(F,) True for triangles whose three vertices all lie below ``clearance_m`` (world z): the floor."""
    return np.asarray(np.all(vertices[faces][:, :, 2] < clearance_m, axis=1))
