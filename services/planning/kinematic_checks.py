"""The independent checker's checks on arrays: joint and base limits by finite differences, the replayed end
effectors, the closed chain of two hands on one object, and the camera poses (the checker's module doc
lists each kind). Each takes the trajectory and what pybullet computed for it (end-effector and camera
poses, URDF limits) and adds what failed to :class:`~services.planning.check_report.Messages`.

Frames: world frame of the trajectory's world (z up); poses 4x4 ``T_world_*`` stacks over frames.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from services.planning.check_math import pose_distance, wrap
from services.planning.check_report import CONTACT_ACCEL_FACTOR, CheckConfig, Messages
from services.planning.source_task import CARRY_MAX_EE_DISTANCE_M, GRIPPER_CLOSED, SourceTask
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.robots.model import Robot
from services.robots.spec import Base

FloatArray = NDArray[np.float64]
_LIMIT_EPS = 1e-6  # rad or m: float noise allowed past a position limit
# m/s across a differential drive's heading: wheel slip and float noise, far below any sideways drive
LATERAL_TOL_M_S = 0.01


def check_limits(
    traj: Trajectory,
    robot: Robot,
    joint_limits: list[tuple[float, float, float]],
    cfg: CheckConfig,
    msgs: Messages,
    source: SourceTask | None = None,
) -> None:
    """``joint_limits``, ``velocity``, ``acceleration`` and ``base_limits`` (the checker's module doc).
    ``joint_limits[j]``: the URDF's ``(lower, upper, max velocity)`` of ``traj.joint_names[j]`` (lower
    above upper: unbounded)."""
    fps = float(traj.fps)
    q = np.asarray(traj.joints, dtype=float)
    names = list(traj.joint_names)
    info = joint_limits
    lower = np.array([lo for lo, hi, _ in info])
    upper = np.array([hi for lo, hi, _ in info])
    bounded = upper >= lower  # pybullet reports (0, -1) for unbounded joints
    low = bounded & (q < lower - _LIMIT_EPS)
    high = bounded & (q > upper + _LIMIT_EPS)
    for i in np.flatnonzero((low | high).any(axis=1)):
        j = int(np.flatnonzero(low[i] | high[i])[0])
        bound = lower[j] if low[i, j] else upper[j]
        msgs.add(
            "joint_limits",
            f"frame {i}: joint {names[j]} = {q[i, j]:.4f} is beyond its limit {bound:.4f}",
            frame=int(i),
        )
    if len(q) >= 2:
        vmax = np.array([v for _, _, v in info]) * robot.spec.joint_velocity_scale
        v = np.diff(q, axis=0) * fps
        ratio = np.where(vmax > 0, np.abs(v) / np.where(vmax > 0, vmax, 1.0), 0.0)
        for i in np.flatnonzero((ratio > cfg.velocity_tol).any(axis=1)):
            j = int(np.argmax(ratio[i]))
            msgs.add(
                "velocity",
                f"frame {i}->{i + 1}: joint {names[j]} moves at {abs(v[i, j]):.3f}/s > limit {vmax[j]:.3f}/s",
                frame=int(i),
            )
    if len(q) >= 3:
        amax = cfg.acceleration_limit or robot.spec.joint_acceleration_limit
        # replayed contact frames are held to the demo's own peak acceleration there (x1.5) when it is
        # higher: a replay cannot be smoother than the demonstration it replays
        amax_frame = np.full(len(q), float(amax))
        if source is not None:
            for seg in traj.segments:
                if (
                    seg.kind != "contact"
                    or seg.contact is None
                    or not 0 <= seg.contact < len(source.contacts)
                ):
                    continue
                js = np.asarray(source.contacts[seg.contact].joints, dtype=float)
                js = js[seg.source_start : seg.source_start + (seg.end - seg.start)]
                peak = float(np.abs(np.diff(js, 2, axis=0)).max()) * fps * fps if len(js) >= 3 else 0.0
                lo, hi = max(seg.start - 1, 0), min(seg.end + 1, len(q))
                amax_frame[lo:hi] = np.maximum(amax_frame[lo:hi], CONTACT_ACCEL_FACTOR * peak)
        a = (q[2:] - 2 * q[1:-1] + q[:-2]) * fps * fps
        limit = amax_frame[1:-1, None]
        for k in np.flatnonzero((np.abs(a) > limit * cfg.acceleration_tol).any(axis=1)):
            j = int(np.argmax(np.abs(a[k])))
            msgs.add(
                "acceleration",
                f"frame {k + 1}: joint {names[j]} accelerates at {abs(a[k, j]):.3f}/s^2 "
                f"> limit {amax_frame[k + 1]:.3f}/s^2",
                frame=int(k + 1),
            )
    check_base_limits(robot.spec.base, np.asarray(traj.base, dtype=float), fps, cfg, msgs)


def check_base_limits(spec: Base, base: FloatArray, fps: float, cfg: CheckConfig, msgs: Messages) -> None:
    """Base speed, yaw rate and their accelerations (finite differences at ``fps``) against ``spec``; a
    differential drive's sideways speed (across its heading halfway through the step, so an arc passes)
    against :data:`LATERAL_TOL_M_S`."""
    if len(base) < 2:
        return
    v_xy = np.diff(base[:, :2], axis=0) * fps  # world frame, m/s
    w = wrap(np.diff(base[:, 2])) * fps
    if spec.drive == "differential":
        yaw_mid = base[:-1, 2] + 0.5 * w / fps
        v_side = -np.sin(yaw_mid) * v_xy[:, 0] + np.cos(yaw_mid) * v_xy[:, 1]
        for i in np.flatnonzero(np.abs(v_side) > LATERAL_TOL_M_S):
            msgs.add(
                "base_limits",
                f"frame {i}->{i + 1}: the base moves sideways at {abs(v_side[i]):.3f} m/s; a differential "
                "drive moves along its heading only",
                frame=int(i),
            )
    speed = np.linalg.norm(v_xy, axis=1)
    for i in np.flatnonzero(speed > spec.max_linear_velocity * cfg.velocity_tol):
        msgs.add(
            "base_limits",
            f"frame {i}->{i + 1}: base moves at {speed[i]:.3f} m/s "
            f"> limit {spec.max_linear_velocity:.3f} m/s",
            frame=int(i),
        )
    for i in np.flatnonzero(np.abs(w) > spec.max_angular_velocity * cfg.velocity_tol):
        msgs.add(
            "base_limits",
            f"frame {i}->{i + 1}: base turns at {abs(w[i]):.3f} rad/s "
            f"> limit {spec.max_angular_velocity:.3f} rad/s",
            frame=int(i),
        )
    if len(base) < 3:
        return
    acc = np.linalg.norm(np.diff(v_xy, axis=0), axis=1) * fps
    alpha = np.abs(np.diff(w)) * fps
    for k in np.flatnonzero(acc > spec.max_linear_acceleration * cfg.acceleration_tol):
        msgs.add(
            "base_limits",
            f"frame {k + 1}: base accelerates at {acc[k]:.3f} m/s^2 "
            f"> limit {spec.max_linear_acceleration:.3f} m/s^2",
            frame=int(k + 1),
        )
    for k in np.flatnonzero(alpha > spec.max_angular_acceleration * cfg.acceleration_tol):
        msgs.add(
            "base_limits",
            f"frame {k + 1}: base yaw accelerates at {alpha[k]:.3f} rad/s^2 > limit "
            f"{spec.max_angular_acceleration:.3f}",
            frame=int(k + 1),
        )


def check_replay(
    traj: Trajectory,
    source: SourceTask,
    T_ee: dict[str, FloatArray],
    robot_id: str,
    cfg: CheckConfig,
    msgs: Messages,
) -> tuple[float, float]:
    """``replay_ee``: on contact segments each end effector ``T_ee[arm]`` (N, 4, 4, the checker's FK)
    against ``T_delta @ T_world_ee_src``; returns the largest position (m) and rotation (deg) errors."""
    max_pos, max_rot = 0.0, 0.0
    for seg in traj.segments:
        if seg.kind != "contact":
            continue
        problem = _replay_problem(seg, source)
        if problem is not None:
            msgs.add("replay_ee", f"contact segment {seg.label!r}: {problem}")
            continue
        assert seg.contact is not None and seg.T_delta is not None
        contact = source.contacts[seg.contact]
        T_delta = np.asarray(seg.T_delta, dtype=float)
        for arm in seg.arms:
            if arm not in T_ee:
                msgs.add("replay_ee", f"contact segment {seg.label!r}: {robot_id} has no arm {arm!r}")
                continue
            window = slice(seg.source_start, seg.source_start + (seg.end - seg.start))
            target = T_delta @ np.asarray(contact.T_world_ee[arm], dtype=float)[window]
            pos, rot = pose_distance(T_ee[arm][seg.start : seg.end], target)
            max_pos, max_rot = max(max_pos, float(pos.max())), max(max_rot, float(rot.max()))
            bad = (pos > cfg.ee_pos_tol_m) | (rot > cfg.ee_rot_tol_deg)
            for k in np.flatnonzero(bad):
                msgs.add(
                    "replay_ee",
                    f"frame {seg.start + k}: {arm} end effector is {1e3 * pos[k]:.2f} mm / "
                    f"{rot[k]:.2f} deg from its replay target (segment {seg.label!r}, source frame {k})",
                    frame=int(seg.start + k),
                )
    return max_pos, max_rot


def check_closed_chain(
    traj: Trajectory, T_ee: dict[str, FloatArray], cfg: CheckConfig, msgs: Messages
) -> tuple[float, float, int]:
    """The ``closed_chain`` check (the checker's module doc); returns the largest position (m) and rotation
    (deg) drift of the hands' relative pose and the number of two-handed frames."""
    arms = sorted(a for a in traj.grippers if a in T_ee)
    worst_p = worst_r = 0.0
    held_frames = 0
    for name, T_obj in traj.objects.items():
        p_obj = np.asarray(T_obj, dtype=float)[:, :3, 3]
        holding = np.stack(
            [
                (np.asarray(traj.grippers[a]) >= GRIPPER_CLOSED)
                & (np.linalg.norm(T_ee[a][:, :3, 3] - p_obj, axis=1) <= CARRY_MAX_EE_DISTANCE_M)
                & np.asarray(traj.object_contact[name], dtype=bool)
                for a in arms
            ]
        )  # (A, N)
        held = holding.sum(axis=0) >= 2
        i = 0
        while i < len(held):
            if not held[i]:
                i += 1
                continue
            who = holding[:, i]
            j = i
            while j < len(held) and held[j] and np.array_equal(holding[:, j], who):
                j += 1
            hands = [a for a, w in zip(arms, who, strict=True) if w]
            first = hands[0]
            for other in hands[1:]:
                rel = np.linalg.inv(T_ee[first][i:j]) @ T_ee[other][i:j]
                pos, rot = pose_distance(rel, np.broadcast_to(rel[0], rel.shape))
                worst_p, worst_r = max(worst_p, float(pos.max())), max(worst_r, float(rot.max()))
                for k in np.flatnonzero((pos > cfg.ee_pos_tol_m) | (rot > cfg.ee_rot_tol_deg)):
                    msgs.add(
                        "closed_chain",
                        f"frame {i + k}: {other} hand is {1e3 * pos[k]:.2f} mm / {rot[k]:.2f} deg off "
                        f"its pose relative to the {first} hand at frame {i}, both holding {name}",
                        frame=int(i + k),
                    )
            held_frames += j - i
            i = j
    return worst_p, worst_r, held_frames


def check_cameras(traj: Trajectory, T_cam: dict[str, FloatArray], cfg: CheckConfig, msgs: Messages) -> None:
    """``camera``: the trajectory's camera poses against ``T_cam`` (the checker's FK and mount offset)."""
    for cam, T in traj.cameras.items():
        pos, rot = pose_distance(np.asarray(T, dtype=float), T_cam[cam])
        for i in np.flatnonzero((pos > cfg.camera_pos_tol_m) | (rot > cfg.camera_rot_tol_deg)):
            msgs.add(
                "camera",
                f"frame {i}: camera {cam} pose is {1e3 * pos[i]:.2f} mm / {rot[i]:.2f} deg "
                "from the robot's FK",
                frame=int(i),
            )


def _replay_problem(seg: TrajectorySegment, source: SourceTask) -> str | None:
    if seg.contact is None or not 0 <= seg.contact < len(source.contacts):
        return f"contact index {seg.contact} is not one of the source task's {len(source.contacts)} contacts"
    if seg.T_delta is None or np.asarray(seg.T_delta).shape != (4, 4):
        return "no 4x4 relocation T_delta"
    contact = source.contacts[seg.contact]
    if seg.source_start < 0 or seg.source_start + (seg.end - seg.start) > contact.n_frames:
        return (
            f"frames {seg.source_start}..{seg.source_start + seg.end - seg.start} of the source contact's "
            f"{contact.n_frames}"
        )
    missing = [a for a in seg.arms if a not in contact.T_world_ee]
    if missing:
        return f"the source contact has no end-effector poses for arms {missing}"
    return None
