"""The cone-cycloid approach of the manipulation phase (Robot State Expansion; FieldGen's cone trajectory).

The approach-to-object segment is replaced by an EE trajectory "whose start is sampled inside a cone
behind the target gripper pose and whose end matches the original target". The cone has its apex at the
target EE position and its axis along ``-a``, where ``a = R_world_ee_target approach_axis_ee`` is the
gripper's approach direction in the world (the direction the gripper moves in when it closes on the
object; ``+z`` of the EE frame by default, FieldGen's "local z axis reversed" cone axis).

The position follows one half-arch of a cycloid in the plane spanned by the cone axis and the start
(FieldGen ``cone_inner_cycloid``): in that plane, with ``y'`` along the cone axis and ``x'`` across it,

    x'(t) = x_b / pi (t - sin t),   y'(t) = y_b / 2 (1 - cos t),   t from pi (start B) to 0 (target O),

so the path leaves the start across the axis and arrives at the target tangent to the approach
direction, and (``(t - sin t) / (1 - cos t)`` increasing) never leaves the cone through the start. The
orientation is slerped from the start to the target rotation by arc-length fraction, so it arrives with
the position. Frames: world, 4x4 ``T_world_ee``; metres, radians.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from services.expansion.geometry import ExpansionError
from services.geometry.transforms import pose

FloatArray = NDArray[np.float64]

_TINY_M = 1e-9


def approach_direction(
    T_world_ee_target: ArrayLike, approach_axis_ee: ArrayLike = (0.0, 0.0, 1.0)
) -> FloatArray:
    """The gripper's approach direction ``a`` (3,) in the world: ``R_world_ee approach_axis_ee``,
    normalised. The cone of :func:`sample_cone_cycloid_start` opens along ``-a``."""
    T = np.asarray(T_world_ee_target, dtype=np.float64)
    ax = np.asarray(approach_axis_ee, dtype=np.float64)
    if T.shape != (4, 4) or ax.shape != (3,) or float(np.linalg.norm(ax)) < _TINY_M:
        raise ExpansionError("T_world_ee_target must be (4, 4) and approach_axis_ee a non-zero 3-vector")
    a = T[:3, :3] @ ax
    return np.asarray(a / np.linalg.norm(a))


def _orthonormal_pair(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def sample_cone_cycloid_start(
    rng: np.random.Generator,
    T_world_ee_target: ArrayLike,
    r_min: float,
    r_max: float,
    half_angle: float,
    approach_axis_ee: ArrayLike = (0.0, 0.0, 1.0),
    max_rotation: float = 0.0,
) -> FloatArray:
    """A start EE pose ``T_world_ee_start`` (4, 4) inside the cone behind the target gripper pose.

    The position is uniform in volume over the spherical cone sector with apex the target position, axis
    ``-a`` (:func:`approach_direction`), half-angle ``half_angle`` (rad, < pi/2) and distance from the
    apex in ``[r_min, r_max]`` (m): ``rho^3`` uniform on ``[r_min^3, r_max^3]``, ``cos theta`` uniform on
    ``[cos half_angle, 1]``, azimuth uniform -- the 3D counterpart of the area-uniform planar cone of
    eq. (cone_sample); the paper does not state the EE cone's density, this is our choice.

    The orientation is the target's turned by a world-frame rotation of angle uniform in
    ``[0, max_rotation]`` (rad) about a uniformly random axis (0, the default, keeps the target
    orientation; the paper leaves the start orientation open).
    """
    if not (0.0 < r_min <= r_max and math.isfinite(r_max)):
        raise ExpansionError(f"cone radii must satisfy 0 < r_min <= r_max, got {r_min}, {r_max}")
    if not (0.0 <= half_angle < math.pi / 2):
        raise ExpansionError(f"cone half_angle must lie in [0, pi/2) rad, got {half_angle}")
    if not (0.0 <= max_rotation <= math.pi):
        raise ExpansionError(f"max_rotation must lie in [0, pi] rad, got {max_rotation}")
    T_t = np.asarray(T_world_ee_target, dtype=np.float64)
    axis = -approach_direction(T_t, approach_axis_ee)
    e1, e2 = _orthonormal_pair(axis)
    rho = np.cbrt(rng.uniform(r_min**3, r_max**3))
    cos_t = rng.uniform(math.cos(half_angle), 1.0)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    az = rng.uniform(0.0, 2.0 * math.pi)
    offset = rho * (cos_t * axis + sin_t * (math.cos(az) * e1 + math.sin(az) * e2))
    w = rng.normal(size=3)
    w *= rng.uniform(0.0, max_rotation) / max(float(np.linalg.norm(w)), _TINY_M)
    R_start = Rotation.from_rotvec(w).as_matrix() @ T_t[:3, :3]
    return pose(R_start, T_t[:3, 3] + offset)


def cone_cycloid_path(
    T_world_ee_start: ArrayLike,
    T_world_ee_target: ArrayLike,
    n_frames: int,
    approach_axis_ee: ArrayLike = (0.0, 0.0, 1.0),
    density_power: float = 2.0,
) -> FloatArray:
    """EE poses (n_frames, 4, 4) from ``T_world_ee_start`` to exactly ``T_world_ee_target``.

    Position: the cycloid half-arch of the module docstring; frame ``k`` sits at cycloid parameter
    ``t_k = pi (1 - k / (n_frames - 1))^density_power``, FieldGen's non-uniform sampling that packs frames
    densely near the target (2.0, FieldGen's default; 1.0 samples ``t`` evenly). Orientation: slerp from
    the start to the target rotation at the arc-length fraction of each frame (frame fraction if the
    start and target positions coincide). The first frame is the start pose, the last is the target
    pose bit for bit.

    The start must lie strictly behind the target along the approach direction (``y_b > 0``); a start in
    front would make the curve reach the target from the object's side, so it is refused.
    """
    if n_frames < 2:
        raise ExpansionError(f"n_frames must be >= 2, got {n_frames}")
    return cone_cycloid_at(
        T_world_ee_start,
        T_world_ee_target,
        np.arange(n_frames) / (n_frames - 1),
        approach_axis_ee,
        density_power,
    )


def cone_cycloid_at(
    T_world_ee_start: ArrayLike,
    T_world_ee_target: ArrayLike,
    progress: ArrayLike,
    approach_axis_ee: ArrayLike = (0.0, 0.0, 1.0),
    density_power: float = 2.0,
) -> FloatArray:
    """EE poses (N, 4, 4) of the curve of :func:`cone_cycloid_path` at progress values ``progress`` (N,),
    non-decreasing from exactly 0 (the start) to exactly 1 (the target), so a caller can put its own time
    law on the path: ``cone_cycloid_path(.., n_frames)`` is ``progress = k / (n_frames - 1)``. The cycloid
    parameter is ``t = pi (1 - progress)^density_power``; the orientation is slerped by arc-length fraction
    along the sampled points. The first pose is the start and the last the target, bit for bit.
    """
    u = np.asarray(progress, dtype=np.float64)
    if u.ndim != 1 or len(u) < 2 or u[0] != 0.0 or u[-1] != 1.0 or np.any(np.diff(u) < 0.0):
        raise ExpansionError("progress must be a non-decreasing (N >= 2,) array from exactly 0 to exactly 1")
    if not density_power > 0:
        raise ExpansionError(f"density_power must be positive, got {density_power}")
    T_s = np.asarray(T_world_ee_start, dtype=np.float64)
    T_t = np.asarray(T_world_ee_target, dtype=np.float64)
    if T_s.shape != (4, 4):
        raise ExpansionError(f"T_world_ee_start must be (4, 4), got {T_s.shape}")
    axis = -approach_direction(T_t, approach_axis_ee)
    O = T_t[:3, 3]
    OB = T_s[:3, 3] - O
    y_b = float(OB @ axis)
    if y_b <= _TINY_M:
        raise ExpansionError(
            "the cone-cycloid start must lie behind the target gripper pose along its approach axis "
            f"(got {y_b:.3g} m along the cone axis)"
        )
    across = OB - y_b * axis
    x_b = float(np.linalg.norm(across))
    x_axis = across / x_b if x_b > _TINY_M else np.zeros(3)
    tau = 1.0 - u
    t = math.pi * tau**density_power
    xp = x_b / math.pi * (t - np.sin(t))
    yp = y_b / 2.0 * (1.0 - np.cos(t))
    p = O + xp[:, None] * x_axis + yp[:, None] * axis
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    total = float(seg.sum())
    frac = np.concatenate([[0.0], np.cumsum(seg)]) / total if total > _TINY_M else 1.0 - tau
    frac[-1] = 1.0
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_s[:3, :3], T_t[:3, :3]])))
    out = np.zeros((len(u), 4, 4))
    out[:, :3, :3] = slerp(np.clip(frac, 0.0, 1.0)).as_matrix()
    out[:, :3, 3] = p
    out[:, 3, 3] = 1.0
    out[0] = T_s
    out[-1] = T_t
    return out
