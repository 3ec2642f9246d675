"""Two hands on one object (a closed chain): the held object's rigid bridging motion, in task space.

While both hands hold the box the arms cannot move on their own: a joint-space path would squeeze the box
or let it go. The demo's lift ends in its carrying posture and its place starts from one, and the robot
drives between them with the arms still; but where the new configuration needs the box elsewhere relative
to the base when the place starts (another table height, another parking pose, another robot's carrying
posture), the hands move it there together (:func:`chain_transition`):

* the primary hand's pose is interpolated from where it is to its target, the position along the straight
  line and the rotation along the geodesic (``exp(s log(R0^T R1))``), timed by the minimum-jerk profile
  ``s(t) = 10 t^3 - 15 t^4 + 6 t^5`` (at rest at both ends) over the longest of ``min_duration_s`` and the
  times that keep the distance, the angle and the torso's travel within their peak speeds;
* every other holding hand follows at its relative pose to the primary, blended from the carried one to
  the one at the target (they differ by the replays' residuals, well under a millimetre, so the next
  replay starts without a jump);
* per frame, arm IK from the previous frame (the torso interpolated to its goal height, the base parked),
  the caller's ``look`` (the head on the object) and ``frame_ok`` (collision) tests; then the joints'
  velocity and acceleration against the given limits.

Frames: world (z up, metres), poses ``T_world_ee``; joints in the robot model's order (without the base).
Failure modes (:class:`ChainError`, with ``cause``): ``ik`` (a frame out of reach, or the IK converging
elsewhere), ``collision`` (``frame_ok`` refused a frame), ``limits`` (too fast for the joints).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from services.geometry.motion import MIN_JERK_PEAK, min_jerk
from services.geometry.transforms import invert, pose_error
from services.robots.ik import IKConfig, solve_ik
from services.robots.kinematics import ee_pose
from services.robots.model import BASE_NQ, FloatArray, Robot


class ChainError(Exception):
    def __init__(self, cause: str, detail: str):
        super().__init__(detail)
        self.cause = cause
        self.detail = detail


@dataclass(frozen=True)
class ChainConfig:
    v_max_m_s: float = 0.12  # the held object's peak speed (a careful carry)
    w_max_rad_s: float = 0.6
    torso_speed_fraction: float = 0.9  # the torso's peak speed, of its velocity limit
    min_duration_s: float = 0.8


def interpolate_pose(T0: FloatArray, T1: FloatArray, s: float) -> FloatArray:
    """The pose ``s`` of the way from ``T0`` to ``T1``: position linear, rotation along the geodesic."""
    T = np.eye(4)
    T[:3, :3] = T0[:3, :3] @ pin.exp3(s * pin.log3(T0[:3, :3].T @ T1[:3, :3]))
    T[:3, 3] = (1.0 - s) * T0[:3, 3] + s * T1[:3, 3]
    return T


def hands_relative(T_world_a: FloatArray, T_world_b: FloatArray) -> FloatArray:
    """``T_a_b``: hand ``b`` in hand ``a``'s frame, what a closed chain keeps constant."""
    return invert(T_world_a) @ T_world_b


def chain_transition(
    robot: Robot,
    data: object,
    base: FloatArray,
    joints0: FloatArray,
    primary: str,
    T_end: dict[str, FloatArray],
    torso_goal: FloatArray,
    fps: float,
    ik: IKConfig,
    look: Callable[[FloatArray, float], FloatArray],
    frame_ok: Callable[[FloatArray], bool],
    v_lim: FloatArray,
    a_lim: FloatArray | float,
    cfg: ChainConfig = ChainConfig(),
) -> FloatArray:
    """Joints (N, J) moving the hands in ``T_end`` (``primary`` among them) rigidly together from where
    they are at ``base`` and ``joints0`` to ``T_end`` (module docstring), the torso joints to
    ``torso_goal``; ``look(q, s)`` aims the head at progress ``s``. The last row reaches ``T_end``; the
    first frame after ``joints0`` is row 0. Raises :class:`ChainError`."""
    q0 = robot.q(base, joints0)
    T_p0 = ee_pose(robot, data, q0, primary)
    others = [a for a in T_end if a != primary]
    rel0 = {a: hands_relative(T_p0, ee_pose(robot, data, q0, a)) for a in others}
    rel1 = {a: hands_relative(T_end[primary], T_end[a]) for a in others}
    torso = robot.joint_indices(robot.spec.torso)
    dp, dr = pose_error(T_p0, T_end[primary])
    duration = max(
        cfg.min_duration_s,
        MIN_JERK_PEAK * float(dp) / cfg.v_max_m_s,
        MIN_JERK_PEAK * float(dr) / cfg.w_max_rad_s,
    )
    if len(torso):
        travel = np.abs(np.asarray(torso_goal, dtype=float) - joints0[torso])
        v_torso = cfg.torso_speed_fraction * np.broadcast_to(v_lim, joints0.shape)[torso]
        duration = max(duration, MIN_JERK_PEAK * float(np.max(travel / v_torso)))
    n = max(2, math.ceil(duration * fps))
    progress = min_jerk(np.arange(1, n + 1) / n)
    out = np.empty((n, len(joints0)))
    q = q0
    for i, s in enumerate(progress):
        T_p = interpolate_pose(T_p0, T_end[primary], float(s))
        targets = {primary: T_p, **{a: T_p @ interpolate_pose(rel0[a], rel1[a], float(s)) for a in others}}
        seed = q[BASE_NQ:].copy()
        seed[torso] = (1.0 - s) * joints0[torso] + s * np.asarray(torso_goal, dtype=float)
        res = solve_ik(robot, data, targets, robot.q(base, seed), ik)
        if not res.success:
            raise ChainError(
                "ik",
                f"frame {i + 1} of {n}: the held object's pose is out of reach "
                f"({res.worst_pos_err_m * 1000:.1f} mm)",
            )
        q = look(res.q, float(s))
        if not frame_ok(q):
            raise ChainError("collision", f"frame {i + 1} of {n}: the hands and what they hold collide")
        out[i] = q[BASE_NQ:]
    # from rest (the arms held still while driving): the first frames' differences start from joints0
    seq = np.vstack([joints0[None], joints0[None], out])
    vel = np.abs(np.diff(seq, axis=0)) * fps
    acc = np.abs(np.diff(seq, n=2, axis=0)) * fps * fps
    for kind, value, lim in (("velocity", vel, v_lim), ("acceleration", acc, a_lim)):
        bad = value > lim
        if bad.any():
            i, j = np.argwhere(bad)[0]
            limit = float(np.broadcast_to(lim, bad.shape[1:])[j])
            raise ChainError(
                "limits",
                f"frame {int(i)} of {n}: joint {robot.joint_names[j]} {kind} "
                f"{float(value[i, j]):.2f} > {limit:.2f}",
            )
    return out
