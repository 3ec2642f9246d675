"""Whole-body inverse kinematics: damped least squares on stacked SE(3) errors.

Targets are ``T_world_ee`` (4x4, world frame z up) per arm. The solver moves
the arms that have a target, optionally the torso and the planar base, and
respects joint limits by projection after each step. Errors are measured in
the end-effector frame: position error in metres, rotation error as the
angle of ``R_ee^T R_target`` in radians.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from services.robots.model import BASE_NQ, BASE_NV, FloatArray, Robot


@dataclass(frozen=True)
class IKConfig:
    """Defaults tuned with bench/kinematics.py on tiago_dual (many short restarts beat few long runs)."""

    max_iters: int = 60
    pos_tol_m: float = 1e-3
    rot_tol_rad: float = 1e-2
    damping: float = 1e-3
    rot_weight: float = 0.5
    max_step: float = 0.8
    use_torso: bool = True
    use_base: bool = False
    n_random_seeds: int = 40
    stall_iters: int = 8
    # Secondary task in the null space of the end-effector targets: raise these frames (e.g. the
    # elbows, keeping them off support surfaces) at ``lift_gain`` (m of height per unit step).
    lift_frames: tuple[str, ...] = ()
    lift_gain: float = 0.0
    lift_max_step: float = 0.03  # rad: bound on the secondary step per call
    min_iters: int = 0  # iterations run even when already converged (lets the secondary task act)


@dataclass
class IKResult:
    success: bool
    q: FloatArray
    pos_err_m: dict[str, float]
    rot_err_rad: dict[str, float]
    iterations: int
    seeds_tried: int = 1
    seed_index: int = 0

    @property
    def worst_pos_err_m(self) -> float:
        return max(self.pos_err_m.values())

    @property
    def worst_rot_err_rad(self) -> float:
        return max(self.rot_err_rad.values())


@dataclass
class _Problem:
    """Per-call precomputation: frame ids, active tangent columns, target SE3s."""

    frame_ids: list[int]
    arms: list[str]
    targets: list[pin.SE3]
    active_v: np.ndarray
    arm_column_mask: np.ndarray  # 1.0 where an active column is an arm joint


def active_tangent_columns(robot: Robot, arms: list[str], use_torso: bool, use_base: bool) -> np.ndarray:
    """Indices into pinocchio's tangent vector of the DoFs the solver may move."""
    cols: list[int] = list(range(BASE_NV)) if use_base else []
    joints = [j for a in arms for j in robot.spec.arms[a].joints]
    if use_torso:
        joints = [*robot.spec.torso, *joints]
    cols += [BASE_NV + robot.joint_index(j) for j in joints]
    return np.asarray(sorted(set(cols)), dtype=int)


_COLUMNS: weakref.WeakKeyDictionary[Robot, dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]]] = (
    weakref.WeakKeyDictionary()
)


def _columns(
    robot: Robot, arms: tuple[str, ...], use_torso: bool, use_base: bool
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`active_tangent_columns` and the mask of its arm columns, kept per robot and IK setting (a
    per-frame tracking calls the solver thousands of times with the same ones). Read-only arrays."""
    per_robot = _COLUMNS.setdefault(robot, {})
    key = (arms, use_torso, use_base)
    hit = per_robot.get(key)
    if hit is None:
        active = active_tangent_columns(robot, list(arms), use_torso, use_base)
        mask = np.isin(active, active_tangent_columns(robot, list(arms), False, False)).astype(float)
        active.flags.writeable = False
        mask.flags.writeable = False
        hit = per_robot[key] = (active, mask)
    return hit


def _errors(
    robot: Robot, data: pin.Data, prob: _Problem
) -> tuple[list[pin.SE3], dict[str, float], dict[str, float]]:
    iMds, pos, rot = [], {}, {}
    for arm, fid, target in zip(prob.arms, prob.frame_ids, prob.targets, strict=True):
        iMd = data.oMf[fid].actInv(target)
        iMds.append(iMd)
        pos[arm] = float(np.linalg.norm(iMd.translation))
        rot[arm] = float(np.linalg.norm(pin.log3(iMd.rotation)))
    return iMds, pos, rot


def _blocked_columns(
    q: FloatArray, dv_active: FloatArray, active_v: np.ndarray, lo: FloatArray, hi: FloatArray
) -> np.ndarray:
    """Active tangent columns of 1-DoF joints at a limit whose step points out of the range."""
    joint = active_v - BASE_NV  # index into the joint vector; negative for base columns
    blocked = np.zeros(active_v.size, dtype=bool)
    is_joint = joint >= 0
    qj = q[BASE_NQ + joint[is_joint]]
    step = dv_active[is_joint]
    eps = 1e-9
    at_lo = (qj <= lo[joint[is_joint]] + eps) & (step < 0)
    at_hi = (qj >= hi[joint[is_joint]] - eps) & (step > 0)
    blocked[is_joint] = at_lo | at_hi
    return blocked


def _solve_from(robot: Robot, data: pin.Data, prob: _Problem, q0: FloatArray, cfg: IKConfig) -> IKResult:
    model = robot.model
    q = q0.copy()
    lo, hi = robot.lower_limits, robot.upper_limits
    n_rows = 6 * len(prob.arms)
    w = np.ones(n_rows)
    for k in range(len(prob.arms)):
        w[6 * k + 3 : 6 * k + 6] = cfg.rot_weight
    best_err = np.inf
    stall = 0
    it = 0
    while True:
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        iMds, pos, rot = _errors(robot, data, prob)
        converged = all(pos[a] <= cfg.pos_tol_m and rot[a] <= cfg.rot_tol_rad for a in prob.arms)
        if (converged and it >= cfg.min_iters) or it >= cfg.max_iters:
            return IKResult(converged, q, pos, rot, it)
        total = sum(pos.values()) + cfg.rot_weight * sum(rot.values())
        if total < best_err - 1e-6:
            best_err, stall = total, 0
        else:
            stall += 1
            if stall >= cfg.stall_iters:
                return IKResult(False, q, pos, rot, it)
        err = np.empty(n_rows)
        J = np.empty((n_rows, prob.active_v.size))
        for k, (fid, iMd) in enumerate(zip(prob.frame_ids, iMds, strict=True)):
            err[6 * k : 6 * k + 6] = pin.log6(iMd).vector
            Jf = pin.getFrameJacobian(model, data, fid, pin.LOCAL)[:, prob.active_v]
            J[6 * k : 6 * k + 6] = -pin.Jlog6(iMd.inverse()) @ Jf
        err *= w
        J *= w[:, None]
        JJt_inv = np.linalg.inv(J @ J.T + cfg.damping * np.eye(n_rows))
        dv_active = -J.T @ (JJt_inv @ err)
        # joints resting on a limit that the step would push further are dropped from this step's
        # Jacobian (an active set), so the other joints take up the motion instead of stalling
        blocked = _blocked_columns(q, dv_active, prob.active_v, lo, hi)
        if blocked.any():
            J[:, blocked] = 0.0
            JJt_inv = np.linalg.inv(J @ J.T + cfg.damping * np.eye(n_rows))
            dv_active = -J.T @ (JJt_inv @ err)
        if cfg.lift_frames and cfg.lift_gain > 0.0 and it < max(cfg.min_iters, 1):
            # one secondary step per call; the primary iterations that follow remove what the
            # damped null-space projection leaks into the end-effector error
            grad = np.zeros(prob.active_v.size)
            for frame in cfg.lift_frames:
                Jl = pin.getFrameJacobian(model, data, robot.frame_id(frame), pin.LOCAL_WORLD_ALIGNED)
                grad += Jl[2, prob.active_v] * prob.arm_column_mask  # arms only: not the base or torso
            lift = cfg.lift_gain * (grad - J.T @ (JJt_inv @ (J @ grad)))
            lift_norm = float(np.linalg.norm(lift))
            if lift_norm > cfg.lift_max_step:
                lift *= cfg.lift_max_step / lift_norm
            dv_active += lift
        norm = np.linalg.norm(dv_active)
        if norm > cfg.max_step:
            dv_active *= cfg.max_step / norm
        dv = np.zeros(model.nv)
        dv[prob.active_v] = dv_active
        q = pin.integrate(model, q, dv)
        q[BASE_NQ:] = np.clip(q[BASE_NQ:], lo, hi)
        it += 1


def solve_ik(
    robot: Robot,
    data: pin.Data,
    targets: dict[str, FloatArray],
    q_seed: FloatArray,
    cfg: IKConfig = IKConfig(),
) -> IKResult:
    """Single-seed whole-body IK from pinocchio configuration ``q_seed``.

    ``targets`` maps arm name to ``T_world_ee``. Joints without a role
    (other arm, head) stay at their seed values.
    """
    arms = list(targets)
    active, arm_mask = _columns(robot, tuple(arms), cfg.use_torso, cfg.use_base)
    prob = _Problem(
        frame_ids=[robot.frame_id(robot.spec.arms[a].ee_frame) for a in arms],
        arms=arms,
        targets=[pin.SE3(np.asarray(targets[a], dtype=float)) for a in arms],
        active_v=active,
        arm_column_mask=arm_mask,
    )
    q0 = q_seed.copy()
    q0[BASE_NQ:] = np.clip(q0[BASE_NQ:], robot.lower_limits, robot.upper_limits)
    res = _solve_from(robot, data, prob, q0, cfg)
    res.q[BASE_NQ:] = robot.nearest_equivalent(res.q[BASE_NQ:], q0[BASE_NQ:])
    return res


def solve_ik_multiseed(
    robot: Robot,
    data: pin.Data,
    targets: dict[str, FloatArray],
    seeds: list[FloatArray],
    cfg: IKConfig = IKConfig(),
    rng: np.random.Generator | None = None,
    accept: Callable[[FloatArray], bool] | None = None,
    random_within_m: float | None = None,
) -> IKResult:
    """IK from each given seed (e.g. current, then source posture), then random seeds.

    Random seeds keep the base and the non-active joints of the first seed and
    draw active joints uniformly within limits. Returns the first converged
    solution that ``accept`` (e.g. a collision test) takes, else the one with the
    smallest worst-arm position error (``success`` False when it converged but was
    not accepted). With ``random_within_m``, the random seeds run only when a given
    seed ended that close to its targets (converged but not accepted, or nearly
    converged): when every given seed stops far off, the targets are out of reach.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    candidates = list(seeds)
    arms = list(targets)
    active_joint_idx = [robot.joint_index(j) for a in arms for j in robot.spec.arms[a].joints]
    if cfg.use_torso:
        active_joint_idx += robot.joint_indices(robot.spec.torso)
    best: IKResult | None = None
    n_total = len(candidates) + cfg.n_random_seeds
    for k in range(n_total):
        if k < len(candidates):
            q0 = candidates[k]
        else:
            if (
                k == len(candidates)
                and random_within_m is not None
                and best is not None
                and best.worst_pos_err_m > random_within_m
            ):
                n_total = k
                break
            q0 = seeds[0].copy()
            rand = robot.random_joints(rng)
            q0[BASE_NQ + np.asarray(active_joint_idx)] = rand[active_joint_idx]
        res = solve_ik(robot, data, targets, q0, cfg)
        if k >= len(candidates):  # a random seed: its rolls the turns nearest the current posture's
            res.q[BASE_NQ:] = robot.nearest_equivalent(res.q[BASE_NQ:], seeds[0][BASE_NQ:])
        res.seeds_tried, res.seed_index = k + 1, k
        if res.success:
            if accept is None or accept(res.q):
                return res
            res.success = False  # converged, but rejected (e.g. in collision): try the next seed
        if best is None or res.worst_pos_err_m < best.worst_pos_err_m:
            best = res
    assert best is not None
    best.seeds_tried = n_total
    return best


LOOK_AT_STEP_TOL_RAD = 1e-6  # look_at at a joint limit: a remaining step this small has converged


def _turn_ray_through(
    axis: FloatArray, origin: FloatArray, p_ray: FloatArray, u_ray: FloatArray, target: FloatArray
) -> float:
    """Angle (rad, right-handed about the unit ``axis`` through ``origin``) that turns the ray from
    ``p_ray`` along ``u_ray`` so that, projected onto the plane normal to the axis, it passes through
    ``target``; where no turn reaches it (the target nearer the axis than the ray passes), the turn that
    brings the ray's nearest point to the axis in line with it. 0 for a ray along the axis. World frame.

    Turning the ray by theta is turning the target by -theta: the ray must meet the circle about the axis
    through the target, at ``m``; theta turns ``m`` onto the target."""

    def flat(v: FloatArray) -> FloatArray:
        return v - float(v @ axis) * axis

    c, u, t = flat(p_ray - origin), flat(u_ray), flat(target - origin)
    n_u = math.sqrt(float(u @ u))
    if n_u < 1e-9:
        return 0.0
    u = u / n_u
    b = float(c @ u)
    disc = b * b - float(c @ c) + float(t @ t)
    m = c + (-b + math.sqrt(disc) if disc > 0.0 else -b) * u
    return math.atan2(float(axis @ np.cross(m, t)), float(m @ t))


def look_at(
    robot: Robot,
    data: pin.Data,
    q: FloatArray,
    camera: str,
    p_world: FloatArray,
    joints: list[str] | None = None,
    iters: int = 12,
) -> FloatArray:
    """Pinocchio configuration with the head joints turned so ``camera``'s optical axis points at ``p_world``.

    Gauss-Newton on the angle between the camera's z axis (OpenCV optical frame) and
    the direction to the point, over ``joints`` (the registry's head joints by default),
    within joint limits. Other coordinates of ``q`` are unchanged.

    A point beyond the head's range (the floor right before the robot, below the tilt limit) leaves joints
    at a limit their step pushes past. They hold there and the others turn alone: one remaining joint by
    the exact turn that lays the optical axis through the point in the plane normal to the joint's axis
    (:func:`_turn_ray_through`; Gauss-Newton's step there shrinks with the cosines of both elevations and
    crawls), several by Gauss-Newton on their columns. It stops when that step vanishes, so neighbouring
    frames converge to neighbouring postures instead of wherever ``iters`` ran out.
    """
    names = joints if joints is not None else robot.spec.head
    idx_j = np.asarray(robot.joint_indices(names))
    cols = BASE_NV + idx_j
    qi = BASE_NQ + idx_j
    lo, hi = robot.lower_limits[idx_j], robot.upper_limits[idx_j]
    fid = robot.frame_id(robot.camera(camera).frame)
    jids = [robot.model.getJointId(n) for n in names]
    T_frame_cam = robot.T_frame_cam(camera)
    target = np.asarray(p_world, dtype=float)
    q = q.copy()
    for _ in range(iters):
        # one forward kinematics pass per iteration: the Jacobian's also places the camera's frame
        J_full = pin.computeFrameJacobian(robot.model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        T = data.oMf[fid].homogeneous @ T_frame_cam
        z = T[:3, 2]
        d = target - T[:3, 3]
        d /= max(math.sqrt(float(d @ d)), 1e-9)
        err = np.array([z[1] * d[2] - z[2] * d[1], z[2] * d[0] - z[0] * d[2], z[0] * d[1] - z[1] * d[0]])
        facing = float(z @ d)
        n_err = math.sqrt(float(err @ err))
        if n_err < 1e-4 and facing > 0:
            break
        if facing < 0:  # pointing away: rotate by a big step about any perpendicular axis
            err = err / max(n_err, 1e-9)
        J = J_full[3:, cols]
        dq = np.linalg.lstsq(J, err, rcond=None)[0]
        held = ((q[qi] <= lo) & (dq < 0.0)) | ((q[qi] >= hi) & (dq > 0.0))
        if facing > 0 and held.any():
            free = np.flatnonzero(~held)
            dq = np.zeros_like(dq)
            if len(free) == 1:
                j = int(free[0])
                a = J[:, j] / max(float(np.linalg.norm(J[:, j])), 1e-12)
                dq[j] = _turn_ray_through(a, data.oMi[jids[j]].translation, T[:3, 3], z, target)
            elif len(free) > 1:
                dq[free] = np.linalg.lstsq(J[:, free], err, rcond=None)[0]
            if float(np.abs(dq).max()) < LOOK_AT_STEP_TOL_RAD:
                break  # at the nearest posture the limits allow
        q[qi] = np.clip(q[qi] + np.clip(dq, -0.5, 0.5), lo, hi)
    return q
