"""Scripted teleoperation: a builder that appends per-frame robot and object states.

The builder keeps the *true* state of the demo (world frame, z up): base pose
``(x, y, yaw)``, joint vector, gripper closures, object poses ``T_world_obj``
and which arm holds which object. Motions are appended as whole primitives
(drive along a path, move an arm in joint space or along a Cartesian line,
close a gripper); the head tracks a look-at point with a first-order lag
the way an operator's head-camera view follows the target.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from services.demo.schema import Segment
from services.demo.sim.motion import smooth_noise
from services.geometry.motion import MIN_JERK_PEAK, interpolate_poses, min_jerk, turn_drive_turn
from services.robots.ik import IKConfig, IKResult, look_at, solve_ik, solve_ik_multiseed
from services.robots.kinematics import ee_pose, forward_kinematics
from services.robots.model import BASE_NQ, Robot

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)


class ScriptError(RuntimeError):
    """The scripted operator could not perform a motion (unreachable target, no path)."""


@dataclass
class Script:
    """Per-frame true states of a recorded demo."""

    fps: float
    robot_id: str
    base: FloatArray  # (N, 3) world x, y, yaw
    joints: FloatArray  # (N, J)
    grippers: dict[str, FloatArray]  # arm -> (N,) closure 0 open .. 1 closed
    object_poses: dict[str, FloatArray]  # name -> (N, 4, 4) T_world_obj
    segments: list[Segment]
    releases: list[tuple[str, int]] = field(default_factory=list)  # (object, frame) dropped under gravity
    look_targets: FloatArray | None = None  # (N, 3) where the operator looked

    @property
    def n_frames(self) -> int:
        return len(self.base)


class ScriptBuilder:
    def __init__(
        self,
        robot: Robot,
        fps: float,
        base: tuple[float, float, float],
        joints: FloatArray,
        objects: dict[str, FloatArray],
        rng: np.random.Generator,
        tremor_m: float = 0.0015,
        head_lag_s: float = 0.25,
    ):
        self.robot = robot
        self.data = robot.new_data()
        self.fps = fps
        self.rng = rng
        self.tremor_m = tremor_m
        if fps <= 0:
            raise ScriptError(f"fps must be positive, got {fps}")
        self.head_alpha = 1.0 - math.exp(-1.0 / (head_lag_s * fps))
        self.base = np.asarray(base, dtype=float)
        self.joints = np.asarray(joints, dtype=float).copy()
        self.grip = {arm: 0.0 for arm in robot.spec.arms}
        self.objects = {k: np.asarray(v, dtype=float).copy() for k, v in objects.items()}
        self.attached: dict[str, tuple[str, FloatArray]] = {}  # object -> (arm, T_ee_obj)
        self.object_radii: dict[str, float] = {}  # horizontal bounding radius per object (m)
        # (base, joints) -> True when the robot would hit the scene; key poses that do are rejected
        self.scene_collides: Callable[[FloatArray, FloatArray], bool] | None = None
        self.look: FloatArray = np.zeros(3)
        self._frames_base: list[FloatArray] = []
        self._frames_joints: list[FloatArray] = []
        self._frames_grip: list[dict[str, float]] = []
        self._frames_obj: list[dict[str, FloatArray]] = []
        self._frames_look: list[FloatArray] = []
        self.segments: list[Segment] = []
        self.releases: list[tuple[str, int]] = []
        self._segment_start = 0

    # ---- state helpers -----------------------------------------------------
    @property
    def frame(self) -> int:
        return len(self._frames_base)

    def q(self, base: FloatArray | None = None, joints: FloatArray | None = None) -> FloatArray:
        return self.robot.q(self.base if base is None else base, self.joints if joints is None else joints)

    def ee(self, arm: str, joints: FloatArray | None = None, base: FloatArray | None = None) -> FloatArray:
        return ee_pose(self.robot, self.data, self.q(base, joints), arm)

    def swept_radius(self) -> float:
        """Largest horizontal distance (m) from the base centre of any robot link with collision
        geometry, or of a held object's bounding circle."""
        forward_kinematics(self.robot, self.data, self.q())
        frames = sorted({g.parentFrame for g in self.robot.collision_model.geometryObjects})
        xy = np.array([self.data.oMf[i].translation[:2] for i in frames])
        r = float(np.max(np.linalg.norm(xy - self.base[:2], axis=1)))
        for obj in self.attached:
            reach = float(np.linalg.norm(self.objects[obj][:2, 3] - self.base[:2]))
            r = max(r, reach + self.object_radii.get(obj, 0.15))
        return r

    def look_at_point(self, p_world: FloatArray | tuple[float, float, float]) -> None:
        self.look = np.asarray(p_world, dtype=float)

    def _emit(self) -> None:
        q = self._head_target_q()
        # first-order lag on the head joints: the operator's view follows the target
        head_idx = self.robot.joint_indices(self.robot.spec.head)
        target_head = q[BASE_NQ:][head_idx]
        if self._frames_joints:
            step = self.head_alpha * (target_head - self.joints[head_idx])
            v_max = 0.8 * self.robot.velocity_limits[head_idx] / self.fps
            self.joints[head_idx] += np.clip(step, -v_max, v_max)
        else:
            self.joints[head_idx] = target_head
        qf = self.q()
        for obj, (arm, T_ee_obj) in self.attached.items():
            self.objects[obj] = ee_pose(self.robot, self.data, qf, arm) @ T_ee_obj
        self._frames_base.append(self.base.copy())
        self._frames_joints.append(self.joints.copy())
        self._frames_grip.append(dict(self.grip))
        self._frames_obj.append({k: v.copy() for k, v in self.objects.items()})
        self._frames_look.append(self.look.copy())

    def _head_target_q(self) -> FloatArray:
        return look_at(self.robot, self.data, self.q(), self.robot.spec.head_camera, self.look)

    # ---- segments --------------------------------------------------------------
    def end_segment(
        self,
        kind: Literal["navigation", "contact"],
        arms: list[str] | None = None,
        obj: str | None = None,
        label: str = "",
    ) -> None:
        self.segments.append(
            Segment(
                kind=kind, start=self._segment_start, end=self.frame, arms=arms or [], object=obj, label=label
            )
        )
        self._segment_start = self.frame

    # ---- primitives ------------------------------------------------------------
    def hold(self, seconds: float) -> None:
        for _ in range(max(1, int(round(seconds * self.fps)))):
            self._emit()

    def drive(self, waypoints: list[tuple[float, float]], end_yaw: float | None) -> None:
        b = self.robot.spec.base
        traj = turn_drive_turn(
            [(float(self.base[0]), float(self.base[1])), *waypoints[1:]],
            float(self.base[2]),
            end_yaw,
            self.fps,
            b.max_linear_velocity * 0.8,
            b.max_angular_velocity * 0.6,
            b.max_linear_acceleration * 0.6,
            b.max_angular_acceleration * 0.6,
        )
        for pose in traj:
            self.base = pose.copy()
            self._emit()

    def move_joints(self, target: FloatArray, seconds: float, arms: list[str] | None = None) -> None:
        """Min-jerk joint-space move of the given arms and the torso (all joints but the head if
        ``arms`` is None); lengthened when ``seconds`` would exceed a joint's velocity limit."""
        if arms is None:
            idx = [i for i, n in enumerate(self.robot.joint_names) if n not in self.robot.spec.head]
        else:
            idx = [i for a in arms for i in self.robot.arm_joint_indices(a)] + self.robot.joint_indices(
                self.robot.spec.torso
            )
        start = self.joints.copy()
        delta = target[idx] - start[idx]
        needed = float(np.max(MIN_JERK_PEAK * np.abs(delta) / self.robot.velocity_limits[idx]))
        n = max(1, int(math.ceil(max(seconds, needed) * self.fps)))
        for k in range(1, n + 1):
            s = float(min_jerk(np.array([k / n]))[0])
            self.joints[idx] = start[idx] + s * delta
            self._emit()

    def move_cartesian(
        self,
        targets: dict[str, FloatArray],
        seconds: float,
        tremor: bool = True,
        use_torso: bool = True,
        elbows_up: bool = False,
    ) -> None:
        """Straight-line (slerp) end-effector motion of one or more arms, per-frame IK warm-started.

        The duration is stretched until no joint exceeds its velocity limit. ``elbows_up`` raises
        the arms' elbow links in the null space of the targets, as an operator keeps elbows off a
        table while putting something down on it.
        """
        elbows = tuple(e for a in targets if (e := self.robot.spec.arms[a].elbow_link)) if elbows_up else ()
        together = self._held_together(targets)
        cfg = IKConfig(
            use_torso=use_torso and not elbows,  # the torso would absorb the lift at its slow speed limit
            max_iters=40,
            stall_iters=10,
            lift_frames=elbows,
            lift_gain=0.06 * 30.0 / self.fps,  # the same lift per second at any frame rate
            lift_max_step=0.8 / self.fps,  # rad per frame: well inside every joint's velocity limit
            min_iters=1 if elbows else 0,
            # hands on one rigid object keep their relative pose: each hand's IK residual is the slack
            pos_tol_m=2e-4 if together else IKConfig.pos_tol_m,
            rot_tol_rad=2e-3 if together else IKConfig.rot_tol_rad,
        )
        n = max(1, int(round(seconds * self.fps)))
        for _ in range(4):
            joints = self._cartesian_joints(targets, n, tremor, cfg)
            steps = np.abs(np.diff(np.vstack([self.joints, joints]), axis=0)) * self.fps
            ratio = float(np.max(steps / self.robot.velocity_limits))
            if ratio <= 1.0:
                break
            n = int(math.ceil(n * ratio * 1.1))
        else:
            raise ScriptError(f"Cartesian move needs joint speeds {ratio:.2f}x the limits")
        body = [i for i, name in enumerate(self.robot.joint_names) if name not in self.robot.spec.head]
        for q in joints:
            self.joints[body] = q[body]  # the head keeps tracking its look target in _emit
            self._emit()

    def _cartesian_joints(
        self, targets: dict[str, FloatArray], n: int, tremor: bool, cfg: IKConfig
    ) -> FloatArray:
        starts = {arm: self.ee(arm) for arm in targets}
        s = min_jerk(np.arange(1, n + 1) / n)
        paths = {arm: interpolate_poses(starts[arm], T, s) for arm, T in targets.items()}
        noise = {
            arm: smooth_noise(self.rng, n, 3, self.tremor_m if tremor else 0.0, cutoff_frames=6.0)
            * np.sin(np.pi * np.arange(1, n + 1) / n)[:, None]
            for arm in targets
        }
        if self._held_together(targets):  # the hands tremble together: the object between them is rigid
            first = next(iter(targets))
            noise = {arm: noise[first] for arm in targets}
        out = np.empty((n, self.robot.n_joints))
        current = self.joints.copy()
        for k in range(n):
            tg = {}
            for arm in targets:
                T = paths[arm][k].copy()
                T[:3, 3] += noise[arm][k]
                tg[arm] = T
            res = solve_ik(self.robot, self.data, tg, self.q(joints=current), cfg)
            if res.worst_pos_err_m > 0.01:
                raise ScriptError(
                    f"Cartesian move lost track: error {res.worst_pos_err_m:.3f} m at step {k}/{n}"
                )
            current = res.q[BASE_NQ:].copy()
            out[k] = current
        return out

    def _held_together(self, targets: dict[str, FloatArray]) -> bool:
        """Whether the arms in ``targets`` (two or more) all hold one attached object: grippers closed and
        the object attached to one of them."""
        arms = set(targets)
        return (
            len(arms) >= 2
            and all(self.grip[a] >= 0.5 for a in arms)
            and any(arm in arms for arm, _ in self.attached.values())
        )

    def set_gripper(self, arm: str, closure: float, seconds: float) -> None:
        n = max(1, int(round(seconds * self.fps)))
        start = self.grip[arm]
        for k in range(1, n + 1):
            self.grip[arm] = start + float(min_jerk(np.array([k / n]))[0]) * (closure - start)
            self._emit()

    def attach(self, obj: str, arm: str) -> None:
        T_world_ee = self.ee(arm)
        self.attached[obj] = (arm, np.linalg.inv(T_world_ee) @ self.objects[obj])

    def detach(self, obj: str, drop: bool) -> None:
        self.attached.pop(obj)
        if drop:
            self.releases.append((obj, self.frame))

    # ---- IK for key poses ----------------------------------------------------
    def solve_key_pose(
        self,
        targets: dict[str, FloatArray],
        base: FloatArray | None = None,
        tries: int = 12,
        near: FloatArray | None = None,
    ) -> IKResult:
        """Multi-seed whole-body IK (torso free); among the solutions clear of the scene (when
        ``scene_collides`` is set) keep the one farthest from joint limits and closest to ``near``
        (a joint vector; the current joints by default, weighted more when given)."""
        seeds = [self.q(base), self.q(base, self.robot.carried_joints(self.joints))]
        if near is not None:
            seeds.insert(0, self.q(base, near))
        ref, weight = (self.joints, 0.05) if near is None else (near, 1.0)
        best: tuple[float, IKResult] | None = None
        idx = [i for a in targets for i in self.robot.arm_joint_indices(a)]
        lo, hi = self.robot.lower_limits[idx], self.robot.upper_limits[idx]
        for k in range(tries):
            if k == 0:
                tried = seeds
            else:  # later tries start from random arm postures: distinct solutions of the redundant arms
                q_rand = seeds[-1].copy()
                q_rand[BASE_NQ + np.asarray(idx)] = self.robot.random_joints(self.rng)[idx]
                tried = [q_rand]
            res = solve_ik_multiseed(self.robot, self.data, targets, tried, IKConfig(), self.rng)
            if not res.success:
                continue
            if self.scene_collides is not None and self.scene_collides(*self.robot.split(res.q)):
                lifted = self._lift_elbows(targets, res)
                if lifted is None:
                    continue
                res = lifted
            j = res.q[BASE_NQ:][idx]
            score = float(np.min(np.minimum(j - lo, hi - j))) - weight * float(np.linalg.norm(j - ref[idx]))
            if best is None or score > best[0]:
                best = (score, res)
        if best is None:
            raise ScriptError(f"no IK solution for {sorted(targets)} targets")
        return best[1]

    def _lift_elbows(self, targets: dict[str, FloatArray], res: IKResult, steps: int = 40) -> IKResult | None:
        """Raise the elbows of a solution that hits the scene, hands fixed; None if still colliding."""
        elbows = tuple(e for a in targets if (e := self.robot.spec.arms[a].elbow_link))
        if not elbows or self.scene_collides is None:
            return None
        cfg = IKConfig(use_torso=False, lift_frames=elbows, lift_gain=0.1, lift_max_step=0.05, min_iters=1)
        q = res.q
        for _ in range(steps):
            step = solve_ik(self.robot, self.data, targets, q, cfg)
            if not step.success:
                return None
            q = step.q
            if not self.scene_collides(*self.robot.split(q)):
                return step
        return None

    def build(self, robot_id: str) -> Script:
        n = self.frame
        return Script(
            fps=self.fps,
            robot_id=robot_id,
            base=np.asarray(self._frames_base),
            joints=np.asarray(self._frames_joints),
            grippers={a: np.array([g[a] for g in self._frames_grip]) for a in self.robot.spec.arms},
            object_poses={o: np.stack([f[o] for f in self._frames_obj]) for o in self.objects} if n else {},
            segments=list(self.segments),
            releases=list(self.releases),
            look_targets=np.asarray(self._frames_look),
        )
