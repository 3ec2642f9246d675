"""Robot State Expansion inside the planner (paper appendix "Corrective State Expansion").

Three perturbations of the robot's own state, each sampled, then re-validated; the world tests (grid,
collision, replay) are the caller's callables, so this module holds the sampling and acceptance logic:

* :func:`expand_nav_start` (navigation): a new start ``p_s`` in the area-uniform cone behind the approach
  direction (eq. cone_sample); the object, the endpoint and the EE targets co-rotate about the object by
  the closed-form yaw of eq. corotate, so the base drives straight from ``p_s`` to the rotated endpoint
  and arrives with its planned heading; the start yaw is the first candidate with the target in view and
  the ray clear (else the best-facing one); accepted on the densified path's collision check (eq.
  nav_feas) and the caller's re-validation of the rotated contact.
* :func:`arm_drift_offsets` (navigation): at a random frame, a bounded Gaussian joint offset graduated
  proximal-to-distal on every arm, reached by a short min-jerk onset and recovered by an ease-out to the
  carried posture (:mod:`services.expansion.drift`); the onset (ours) keeps the joints within their
  velocity and acceleration limits, which the paper's instantaneous injection would break.
* :func:`cycloid_approach` (manipulation): the end of the approach becomes a cone-cycloid EE path from a
  start sampled in the cone behind the contact's first gripper pose to exactly that pose
  (:mod:`services.expansion.cycloid`), tracked by per-frame IK of the active arms under tight tolerances,
  every frame collision-free, within the joint limits.

Frames: world (z up, metres, radians); planar base poses ``b_world = (x, y, yaw)``; ``T_world_*`` 4x4;
joint vectors in the robot model's order (pinocchio ``q`` adds the planar root).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.expansion.config import (
    APPROACH_CYCLOID,
    ARM_DRIFT,
    NAV_START_CONE,
    ApproachCycloidConfig,
    ArmDriftConfig,
    NavStartConeConfig,
)
from services.expansion.cycloid import cone_cycloid_at, sample_cone_cycloid_start
from services.expansion.drift import drift_envelope, drift_frames, sample_drift_offset
from services.expansion.geometry import (
    co_rotation_yaw,
    rotate_base_about,
    sample_cone_start,
    start_yaw,
)
from services.geometry.motion import min_jerk
from services.geometry.transforms import pose_error, wrap_angle
from services.robots.ik import IKConfig, solve_ik
from services.robots.kinematics import ee_pose
from services.robots.model import FloatArray, Robot

# ---------------------------------------------------------------------------------------------------
# navigation start cone
# ---------------------------------------------------------------------------------------------------


@dataclass
class NavStart:
    """An accepted navigation start: ``p_world_start`` (2,) and ``yaw_start`` (rad; ``start_visible`` when
    the target is in view there), the co-rotation ``dpsi`` (rad, about the object's vertical axis) and the
    rotated endpoint ``b_world_end`` (3,); ``base_path`` (N, 3) the retimed drive, ``waypoints`` (K, 2)."""

    p_world_start: FloatArray
    yaw_start: float
    start_visible: bool
    dpsi: float
    b_world_end: FloatArray
    base_path: FloatArray
    waypoints: FloatArray

    def event(self, contact: int, T_world_obj: FloatArray, routed: bool) -> dict[str, Any]:
        """The ``feasibility["cse"]`` event; ``p_obj_start`` is the start in the frame of the (co-rotated)
        object at rest, ``T_world_obj``."""
        p = np.asarray(T_world_obj, dtype=np.float64)
        p_obj = p[:3, :3].T @ (np.array([*self.p_world_start[:2], 0.0]) - p[:3, 3])
        return {
            "kind": NAV_START_CONE,
            "contact": contact,
            "p_world_start": np.round(self.p_world_start, 4).tolist(),
            "p_obj_start": np.round(p_obj[:2], 4).tolist(),
            "yaw_start": round(self.yaw_start, 4),
            "start_visible": self.start_visible,
            "co_rotation_yaw": round(self.dpsi, 5),
            "b_world_end": np.round(self.b_world_end, 4).tolist(),
            "routed": routed,
        }


@dataclass(frozen=True)
class HeadModel:
    """The head camera in the base frame for the start-yaw rule: position ``p_base_head`` (3,), forward
    axis ``d_base_head`` (3,), and the largest head-to-object angle ``theta_max`` (rad) still in view."""

    p_base_head: FloatArray
    d_base_head: FloatArray
    theta_max: float

    @classmethod
    def from_camera(cls, T_base_cam: FloatArray, hfov_rad: float, pan_range_rad: float) -> HeadModel:
        """The head camera at ``T_base_cam`` (OpenCV optical: z forward) in the carried posture; the target
        counts as in view within half the field of view plus the pan the head can still turn."""
        T = np.asarray(T_base_cam, dtype=np.float64)
        return cls(T[:3, 3].copy(), T[:3, 2].copy(), 0.5 * hfov_rad + pan_range_rad)


def start_yaw_candidates(drive_yaw: float, n_more: int) -> FloatArray:
    """The drive heading first (no turn before driving), then ``n_more`` headings evenly spaced after it."""
    return np.asarray(wrap_angle(drive_yaw + 2.0 * math.pi * np.arange(n_more + 1) / (n_more + 1)))


def expand_nav_start(
    cfg: NavStartConeConfig,
    rng: np.random.Generator,
    *,
    b_world_end: FloatArray,
    p_world_obj: FloatArray,
    head: HeadModel,
    route: Callable[[FloatArray, float], FloatArray | None] | None,
    yaw_current: float = 0.0,
    retime: Callable[[FloatArray, float, float], FloatArray],
    drive_free: Callable[[FloatArray, FloatArray], bool],
    path_free: Callable[[FloatArray, float], bool],
    ray_clear: Callable[[FloatArray, FloatArray], bool] | None = None,
) -> tuple[NavStart | None, Counter[str]]:
    """Up to ``cfg.attempts`` cone starts; the first that passes every test (module docstring) is returned.

    ``b_world_end``: the planned endpoint ``(x, y, psi_e)``; the approach direction is its heading
    ``[cos psi_e, sin psi_e]`` (the planned path comes straight in along it). ``p_world_obj`` (3,): the
    co-rotation pivot (the object). ``route(p_s, yaw)``: waypoints (K, 2) from where the robot is to
    ``p_s``, arriving along ``yaw``, or None when unreachable, the robot leaving with its heading
    ``yaw_current``; ``route=None`` makes ``p_s`` the start itself (the first navigation of a trajectory),
    with the start yaw of the visibility rule.
    ``retime(waypoints, yaw0, yaw1)``: the base trajectory (N, 3). ``drive_free(p_a, p_b)``: the
    footprint's straight drive on the occupancy grid (also called with ``p_a == p_b`` for the start
    disc). ``path_free(base_path, dpsi)``: the densified whole-body sweep with the object co-rotated.
    ``ray_clear(p_head, p_obj)``: line of sight (None: always clear).

    Returns the start (or None) and the rejected starts by cause (``no_root``, ``footprint``,
    ``route``, ``path_collision``).
    """
    b_e = np.asarray(b_world_end, dtype=np.float64)
    p_o = np.asarray(p_world_obj, dtype=np.float64)
    d_app = np.array([math.cos(b_e[2]), math.sin(b_e[2])])
    rejected: Counter[str] = Counter()
    for _ in range(cfg.attempts):
        p_s = sample_cone_start(rng, b_e[:2], d_app, cfg.radius_m, cfg.half_angle_rad)
        dpsi = co_rotation_yaw(p_s, p_o, b_e[:2], float(b_e[2]))
        if dpsi is None:
            rejected["no_root"] += 1
            continue
        b_end = rotate_base_about(b_e, p_o, dpsi)
        if not (drive_free(p_s, p_s) and drive_free(p_s, b_end[:2])):
            rejected["footprint"] += 1
            continue
        drive_yaw = float(b_end[2])  # the heading from p_s to the rotated endpoint, by construction
        if route is None:
            yaw0, visible = start_yaw(
                p_s,
                p_o,
                start_yaw_candidates(drive_yaw, cfg.yaw_candidates),
                head.theta_max,
                head.p_base_head,
                head.d_base_head,
                ray_clear,
            )
            waypoints = np.stack([p_s, b_end[:2]])
            path = retime(waypoints, yaw0, drive_yaw)
        else:
            to_start = route(p_s, drive_yaw)
            if to_start is None:
                rejected["route"] += 1
                continue
            yaw0, visible = float(yaw_current), True  # it arrives at p_s facing the endpoint
            waypoints = np.vstack([to_start, b_end[None, :2]])
            path = retime(waypoints, yaw0, drive_yaw)
        if not path_free(path, dpsi):
            rejected["path_collision"] += 1
            continue
        return NavStart(p_s, float(path[0, 2]), visible, float(dpsi), b_end, path, waypoints), rejected
    return None, rejected


# ---------------------------------------------------------------------------------------------------
# arm drift
# ---------------------------------------------------------------------------------------------------


def graduated_arm_sigmas(sigma_groups: tuple[float, ...] | list[float], n_joints: int) -> FloatArray:
    """Per-joint sigmas (n_joints,) of one arm chain (shoulder first) from the spec's proximal-to-distal
    groups, linearly interpolated over the chain so any arm length works (a single group is constant)."""
    g = np.asarray(sigma_groups, dtype=np.float64)
    if len(g) == 1:
        return np.full(n_joints, float(g[0]))
    return np.asarray(np.interp(np.linspace(0.0, 1.0, n_joints), np.linspace(0.0, 1.0, len(g)), g))


@dataclass
class ArmDrift:
    """Offsets (N, J) to add to the navigation joints, the drawn offset ``delta`` (J,) (zero off the arms),
    the frame the drift starts at, its peak frame and the frame it has recovered by."""

    offsets: FloatArray
    delta: FloatArray
    inject_frame: int
    peak_frame: int
    recovered_frame: int

    def event(self, contact: int, first_frame: int) -> dict[str, Any]:
        """The ``feasibility["cse"]`` event, frames as trajectory frames (the navigation starts at
        ``first_frame``), the offset by joint index."""
        return {
            "kind": ARM_DRIFT,
            "contact": contact,
            "inject_frame": first_frame + self.inject_frame,
            "peak_frame": first_frame + self.peak_frame,
            "recovered_frame": first_frame + self.recovered_frame,
            "max_abs_rad": round(float(np.max(np.abs(self.delta), initial=0.0)), 5),
            "delta_rad": {int(j): round(float(self.delta[j]), 5) for j in np.flatnonzero(self.delta)},
        }


def arm_drift_offsets(
    cfg: ArmDriftConfig,
    rng: np.random.Generator,
    robot: Robot,
    joints_carried: FloatArray,
    n_frames: int,
    fps: float,
    v_max: FloatArray,
    a_max: FloatArray,
) -> ArmDrift | None:
    """A drift of every arm's joints over a navigation of ``n_frames`` frames from ``joints_carried`` (J,)
    (module docstring): ``sigma`` graduated along each chain (:func:`graduated_arm_sigmas`), samples
    clipped to ``+-n_sigma_bound sigma``, to ``+-max_rad`` and to the joint limits; the timing from
    :func:`drift_frames` within ``v_max`` / ``a_max`` (J,). None when the navigation is too short to
    hold the onset and the recovery."""
    q = np.asarray(joints_carried, dtype=np.float64)
    idx = [i for a in robot.spec.arms for i in robot.arm_joint_indices(a)]
    sigma = np.concatenate(
        [graduated_arm_sigmas(cfg.sigma_rad, len(robot.arm_joint_indices(a))) for a in robot.spec.arms]
    )
    lo = np.maximum(robot.lower_limits[idx], q[idx] - cfg.max_rad)
    hi = np.minimum(robot.upper_limits[idx], q[idx] + cfg.max_rad)
    d_arm = sample_drift_offset(rng, q[idx], sigma, lo, hi, cfg.n_sigma_bound)
    delta = np.zeros_like(q)
    delta[idx] = d_arm
    n_on, n_rec = drift_frames(d_arm, np.asarray(v_max)[idx], np.asarray(a_max)[idx], fps, cfg.recovery_s)
    last = n_frames - 1 - n_on - n_rec
    if last < 0:
        return None
    f = int(rng.integers(0, last + 1))
    w = drift_envelope(n_frames, f, n_on, n_rec)
    return ArmDrift(w[:, None] * delta[None], delta, f, f + n_on, f + n_on + n_rec)


# ---------------------------------------------------------------------------------------------------
# cone-cycloid approach
# ---------------------------------------------------------------------------------------------------


@dataclass
class CycloidApproach:
    """The accepted approach end: ``joints`` (N, J) from the cycloid's start posture to the contact's
    first posture (the last row is it exactly), the EE targets per arm (N, 4, 4), the sampled starts and
    the worst per-frame IK errors (m, rad)."""

    joints: FloatArray
    T_world_ee: dict[str, FloatArray]
    T_world_ee_start: dict[str, FloatArray]
    max_pos_err_m: float
    max_rot_err_rad: float

    def event(self, contact: int) -> dict[str, Any]:
        """The ``feasibility["cse"]`` event: the frames it spans, each start's distance from its target."""
        return {
            "kind": APPROACH_CYCLOID,
            "contact": contact,
            "frames": len(self.joints),
            "start_distance_m": {
                a: round(float(np.linalg.norm(T[:3, 3] - self.T_world_ee[a][-1][:3, 3])), 4)
                for a, T in self.T_world_ee_start.items()
            },
            "max_pos_err_mm": round(1e3 * self.max_pos_err_m, 3),
            "max_rot_err_deg": round(math.degrees(self.max_rot_err_rad), 3),
        }


def _curve_length(
    T_start: FloatArray, T_target: FloatArray, axis_ee: tuple[float, float, float], cfg: ApproachCycloidConfig
) -> float:
    p = cone_cycloid_at(T_start, T_target, np.linspace(0.0, 1.0, 200), axis_ee, cfg.density_power)
    return float(np.linalg.norm(np.diff(p[:, :3, 3], axis=0), axis=1).sum())


def cycloid_approach(
    robot: Robot,
    data: Any,
    cfg: ApproachCycloidConfig,
    rng: np.random.Generator,
    *,
    b_world: FloatArray,
    joints_goal: FloatArray,
    arms: list[str],
    fps: float,
    v_max: FloatArray,
    a_max: FloatArray,
    ik: IKConfig,
    frame_free: Callable[[FloatArray], bool],
) -> tuple[CycloidApproach | None, Counter[str]]:
    """Up to ``cfg.attempts`` cone-cycloid approaches ending at the EE poses of ``joints_goal`` (J,) at base
    ``b_world`` (the contact's first posture); the first accepted is returned (module docstring).

    Per attempt and arm: a start in the cone behind the target (:func:`sample_cone_cycloid_start`, radii
    ``start_distance_m``, ``half_angle_rad``), the curve timed by a min-jerk progress over
    ``max(min_duration_s, length / ee_speed_m_s)``; per-frame IK (``ik``, base fixed) runs backward from
    ``joints_goal``, each frame seeded by the next, so the last frame is ``joints_goal`` itself; every frame
    must meet ``eps_p_m`` / ``eps_R_rad`` and ``frame_free(q)``. When the joints' finite differences exceed
    ``v_max`` / ``a_max`` the duration is stretched by the excess (twice at most).

    Returns the approach (or None) and the rejected attempts by cause (``ik``, ``collision``, ``limits``).
    """
    b = np.asarray(b_world, dtype=np.float64)
    q_goal = robot.q(b, np.asarray(joints_goal, dtype=np.float64))
    T_target = {a: ee_pose(robot, data, q_goal, a) for a in arms}
    axis = {a: robot.spec.arms[a].approach_axis for a in arms}  # in each arm's EE frame (registry)
    rejected: Counter[str] = Counter()
    for _ in range(cfg.attempts):
        T_start = {
            a: sample_cone_cycloid_start(rng, T_target[a], *cfg.start_distance_m, cfg.half_angle_rad, axis[a])
            for a in arms
        }
        length = max(_curve_length(T_start[a], T_target[a], axis[a], cfg) for a in arms)
        duration = max(cfg.min_duration_s, length / cfg.ee_speed_m_s)
        for _stretch in range(3):
            n = max(2, math.ceil(duration * fps) + 1)
            u = min_jerk(np.arange(n) / (n - 1))
            u[0], u[-1] = 0.0, 1.0
            poses = {a: cone_cycloid_at(T_start[a], T_target[a], u, axis[a], cfg.density_power) for a in arms}
            result = _track_backward(robot, data, cfg, q_goal, poses, ik, frame_free)
            if isinstance(result, str):
                rejected[result] += 1
                break
            joints, e_p, e_r = result
            excess = _limit_excess(joints, fps, v_max, a_max)
            if excess <= 1.0:
                return CycloidApproach(joints, poses, T_start, e_p, e_r), rejected
            duration *= 1.1 * excess
        else:
            rejected["limits"] += 1
    return None, rejected


def _track_backward(
    robot: Robot,
    data: Any,
    cfg: ApproachCycloidConfig,
    q_goal: FloatArray,
    poses: dict[str, FloatArray],
    ik: IKConfig,
    frame_free: Callable[[FloatArray], bool],
) -> tuple[FloatArray, float, float] | str:
    n = len(next(iter(poses.values())))
    out = np.empty((n, robot.n_joints))
    out[-1] = robot.split(q_goal)[1]
    q = q_goal
    worst_p = worst_r = 0.0
    for i in range(n - 2, -1, -1):
        targets = {a: T[i] for a, T in poses.items()}
        res = solve_ik(robot, data, targets, q, ik)
        for a, T in targets.items():
            dp, dr = pose_error(ee_pose(robot, data, res.q, a), T)
            worst_p, worst_r = max(worst_p, float(dp)), max(worst_r, float(dr))
        if worst_p > cfg.eps_p_m or worst_r > cfg.eps_R_rad:
            return "ik"
        if not frame_free(res.q):
            return "collision"
        q = res.q
        out[i] = robot.split(q)[1]
    return out, worst_p, worst_r


def _limit_excess(joints: FloatArray, fps: float, v_max: FloatArray, a_max: FloatArray) -> float:
    """The largest ratio of a joint's finite-difference velocity to ``v_max``, or the square root of its
    acceleration's to ``a_max`` (the time stretch that brings both within the limits)."""
    if len(joints) < 3:
        return 0.0
    v = np.abs(np.diff(joints, axis=0)) * fps
    a = np.abs(np.diff(joints, 2, axis=0)) * fps * fps
    return float(max(np.max(v / v_max), math.sqrt(float(np.max(a / a_max)))))
