"""After a contact's replay: the arms brought to rest, the retreat to the navigation posture, and the back-off
from the furniture when the robot cannot turn where it stands.

Frames: world frame (z up); the base is parked through the brake and the retreat, and drives straight back
(rest to rest) in the back-off. Every emitted frame is collision-checked (penetration only, the hands
allowed on what they just let go of within ``APPROACH_WINDOW_M``); failures raise
:class:`~services.planning.rollout.PlanError`, ``budget_spent`` set where an arm search ran out of a
first pass's reduced budget (:class:`~services.planning.arm_path.ArmBudget`).
"""

from __future__ import annotations

import math

import numpy as np

from services.geometry.motion import trapezoid_duration, trapezoid_progress
from services.planning.arm_path import ArmBudget, plan_joint_path, time_parameterize
from services.planning.context import PlannerContext
from services.planning.occupancy import OccupancyGrid2D
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import APPROACH_WINDOW_M, SourceContact
from services.planning.trajectory import TrajectorySegment
from services.robots.kinematics import ee_pose
from services.robots.model import FloatArray

# backing away from furniture before turning (backoff): distances tried (m), the collision-check step along
# the way (m) and the headings checked for a free turn in place
BACKOFF_M = (0.15, 0.3, 0.45, 0.6)
BACKOFF_STEP_M = 0.025
BACKOFF_TURN_SAMPLES = 36
BRAKE_ACCEL_FRACTION = 0.5  # of the acceleration limits: the stop after a replay (brake)
RETREAT_RELEASED_MARGIN_M = 0.01  # the retreat's clearance from the object just let go of (retreat)


def retreat(
    ctx: PlannerContext, budget: ArmBudget, k: int, c: SourceContact, state: PlanState, roll: Rollout
) -> int:
    """After the replayed window, the acting arms go back to their navigation posture (the registry's
    compact tuck, else the carried posture: what the demo's arms did through free space) by joint-space
    RRT-Connect, carried objects attached, every state collision-checked for penetration, once the joints
    are at rest (:func:`brake`); to the carried posture where the navigation one collides here. Returns
    the path's waypoint count (0: already there). Hands holding one object together stay where the
    replay left them, the demo's carrying posture: the next navigation drives with it. Within
    ``APPROACH_WINDOW_M`` of where the replay left them the hands may touch the target they just let go
    of (the box put down between them), as at the approach's end."""
    robot = ctx.robot
    start = roll.n
    idx = robot.joint_indices([j for a in c.arms for j in robot.spec.arms[a].joints])
    # the tuck's rolls on the turns nearest where the arm is (the same posture, no needless turn)
    goal = robot.nearest_equivalent(robot.navigation_joints(state.joints), state.joints)
    q_end = ctx.q(state.base, state.joints)
    ee_end = {a: ee_pose(robot, ctx.data, q_end, a)[:3, 3] for a in c.arms}
    near_ignore = frozenset({c.object} - set(state.carried))

    def ignored(q: FloatArray) -> frozenset[str]:
        near = all(
            np.linalg.norm(ee_pose(robot, ctx.data, q, a)[:3, 3] - ee_end[a]) <= APPROACH_WINDOW_M
            for a in c.arms
        )
        return near_ignore if near else frozenset()

    if ctx.query(state, 0.0).in_collision(q_end, ignore=near_ignore):
        raise PlanError("arm_plan", f"contact {k}: the arm retreat starts in collision")
    brake(ctx, k, state, roll, near_ignore)

    def segment() -> TrajectorySegment:
        label = f"retreat: {c.label}"
        return TrajectorySegment(
            "retreat", start, roll.n, label, arms=list(c.arms), object=c.object, contact=k
        )

    if state.co_held or np.allclose(goal[idx], state.joints[idx], atol=1e-6):
        if roll.n > start:
            roll.segments.append(segment())
        return 0
    j0 = state.joints.copy()
    # only the acting arms move, the base parked: the pairs they do not move were checked just now
    arms = frozenset(j for a in c.arms for j in robot.spec.arms[a].joints)
    # past the zone where the hands may touch what they let go of, they keep RETREAT_RELEASED_MARGIN_M
    # from it (penetration only left a finger's convex hull, what the checker collides, 3 mm in the box)
    query = ctx.query(
        state, RETREAT_RELEASED_MARGIN_M if near_ignore else 0.0, moving=arms, scene_margin_m=0.0
    )

    def valid(x: FloatArray) -> bool:
        jj = j0.copy()
        jj[idx] = x
        q = ctx.q(state.base, jj)
        return not query.in_collision(q, ignore=ignored(q))

    carried = robot.nearest_equivalent(robot.carried_joints(j0), j0)
    if not valid(goal[idx]) and valid(carried[idx]):
        # parked close to furniture, the tucked arms (or what they hold) meet it: the carried posture
        # is the demo's own way through free space; the next navigation drives with it
        goal = carried
    res = plan_joint_path(
        j0[idx],
        goal[idx],
        robot.lower_limits[idx],
        robot.upper_limits[idx],
        valid,
        budget.cfg,
        via=[carried[idx]],  # up through the demo's free-space posture
    )
    if res.path is None:
        raise PlanError(
            "arm_plan",
            f"contact {k}: arm retreat to the navigation posture failed ({res.reason}, {res.checks} checks)",
            budget.spent(res),
        )
    samples = time_parameterize(res.path, ctx.v_max[idx], ctx.a_max[idx], ctx.source.fps)
    seq = np.repeat(j0[None], len(samples), axis=0)
    seq[:, idx] = samples
    touching = [set(ignored(ctx.q(state.base, jj))) for jj in seq[1:]]
    ctx.emit_many(roll, state, np.repeat(state.base[None], len(seq) - 1, axis=0), seq[1:], touching)
    state.joints = seq[-1].copy()
    roll.segments.append(segment())
    return len(res.path)


def brake(
    ctx: PlannerContext, k: int, state: PlanState, roll: Rollout, touching: frozenset[str] = frozenset()
) -> None:
    """Bring the joints to rest after the replayed window, which may end with them moving (the demo's
    hand already leaving the contact), before the retreat starts from rest: along their last velocity
    ``v``, decelerating uniformly at no more than half the planner's acceleration limits (frames
    ``q + v (t - t^2 / 2T)``), so the junctions stay within the limits at any frame rate (a stop within
    one frame is a jump of ``|v| fps`` in acceleration: 3x larger at 30 fps than at 10). Every frame
    collision-checked (penetration only, as the retreat; ``touching`` excepted: the hands stay on what
    they just let go of); none when the stop fits in one frame."""
    if roll.n < 2:
        return
    fps = float(ctx.source.fps)
    q1 = np.asarray(roll.joints[-1], dtype=float)
    v = (q1 - np.asarray(roll.joints[-2], dtype=float)) * fps
    a = BRAKE_ACCEL_FRACTION * ctx.a_max
    if np.all(np.abs(v) * fps <= a):
        return
    n = math.ceil(float(np.max(np.abs(v) / a)) * fps)
    T = n / fps
    t = np.arange(1, n + 1) / fps
    frames = q1[None] + (t - t * t / (2.0 * T))[:, None] * v[None]
    lo, hi = ctx.robot.lower_limits, ctx.robot.upper_limits
    query = ctx.query(state, 0.0)
    for q in frames:
        if np.any(q < lo) or np.any(q > hi) or query.in_collision(ctx.q(state.base, q), ignore=touching):
            raise PlanError("arm_plan", f"contact {k}: the arms cannot come to rest after the replay")
    ctx.emit_many(roll, state, np.repeat(state.base[None], n, axis=0), frames, [set(touching)] * n)
    state.joints = frames[-1].copy()


def backoff(
    ctx: PlannerContext, goal_grid: OccupancyGrid2D, c: SourceContact, state: PlanState, roll: Rollout
) -> float:
    """Back straight away from the furniture just worked at, when the robot (whole body, arms held,
    carried objects in hand) cannot turn in place where it stands but can after the shortest of
    :data:`BACKOFF_M`: turn-drive-turn navigation only drives forward, and parked at a table the arms
    sweep over it when it turns. The way back must be free on ``goal_grid`` (the contact's grid without
    its target). Emits the reverse drive (rest to rest, trapezoidal at the base limits) as a ``retreat``
    segment; returns the distance (0: it turns where it stands)."""
    sweep = ctx.sweep_query(state)
    joints = state.joints
    yaws = np.linspace(0.0, 2.0 * math.pi, BACKOFF_TURN_SAMPLES, endpoint=False)

    def turns(b: FloatArray) -> bool:
        return not any(sweep.in_collision(ctx.q((b[0], b[1], b[2] + a), joints)) for a in yaws)

    b0 = state.base.copy()
    if turns(b0):
        return 0.0
    back = -np.array([math.cos(b0[2]), math.sin(b0[2]), 0.0])
    done = 0.0
    for d in BACKOFF_M:
        steps = np.arange(done, d + 1e-9, BACKOFF_STEP_M)[1:]
        poses = b0[None] + steps[:, None] * back[None]
        if not goal_grid.free(poses[:, :2], ctx.radius).all() or any(
            sweep.in_collision(ctx.q(b, joints)) for b in poses
        ):
            return 0.0  # the way back is blocked: navigation plans from where it stands
        done = d
        if turns(b0 + d * back):
            cfg = ctx.cfg
            T = trapezoid_duration(d, cfg.base_v_max, cfg.base_a_max)
            t = np.arange(1, math.ceil(T * ctx.source.fps) + 1) / ctx.source.fps
            s = trapezoid_progress(t, d, cfg.base_v_max, cfg.base_a_max)
            base = b0[None] + (s * d)[:, None] * back[None]
            start = roll.n
            ctx.emit_many(roll, state, base, np.repeat(joints[None], len(base), axis=0))
            state.base = base[-1].copy()
            roll.segments.append(
                TrajectorySegment("retreat", start, roll.n, f"back off: {c.label}", object=c.object)
            )
            return d
    return 0.0
