"""A task run closed loop in the simulated house: a policy's actions in, observations out, success judged.

Method: the robot is kinematic, as in the recorder (:mod:`services.demo.sim.script`): each step the joints
move toward the action's joint targets within their velocity limits, the base integrates the action's
base-frame twist within the base's limits, the grippers take the action's closures. Grasps follow the
recorder's attachment model, with the physical test a scripted operator never needed: when an arm's
gripper closes (its closure crosses ``GRIP_CLOSED``) and a task object's frame lies within
``grasp_tolerance_m`` of that arm's grasp frame, the object is attached rigidly (``T_ee_obj`` fixed at that
instant); when the gripper opens it is released and falls under pybullet physics (the house's primitive
collision shapes, ``PHYSICS_HZ``), as the recorder's ``simulate_releases`` drops the demo's can. A second
pybullet client holds the robot's collision model: a robot link deeper than ``collision_tolerance_m`` in a
static body (the floor excepted) ends the episode (``collision``), and so does a link deeper than
``knock_tolerance_m`` in a task object nobody holds (``knocked``: a kinematic arm cannot push a can, so a
sweep through it counts as knocking it over).

Drift (:class:`DriftConfig`) is what a real base and arm add to commanded motion: a per-episode scale error
on the base's executed speeds, white noise on them (wheel slip), and smooth (Ornstein-Uhlenbeck) noise on
the executed joint targets. The observed base pose is the odometry's (the commanded twist integrated), so
it drifts from the truth, and it is reported in the map frame ``T_map_world`` (the frame the training data's
base poses are in: a source world's is the demo's odometry frame); object poses are observed relative to the
true base (perception).

Frames: the layout's world frame (z up, metres); base poses planar ``(x, y, yaw)``. Task objects are
observed in the source task's canonical frames (the frames WANDA's trajectories carry them in):
``T_world_canon = T_world_sim @ inv(T_canon_sim)`` with ``T_canon_sim`` per object from the demo's ground
truth (:func:`services.demo.sim.fidelity.canonical_to_sim`). Observation and action vectors are laid out
as the datasets' (:mod:`services.packaging.episodes`): state = joints + base pose (odometry) + grippers,
environment state = task objects in the base frame, action = joint targets + base twist + gripper closures.

Failure modes: physics runs only for released objects (objects at rest are not simulated, so a placement
a hair above its support never settles); the robot does not push objects; a grasp is a proximity test,
not finger contact.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from services.demo.sim.kinematic_check import SceneCollisionChecker
from services.demo.sim.layout import WorldLayout, pose_matrix
from services.demo.sim.world import SpawnedWorld, spawn_world
from services.geometry.motion import wrap_angle
from services.geometry.transforms import base_matrix, base_of_matrix
from services.packaging.episodes import (
    BASE_POSE_NAMES,
    BASE_TWIST_NAMES,
    environment_names,
    environment_state,
)
from services.planning.source_task import SourceTask
from services.robots.ik import look_at
from services.robots.kinematics import ee_pose
from services.robots.model import Robot

FloatArray = NDArray[np.float64]

PHYSICS_HZ = 240
GRIP_CLOSED = 0.5  # a closure at or above this holds an object
SETTLE_SPEED_MPS = 0.01  # a released object moving slower than this ...
SETTLE_S = 0.5  # ... for this long has come to rest
PROGRESS_STAGES = ("reached", "grasped", "carried", "dropped_in")


class EvaluationError(ValueError):
    """The evaluation cannot run as asked; the message says what to change."""


@dataclass(frozen=True)
class DriftConfig:
    """Injected drift (module docstring); all zero = none."""

    base_speed_scale_sigma: float = 0.0  # per-episode relative error of the executed linear and angular speed
    base_noise_mps: float = 0.0  # per-step white noise on the executed (vx, vy), m/s
    base_noise_radps: float = 0.0  # per-step white noise on the executed wz, rad/s
    joint_noise_rad: float = 0.0  # stationary std of the OU noise on executed joint targets
    joint_noise_tau_s: float = 0.5  # its correlation time

    @property
    def active(self) -> bool:
        return any(
            v > 0
            for v in (
                self.base_speed_scale_sigma,
                self.base_noise_mps,
                self.base_noise_radps,
                self.joint_noise_rad,
            )
        )


# what "with injected drift" means in bench/policy.py: a base that under- or overshoots by ~8 %, slips a few
# cm/s, and an arm that tracks its targets within ~2 cm at the hand
DRIFT = DriftConfig(
    base_speed_scale_sigma=0.08, base_noise_mps=0.04, base_noise_radps=0.04, joint_noise_rad=0.02
)


@dataclass(frozen=True)
class EnvConfig:
    """The closed loop's rate, tolerances and time limit."""

    fps: float = 10.0
    max_duration_s: float = 90.0
    grasp_tolerance_m: float = 0.05
    collision_tolerance_m: float = 0.02
    knock_tolerance_m: float = 0.02
    reach_distance_m: float = 0.10  # "reached": the grasp frame came this close to the object
    hand_zone_m: float = 0.15  # contacts while a grasp frame is this close to the object are the grasp's
    carry_distance_m: float = 0.35  # "carried": the held object came this close (xy) to the container


@dataclass(frozen=True)
class DropGoal:
    """Pick ``obj`` with ``arms`` and drop it into ``container`` (the source task's shape of drop_trash)."""

    obj: str
    arms: tuple[str, ...]
    container: str

    @staticmethod
    def of(source: SourceTask) -> DropGoal:
        """The goal of a source task whose object is carried out of one contact and released in another's
        target; :class:`EvaluationError` for any other task shape (a two-handed place has no container)."""
        for c in source.contacts:
            for obj in c.carried_in:
                if obj in c.released and c.object != obj:  # released into another object, not put down
                    grasp = next((g for g in source.contacts if obj in g.carried_out), None)
                    if grasp is not None:
                        return DropGoal(obj, tuple(grasp.arms), c.object)
        raise EvaluationError(
            f"the closed-loop evaluation knows pick-and-drop tasks (drop_trash); task {source.instruction!r} "
            "releases no carried object into another contact's target"
        )


@dataclass
class Observation:
    """What the policy sees at one step (vectors in the datasets' layouts) and the time in seconds."""

    state: FloatArray
    environment_state: FloatArray
    t: float


@dataclass
class EpisodeStatus:
    """How far the episode got: the progress stages reached (in order), the end and why."""

    stages: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(PROGRESS_STAGES, False))
    done: bool = False
    success: bool = False
    failure: str | None = None  # collision, knocked, dropped_outside, timeout
    detail: str = ""

    @property
    def progress(self) -> float:
        """The share of :data:`PROGRESS_STAGES` reached."""
        return sum(self.stages.values()) / len(self.stages)


def _matrix_pose(T: FloatArray) -> tuple[list[float], list[float]]:
    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


class ClosedLoopEnv:
    """One simulated house with the task's objects and the robot; see the module docstring.

    ``T_canon_sim``: per task object the canonical-to-simulator offset; ``goal``: what success means.
    Use :meth:`reset` then :meth:`step` until ``status.done``; :meth:`close` (or a ``with`` block) when done.
    """

    def __init__(
        self,
        robot: Robot,
        layout: WorldLayout,
        T_canon_sim: dict[str, FloatArray],
        goal: DropGoal,
        cfg: EnvConfig | None = None,
        asset_dir: Path | None = None,
        T_map_world: FloatArray | None = None,
    ):
        self.robot = robot
        self.T_map_world = np.eye(4) if T_map_world is None else np.asarray(T_map_world, dtype=np.float64)
        self.layout = layout
        self.goal = goal
        self.cfg = cfg or EnvConfig()
        self.T_canon_sim = {k: np.asarray(v, dtype=np.float64) for k, v in T_canon_sim.items()}
        missing = {goal.obj, goal.container} - set(self.T_canon_sim)
        if missing:
            raise EvaluationError(f"no canonical-to-simulator offset for {sorted(missing)}")
        if goal.container != layout.bin.name:
            raise EvaluationError(
                f"the container {goal.container!r} is not the house's bin {layout.bin.name!r}"
            )
        self.data = robot.new_data()
        self.arms = sorted(robot.spec.arms)
        self.state_names = [*robot.joint_names, *BASE_POSE_NAMES, *(f"gripper_{a}" for a in self.arms)]
        self.action_names = [*robot.joint_names, *BASE_TWIST_NAMES, *(f"gripper_{a}" for a in self.arms)]
        self.objects = sorted(self.T_canon_sim)
        self.environment_names = environment_names(self.objects)
        self._tmp = tempfile.TemporaryDirectory(prefix="wanda-eval-") if asset_dir is None else None
        root = Path(asset_dir) if asset_dir is not None else Path(self._tmp.name)  # type: ignore[union-attr]
        self._open: list[str] = []  # what close() must release
        self.physics = p.connect(p.DIRECT)
        self._open.append("physics")
        try:
            p.setGravity(0, 0, -9.81, physicsClientId=self.physics)
            p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=self.physics)
            self.world: SpawnedWorld = spawn_world(self.physics, layout, root / "physics")
            self.check = SceneCollisionChecker(robot, layout, root / "check", margin_m=0.05)
            self._open.append("check")
        except BaseException:
            self.close()
            raise
        bin_ = layout.bin
        # the bin is a static body with world-posed parts: its simulator frame is the recorder's
        self._bin_rest = pose_matrix((bin_.center[0], bin_.center[1], bin_.rim_z / 2), bin_.yaw)
        self._statics = [b for n, b in self.check.world.static.items() if n != "floor"]
        self._body_names = self.check.world.names_by_id()
        c, body = self.check.client, self.check.body
        self._link_names = {-1: p.getBodyInfo(body, physicsClientId=c)[0].decode()}
        for j in range(p.getNumJoints(body, physicsClientId=c)):
            self._link_names[j] = p.getJointInfo(body, j, physicsClientId=c)[12].decode()
        self._substeps = max(1, int(round(PHYSICS_HZ / self.cfg.fps)))
        self._reset_called = False

    # ---- episode ---------------------------------------------------------------------------------------
    def reset(
        self,
        placement: dict[str, FloatArray],
        start_base: FloatArray,
        start_joints: FloatArray | None = None,
        seed: int = 0,
        drift: DriftConfig | None = None,
    ) -> Observation:
        """Start an episode: task objects at ``placement`` (name -> ``T_world_canon``; objects not named stay
        at their layout poses), the base at ``start_base``, the joints at ``start_joints`` (by default the
        navigation posture with the head camera on the object to pick, as generated trajectories start),
        grippers open. ``seed`` fixes the drift."""
        self.drift = drift or DriftConfig()
        self.rng = np.random.default_rng([7301, seed])
        self.speed_scale = 1.0 + self.drift.base_speed_scale_sigma * float(self.rng.standard_normal())
        self.joint_noise = np.zeros(self.robot.n_joints)
        self.base = np.asarray(start_base, dtype=np.float64).copy()
        self.odom = self.base.copy()
        self.joints = (
            self.robot.navigation_joints() if start_joints is None else np.asarray(start_joints, float).copy()
        )
        self.grip = dict.fromkeys(self.arms, 0.0)
        self.attached: dict[str, tuple[str, FloatArray]] = {}  # object -> (arm, T_ee_obj)
        self.free: dict[str, float] = {}  # released object -> seconds it has been at rest
        self.t = 0.0
        self.steps = 0
        self.status = EpisodeStatus()
        self.trace: list[dict[str, Any]] = []
        self.T_world_sim: dict[str, FloatArray] = {}
        self.world.reset_objects()  # the house's other objects too: physics ran while the last can fell
        for name in self.objects:
            if name in placement:
                T = np.asarray(placement[name], dtype=np.float64) @ self.T_canon_sim[name]
            elif name == self.layout.bin.name:
                T = self._bin_rest
            else:
                T = self.layout.objects[name].T_world_obj
            self._set_object(name, T)
        if start_joints is None:
            q = self.robot.q(self.base, self.joints)
            q = look_at(
                self.robot, self.data, q, self.robot.spec.head_camera, self.T_world_sim[self.goal.obj][:3, 3]
            )
            self.joints = self.robot.split(q)[1]
        self._record()
        self._reset_called = True
        return self.observe()

    def observe(self) -> Observation:
        odom = base_of_matrix(self.T_map_world @ base_matrix(self.odom))
        base = np.array([*odom[:2], float(wrap_angle(odom[2]))])
        state = np.concatenate([self.joints, base, [self.grip[a] for a in self.arms]])
        canon = {n: (self.T_world_sim[n] @ np.linalg.inv(self.T_canon_sim[n]))[None] for n in self.objects}
        env = environment_state(self.base[None], canon)[0]
        return Observation(state, env, self.t)

    def step(self, action: FloatArray) -> Observation:
        """Apply one action (the datasets' action layout) for ``1 / fps`` s; see the module docstring."""
        if not self._reset_called:
            raise EvaluationError("call reset() before step()")
        if self.status.done:
            raise EvaluationError("the episode is over; call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (len(self.action_names),) or not np.all(np.isfinite(a)):
            raise EvaluationError(
                f"an action is {len(self.action_names)} finite numbers, got shape {a.shape}"
            )
        dt = 1.0 / self.cfg.fps
        nj = self.robot.n_joints
        self._move_joints(a[:nj], dt)
        self._move_base(a[nj : nj + 3], dt)
        before = dict(self.grip)
        for i, arm in enumerate(self.arms):
            self.grip[arm] = float(np.clip(a[nj + 3 + i], 0.0, 1.0))
        self._grasp_and_release(before)
        self._carry_attached()
        self._physics(dt)
        self.t += dt
        self.steps += 1
        self._judge()
        self._record()
        return self.observe()

    # ---- motion ----------------------------------------------------------------------------------------
    def _move_joints(self, target: FloatArray, dt: float) -> None:
        d = self.drift
        if d.joint_noise_rad > 0:
            alpha = math.exp(-dt / d.joint_noise_tau_s)
            self.joint_noise = alpha * self.joint_noise + math.sqrt(1 - alpha**2) * d.joint_noise_rad * (
                self.rng.standard_normal(self.robot.n_joints)
            )
            head = self.robot.joint_indices(self.robot.spec.head)
            self.joint_noise[head] = 0.0  # the head only points the camera
        goal = self.robot.clip_to_limits(target + self.joint_noise)
        step = np.clip(goal - self.joints, -self.robot.velocity_limits * dt, self.robot.velocity_limits * dt)
        self.joints = self.robot.clip_to_limits(self.joints + step)

    def _move_base(self, twist: FloatArray, dt: float) -> None:
        b = self.robot.spec.base
        v = np.asarray(twist, dtype=np.float64).copy()
        lin = float(np.hypot(v[0], v[1]))
        if lin > b.max_linear_velocity:
            v[:2] *= b.max_linear_velocity / lin
        v[2] = float(np.clip(v[2], -b.max_angular_velocity, b.max_angular_velocity))
        if b.drive == "differential":
            v[1] = 0.0  # a differential base cannot slide sideways
        self.odom = _integrate(self.odom, v, dt)  # what the wheel odometry reports: the command
        d = self.drift
        executed = v * self.speed_scale
        if d.base_noise_mps > 0 or d.base_noise_radps > 0:
            executed[0] += d.base_noise_mps * float(self.rng.standard_normal())
            executed[1] += d.base_noise_mps * float(self.rng.standard_normal()) * (b.drive != "differential")
            executed[2] += d.base_noise_radps * float(self.rng.standard_normal())
        self.base = _integrate(self.base, executed, dt)

    # ---- objects ---------------------------------------------------------------------------------------
    def _ee(self, arm: str) -> FloatArray:
        return ee_pose(self.robot, self.data, self.robot.q(self.base, self.joints), arm)

    def _grasp_and_release(self, before: dict[str, float]) -> None:
        for obj, (arm, _) in list(self.attached.items()):
            if self.grip[arm] < GRIP_CLOSED:
                del self.attached[obj]
                self.free[obj] = 0.0
        for arm in self.arms:
            if not (before[arm] < GRIP_CLOSED <= self.grip[arm]):
                continue
            T_ee = self._ee(arm)
            for obj in self.objects:
                if obj == self.goal.container or obj in self.attached:
                    continue
                # the simulator's frame: the object's geometric centre, where the recorder's grasps aim
                if np.linalg.norm(self.T_world_sim[obj][:3, 3] - T_ee[:3, 3]) <= self.cfg.grasp_tolerance_m:
                    self.attached[obj] = (arm, np.linalg.inv(T_ee) @ self.T_world_sim[obj])
                    self.free.pop(obj, None)
                    break

    def _carry_attached(self) -> None:
        for obj, (arm, T_ee_obj) in self.attached.items():
            self._set_object(obj, self._ee(arm) @ T_ee_obj)

    def _physics(self, dt: float) -> None:
        if not self.free:
            return
        for _ in range(self._substeps):
            p.stepSimulation(physicsClientId=self.physics)
        for obj in list(self.free):
            body = self.world.objects[obj]
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.physics)
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(quat).as_matrix()
            T[:3, 3] = pos
            self.T_world_sim[obj] = T
            self._pose_check_body(obj, T)
            speed = float(np.linalg.norm(p.getBaseVelocity(body, physicsClientId=self.physics)[0]))
            self.free[obj] = self.free[obj] + dt if speed < SETTLE_SPEED_MPS else 0.0

    def _set_object(self, name: str, T_world_sim: FloatArray) -> None:
        """Pose a task object in both clients (the bin, a static body, moves by its offset from rest)."""
        self.T_world_sim[name] = T_world_sim
        if name in self.world.objects:
            self.world.set_object_pose(name, T_world_sim)
        else:
            body = self.world.static[name]
            pos, quat = _matrix_pose(T_world_sim @ np.linalg.inv(self._bin_rest))
            p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.physics)
        self._pose_check_body(name, T_world_sim)

    def _pose_check_body(self, name: str, T_world_sim: FloatArray) -> None:
        w = self.check.world
        if name in w.objects:
            pos, quat = _matrix_pose(T_world_sim)
            body = w.objects[name]
        else:
            pos, quat = _matrix_pose(T_world_sim @ np.linalg.inv(self._bin_rest))
            body = w.static[name]
        p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.check.client)

    # ---- judging ---------------------------------------------------------------------------------------
    def _penetration(self, bodies: list[int]) -> tuple[float, str]:
        """The deepest robot link inside ``bodies`` (m, 0 when none) and "link in body"."""
        depth, where = 0.0, ""
        for sid in bodies:
            for cp in p.getClosestPoints(
                self.check.body, sid, distance=0.0, physicsClientId=self.check.client
            ):
                if -float(cp[8]) > depth:
                    depth, where = -float(cp[8]), f"{self._link_names[cp[3]]} in {self._body_names[sid]}"
        return depth, where

    def _judge(self) -> None:
        st, cfg, goal = self.status, self.cfg, self.goal
        values = dict(zip(self.robot.joint_names, self.joints, strict=True))
        for arm in self.arms:
            values.update(self.robot.gripper_joint_values(arm, self.grip[arm]))
        self.check.set_state(self.base, values)
        depth, where = self._penetration(self._statics)
        if depth > cfg.collision_tolerance_m:
            return self._end(False, "collision", f"{where}: {100 * depth:.1f} cm inside the scene")
        p_obj = self.T_world_sim[goal.obj][:3, 3]  # the simulator's frame: the object's geometric centre
        near = min(float(np.linalg.norm(self._ee(a)[:3, 3] - p_obj)) for a in goal.arms)
        st.stages["reached"] = st.stages["reached"] or near <= cfg.reach_distance_m
        # a hand about to grasp touches the object by design: only a link meeting it away from the hands'
        # grasp zone knocks it
        if goal.obj not in self.attached and goal.obj not in self.free and near > cfg.hand_zone_m:
            knock, where = self._penetration([self.check.world.objects[goal.obj]])
            if knock > cfg.knock_tolerance_m:
                return self._end(False, "knocked", f"{where}: {100 * knock:.1f} cm inside, no hand near it")
        if goal.obj in self.attached:
            st.stages["reached"] = st.stages["grasped"] = True
            to_bin = np.linalg.norm(
                self.T_world_sim[goal.obj][:2, 3] - self.T_world_sim[goal.container][:2, 3]
            )
            if to_bin <= cfg.carry_distance_m:
                st.stages["carried"] = True
        if goal.obj in self.free and self.free[goal.obj] >= SETTLE_S:
            if self.inside_container(goal.obj):
                if all(self.grip[a] < GRIP_CLOSED for a in goal.arms):
                    st.stages["dropped_in"] = True
                    return self._end(True, None, "the object rests inside the container, the gripper open")
            else:
                return self._end(False, "dropped_outside", "the object came to rest outside the container")
        if self.t >= cfg.max_duration_s - 1e-9:
            return self._end(False, "timeout", f"no success within {cfg.max_duration_s:.0f} s")
        return None

    def inside_container(self, obj: str) -> bool:
        """Whether ``obj``'s simulator frame lies inside the container's opening, below its rim."""
        bin_ = self.layout.bin
        T_world_bin = self.T_world_sim[self.goal.container]
        local = np.linalg.inv(T_world_bin) @ np.append(self.T_world_sim[obj][:3, 3], 1.0)
        # the bin's frame sits at half its rim height: the rim is at +rim_z / 2 in it
        return bool(
            abs(local[0]) <= bin_.inner_size[0] / 2
            and abs(local[1]) <= bin_.inner_size[1] / 2
            and local[2] <= bin_.rim_z / 2
        )

    def _end(self, success: bool, failure: str | None, detail: str) -> None:
        self.status.done, self.status.success = True, success
        self.status.failure, self.status.detail = failure, detail

    def _record(self) -> None:
        self.trace.append(
            {
                "base": self.base.copy(),
                "joints": self.joints.copy(),
                "grip": dict(self.grip),
                "objects": {n: T.copy() for n, T in self.T_world_sim.items()},
            }
        )

    # ---- pictures --------------------------------------------------------------------------------------
    def render_trace(self, width: int = 320, height: int = 240, every: int = 1) -> list[NDArray[np.uint8]]:
        """Frames of the episode so far from a camera behind and above the robot (pybullet, the collision
        client: robot, house and objects), for failure videos."""
        from services.demo.sim.world import render

        frames = []
        for k in range(0, len(self.trace), every):
            tr = self.trace[k]
            values = dict(zip(self.robot.joint_names, tr["joints"], strict=True))
            for arm in self.arms:
                values.update(self.robot.gripper_joint_values(arm, tr["grip"][arm]))
            self.check.set_state(tr["base"], values)
            for n, T in tr["objects"].items():
                self._pose_check_body(n, T)
            x, y, yaw = tr["base"]
            eye = np.array([x - 2.2 * math.cos(yaw), y - 2.2 * math.sin(yaw), 2.4])
            target = np.array([x + 0.6 * math.cos(yaw), y + 0.6 * math.sin(yaw), 0.6])
            frames.append(render(self.check.client, eye, target, width, height, fov_deg=70, shadow=False).rgb)
        return frames

    def close(self) -> None:
        if "check" in self._open:
            self.check.close()
        if "physics" in self._open:
            p.disconnect(self.physics)
        self._open = []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> ClosedLoopEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _integrate(base: FloatArray, twist: FloatArray, dt: float) -> FloatArray:
    """One Euler step of a planar pose under a base-frame twist (the inverse of ``base_velocities``)."""
    x, y, yaw = base
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(
        [x + (c * twist[0] - s * twist[1]) * dt, y + (s * twist[0] + c * twist[1]) * dt, yaw + twist[2] * dt]
    )
