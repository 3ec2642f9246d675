"""Whole-body trajectory generation: relocated contact segments chained by navigation and arm approach.

Paper appendix "Whole-Body Motion Planning". Frames: the world frame of the target world (z up, metres);
planar base poses ``(x, y, yaw)``; poses 4x4 ``T_world_*``. For each contact segment ``k`` of the source
task, in order:

1. **Navigation.** Base candidates on SE(2) around the relocated target object (rings x rays about the
   source's object-relative base pose; for symmetric objects also ``symmetric_yaw_variants`` rotations of
   the relocation about the object's axis). A candidate is feasible when its footprint is free on the
   occupancy grid, dual-arm whole-body IK (torso + arms, base fixed, multi-seed: current then source
   posture then random) reaches the segment's first end-effector targets collision-free, and RRT-Connect
   over SE(2) finds a base path, retimed into turn-drive-turn motion. Feasible candidates are ranked by
   the visibility cost C_vis (eq. vis_cost; the head is modelled as panning toward the object within its
   joint range) and committed by the configured policy; a committed path whose whole-body sweep collides
   falls through to the next candidate. When line of sight is lost mid-route (ray-cast against the scene),
   a yaw-only spin re-faces the object and the remainder is retimed from the new heading.
2. **Arm approach.** Joint-space RRT-Connect (torso + acting arms) from the navigation posture to the IK
   solution, collision-checked against the scene, placed and carried objects and self, then
   time-parameterised within the velocity/acceleration limits.
3. **Replay.** ``T_W^E(i) = Delta T_W^E,src(i)`` per frame (eq. contact_transform with the object's
   recorded motion replayed rigidly, ``Delta = T_W^o,new(ref) T_W^o,src(ref)^-1``), tracked by per-frame
   IK seeded from the previous frame, every frame collision-checked (the segment's objects excepted), the
   gripper closures replayed from the source; objects carried out stay attached to the hand; a released
   object without a recorded motion (the can into the bin) falls straight down to what is under it.

The head camera looks at the current target object on every frame (within the head's joint limits).

Two hands holding one object (the bimanual box) form a closed chain: the lift is replayed into the demo's
carrying posture and the place from it, the robot drives with the arms held (no retreat, no arm drift),
and the place's approach is the held object's rigid bridge (:mod:`services.planning.closed_chain`); base
candidates stand square to the object (``PlannerConfig.two_hand_candidates``).

Corrective State Expansion (``PlannerConfig.cse``, :mod:`services.expansion`; draws from its own stream of
the trajectory seed, so with every expansion off or at probability 0 the plan is the plain one): a
feasible candidate is expanded before it is committed -- the navigation start cone with the co-rotation
of the target, endpoint and replay targets, then Object State Expansion of the target about its centroid
with the base parked -- and re-validated (IK, replay at the moved pose, collisions, the frames emitted
before); the commit adds the arm drift to the navigation joints and ends the arm approach with the
cone-cycloid. Each falls back to the plain plan when it fails; ``feasibility["cse"]`` records what was
applied and why samples were rejected, ``feasibility["expansion_type"]`` labels the trajectory.
Failures are returned as :class:`~services.planning.trajectory.PlanFailure` with the cause of the last
candidate that got furthest.

Where each step lives: :mod:`.contact_search` (candidates, gates, commit order, per contact),
:mod:`.commit` (navigation drive and arm approach of the chosen candidate), :mod:`.navigation` (base paths,
re-spin, per-frame drive joints), :mod:`.replay` (start IK, replay tracking, closed-chain bridge),
:mod:`.recovery` (brake, retreat, back-off), :mod:`.cse_step` (the expansions' hooks), :mod:`.context`
(what they share: robot, world, config, cached queries), :mod:`.rollout` (frames and state). This module
runs the contacts in order and assembles the trajectory.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from services.expansion.config import CSERun
from services.geometry.transforms import invert
from services.planning.config import PlannerConfig
from services.planning.contact_search import ContactSearch
from services.planning.context import GAZE_SMOOTHING_S, PlannerContext
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import SourceTask
from services.planning.trajectory import PlanFailure, Trajectory
from services.planning.world import (
    SWEEP_MARGIN_M,
    PlanningWorld,
    base_radius,
    build_planning_world,
    planning_grid,
    sweep_clear_slack,
    swept_radius,
)
from services.robots.kinematics import camera_pose
from services.robots.model import FloatArray, Robot

__all__ = [
    "GAZE_SMOOTHING_S",
    "SWEEP_MARGIN_M",
    "PlannerConfig",
    "PlanningWorld",
    "TrajectoryPlanner",
    "base_radius",
    "build_planning_world",
    "planning_grid",
    "sweep_clear_slack",
    "swept_radius",
]

HEAD_LIMIT_MARGIN_RAD = 0.05  # the smoothed head keeps off its joint limits by this (_smooth_head)


class TrajectoryPlanner:
    """Plans trajectories of one robot in one world for one source task (holds per-worker scratch)."""

    def __init__(
        self, robot: Robot, world: PlanningWorld, source: SourceTask, cfg: PlannerConfig = PlannerConfig()
    ):
        self.ctx = PlannerContext(robot, world, source, cfg)
        self.robot, self.world, self.source, self.cfg = robot, world, source, self.ctx.cfg

    def plan(
        self, placement: dict[int, FloatArray], start_base: FloatArray, seed: int
    ) -> Trajectory | PlanFailure:
        """One trajectory: ``placement[k]`` is the new ``T_world_obj`` of contact ``k``'s target object at
        its reference frame; the robot starts at ``start_base`` in the navigation posture."""
        ctx = self.ctx
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        # CSE draws from its own stream of the seed: the planner's rng sees the same draws with CSE off
        ctx.cse = CSERun(self.cfg.cse, seed) if self.cfg.cse is not None else None
        src = self.source
        missing = [a for c in src.contacts for a in c.arms if a not in self.robot.spec.arms]
        if missing:
            return PlanFailure(
                "ik", f"robot {self.robot.id} has no arm(s) {sorted(set(missing))} the task uses"
            )
        deltas = {k: placement[k] @ invert(c.T_world_obj_ref) for k, c in enumerate(src.contacts)}
        state = PlanState(
            base=np.asarray(start_base, dtype=float),
            joints=self.robot.navigation_joints(),
            grippers={a: 0.0 for a in self.robot.spec.arms},
            objects=self._initial_objects(deltas),
            carried={},
        )
        roll = Rollout(
            grippers={a: [] for a in self.robot.spec.arms},
            objects={n: [] for n in src.objects},
            contact={n: [] for n in src.objects},
        )
        feas: dict[str, Any] = {"contacts": []}
        for k, contact in enumerate(src.contacts):
            try:
                record = ContactSearch(ctx, k, contact, deltas[k], state, roll, rng, timings).run()
            except PlanError as f:
                timings["total"] = time.perf_counter() - t0
                return PlanFailure(f.cause, f.detail, contact=k, timings_s=_rounded(timings))  # type: ignore[arg-type]
            feas["contacts"].append(record)
        timings["total"] = time.perf_counter() - t0
        feas["timings_s"] = _rounded(timings)
        if ctx.cse is not None:
            feas["cse"] = ctx.cse.record()
        feas["expansion_type"] = ctx.cse.expansion_type() if ctx.cse is not None else "none"
        joints = self._smooth_head(np.asarray(roll.joints))
        traj = Trajectory(
            robot_id=self.robot.id,
            world=self.world.world_id,
            fps=src.fps,
            seed=seed,
            joint_names=list(self.robot.joint_names),
            base=np.asarray(roll.base),
            joints=joints,
            grippers={a: np.asarray(g) for a, g in roll.grippers.items()},
            objects={n: np.asarray(T) for n, T in roll.objects.items()},
            object_contact={n: np.asarray(c, dtype=bool) for n, c in roll.contact.items()},
            cameras=self._cameras(np.asarray(roll.base), joints),
            segments=roll.segments,
            feasibility=feas,
            placement={str(k): np.round(T, 6).tolist() for k, T in placement.items()},
        )
        return traj

    def _initial_objects(self, deltas: dict[int, FloatArray]) -> dict[str, FloatArray]:
        out: dict[str, FloatArray] = {}
        for k, c in enumerate(self.source.contacts):
            if c.object not in out and not c.carried_in.get(c.object):
                out[c.object] = deltas[k] @ c.T_world_obj[0]
        for n in self.source.objects:
            out.setdefault(n, np.eye(4))
        return out

    def _smooth_head(self, joints: FloatArray) -> FloatArray:
        """The head joints (looking at each frame's target, which jumps between segments) tracked within
        their velocity and acceleration limits: at every step the fastest speed from which the head can
        still stop at the target, changed by at most the acceleration limit."""
        idx = self.robot.joint_indices(self.robot.spec.head)
        if not idx or len(joints) < 2:
            return joints
        dt = 1.0 / self.source.fps
        v_max = 0.9 * self.robot.velocity_limits[idx]
        a_max = 0.9 * self.ctx.a_max[idx]
        out = joints.copy()
        v = np.zeros(len(idx))
        lo, hi = self.robot.lower_limits[idx], self.robot.upper_limits[idx]
        for i in range(1, len(joints)):
            # targets kept off the limits, so braking toward them never runs into a limit at speed
            err = (
                np.clip(joints[i, idx], lo + HEAD_LIMIT_MARGIN_RAD, hi - HEAD_LIMIT_MARGIN_RAD)
                - out[i - 1, idx]
            )
            reach = np.minimum(np.sqrt(2.0 * a_max * np.abs(err)), np.abs(err) / dt)  # no overshoot
            v_stop = np.sign(err) * np.minimum(v_max, reach)
            v = np.clip(v_stop, v - a_max * dt, v + a_max * dt)
            # braking envelope: never faster toward a joint limit than the head can still stop before it
            room_hi = np.maximum(hi - out[i - 1, idx], 0.0)
            room_lo = np.maximum(out[i - 1, idx] - lo, 0.0)
            v = np.clip(v, -np.sqrt(2.0 * 0.8 * a_max * room_lo), np.sqrt(2.0 * 0.8 * a_max * room_hi))
            out[i, idx] = np.clip(out[i - 1, idx] + v * dt, lo, hi)
            v = (out[i, idx] - out[i - 1, idx]) / dt  # what was actually moved (zero against a limit)
        return out

    def _cameras(self, base: FloatArray, joints: FloatArray) -> dict[str, FloatArray]:
        out = {name: np.empty((len(base), 4, 4)) for name in self.robot.spec.cameras}
        for i, (b, j) in enumerate(zip(base, joints, strict=True)):
            q = self.robot.q(b, j)
            for n, name in enumerate(out):
                out[name][i] = camera_pose(self.robot, self.ctx.data, q if n == 0 else None, name)
        return out


def _rounded(d: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 4) for k, v in d.items()}
