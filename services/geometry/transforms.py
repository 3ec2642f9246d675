"""Pure pose math of trajectory generation (no robot, no scene, no I/O).

Poses are 4x4 homogeneous matrices ``T_<to>_<from>``; stacks are (N, 4, 4). The world frame ``W`` is z
up, metres. Planar base poses are ``(x, y, yaw)`` in the world frame.

The contact (object-relative) transfer of the paper's appendix, eq. (contact_transform):

    T_W^E(i) = T_W^o (T_W^o,src(i))^-1 T_W^E,src(i)

with ``T_W^o`` the object's pose in the new configuration at the matching source frame. The new object
motion replays the recorded one rigidly from the new placement, ``T_W^o(i) = Delta T_W^o,src(i)`` with
``Delta = T_W^o(start) (T_W^o,src(start))^-1``, so every end-effector target of the segment is the source
one moved by the same ``Delta`` (see :func:`relocation` and :func:`contact_transform`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.motion import wrap_angle

FloatArray = NDArray[np.float64]


def rot_z(yaw: float) -> FloatArray:
    """3x3 rotation about the world z axis by ``yaw`` (rad)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(R: ArrayLike | None = None, p: ArrayLike | None = None) -> FloatArray:
    """4x4 pose from a rotation (identity by default) and a translation (zero by default)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def yaw_pose(x: float, y: float, z: float, yaw: float) -> FloatArray:
    """Pose at ``(x, y, z)`` rotated by ``yaw`` about world z."""
    return pose(rot_z(yaw), (x, y, z))


def invert(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform or a stack of them (no general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def yaw_of(T: ArrayLike) -> float:
    """Heading (rad) of a pose's x axis projected on the world xy plane."""
    T = np.asarray(T, dtype=float)
    return float(np.arctan2(T[1, 0], T[0, 0]))


def planar_part(T: ArrayLike) -> FloatArray:
    """The pose's xy translation and yaw about z, as a pose on the floor (z = 0, no tilt)."""
    T = np.asarray(T, dtype=float)
    return yaw_pose(float(T[0, 3]), float(T[1, 3]), 0.0, yaw_of(T))


def base_matrix(base: ArrayLike) -> FloatArray:
    """``T_world_base`` (4x4) of a planar base pose ``(x, y, yaw)``."""
    x, y, yaw = np.asarray(base, dtype=float)
    return yaw_pose(float(x), float(y), 0.0, float(yaw))


def base_of_matrix(T_world_base: ArrayLike) -> FloatArray:
    """Planar base pose ``(x, y, yaw)`` of ``T_world_base`` (its z and tilt are ignored)."""
    T = np.asarray(T_world_base, dtype=float)
    return np.array([T[0, 3], T[1, 3], yaw_of(T)])


def relocation(T_world_obj_new: ArrayLike, T_world_obj_src: ArrayLike) -> FloatArray:
    """``Delta = T_W^o (T_W^o,src)^-1``: the world-frame motion taking the source object pose to the new
    one. Applied on the left it moves anything rigidly attached to the object's configuration."""
    return np.asarray(T_world_obj_new, dtype=float) @ invert(T_world_obj_src)


def contact_transform(
    T_world_obj: ArrayLike, T_world_obj_src: ArrayLike, T_world_ee_src: ArrayLike
) -> FloatArray:
    """Eq. (contact_transform), per frame: ``T_W^E(i) = T_W^o(i) (T_W^o,src(i))^-1 T_W^E,src(i)``.

    Accepts single poses or (N, 4, 4) stacks (broadcast). ``T_world_obj`` is the object's pose in the new
    configuration at frame i, ``T_world_obj_src`` and ``T_world_ee_src`` the source demo's."""
    return np.asarray(T_world_obj, dtype=float) @ invert(T_world_obj_src) @ np.asarray(T_world_ee_src, float)


def replay_object_motion(T_world_obj_new_start: ArrayLike, T_world_obj_src: ArrayLike) -> FloatArray:
    """The recorded object motion (N, 4, 4) replayed rigidly from a new start pose: frame i of the result is
    ``T_new(start) (T_src(start))^-1 T_src(i)``."""
    T_src = np.asarray(T_world_obj_src, dtype=float)
    return relocation(T_world_obj_new_start, T_src[0]) @ T_src


def pose_error(T_a: ArrayLike, T_b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Translation (m) and rotation (rad) distance between poses (or stacks): ``|p_a - p_b|`` and the angle
    of ``R_a^T R_b``."""
    A, B = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    dp = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    R = np.einsum("...ji,...jk->...ik", A[..., :3, :3], B[..., :3, :3])
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.asarray(dp), np.asarray(np.arccos(cos))


def base_velocities(base: ArrayLike, fps: float) -> FloatArray:
    """(N, 3) base-frame twist ``(vx, vy, wz)`` taking world pose row i of ``base`` (N, 3) to row i + 1.

    ``(vx, vy)`` is the world displacement rotated into the base frame at row i, times fps; ``wz`` is
    the wrapped yaw change times fps. One Euler step ``p_{i+1} = p_i + R(yaw_i) (vx, vy) / fps``,
    ``yaw_{i+1} = yaw_i + wz / fps`` reproduces the next row. The last row is zeros.
    """
    b = np.asarray(base, dtype=np.float64)
    out = np.zeros_like(b)
    if len(b) < 2:
        return out
    d = np.diff(b, axis=0)
    c, s = np.cos(b[:-1, 2]), np.sin(b[:-1, 2])
    out[:-1, 0] = (c * d[:, 0] + s * d[:, 1]) * fps
    out[:-1, 1] = (-s * d[:, 0] + c * d[:, 1]) * fps
    out[:-1, 2] = np.asarray(wrap_angle(d[:, 2])) * fps
    return out


def path_length_xy(base: ArrayLike) -> float:
    """Travelled xy distance (m) of a world base trajectory (N, 3)."""
    b = np.asarray(base, dtype=np.float64)
    return float(np.sum(np.linalg.norm(np.diff(b[:, :2], axis=0), axis=1)))


def cumulative_yaw(base: ArrayLike) -> float:
    """Total rotation (rad): the sum of |wrapped yaw change| between rows of a base trajectory (N, 3)."""
    b = np.asarray(base, dtype=np.float64)
    return float(np.sum(np.abs(np.asarray(wrap_angle(np.diff(b[:, 2]))))))


def interpolate_base(a: ArrayLike, b: ArrayLike, s: ArrayLike) -> FloatArray:
    """Planar base poses (N, 3) from ``a`` to ``b`` at fractions ``s``: straight in xy, shortest yaw."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    s = np.asarray(s, dtype=float)[:, None]
    d = b - a
    d[2] = float(wrap_angle(d[2]))
    return a + s * d
