"""Corrective State Expansion inside the planner: where each expansion of :mod:`services.expansion` enters a
contact's plan, and how its sample is re-validated.

Paper appendix "Novel Trajectory Generation", CSE. Before a feasible candidate is committed, the navigation
start cone (Robot State Expansion, with the co-rotation of the target) and Object State Expansion of the
target about its centroid (base parked) are drawn and applied (:func:`expand_candidate`); both move the
target, so both need it static since frame 0, and every moved candidate is re-validated (:func:`revalidate`:
start posture re-aimed, the replay re-run at the new pose, the moved object against the frames emitted
before). The commit adds the arm drift to the navigation joints (:func:`arm_drift`) and ends the arm
approach with the cone-cycloid (:func:`approach_cycloid`). Each draw comes from the plan's own CSE stream
(``PlannerContext.cse``); every rejection is recorded with its cause, and each expansion falls back to the
plain plan when it fails.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np

from services.expansion.config import APPROACH_CYCLOID, ARM_DRIFT, NAV_START_CONE, OBJECT_STATE
from services.expansion.geometry import group_pivot, rotate_about
from services.expansion.object_state import expand_object_state
from services.expansion.robot_state import (
    ArmDrift,
    CycloidApproach,
    HeadModel,
    arm_drift_offsets,
    cycloid_approach,
    expand_nav_start,
)
from services.geometry.transforms import base_matrix
from services.planning.candidate import Candidate
from services.planning.collision_world import CollisionQuery
from services.planning.context import PlannerContext
from services.planning.occupancy import OccupancyGrid2D
from services.planning.replay import replay_joints
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import SourceContact
from services.planning.visibility import visibility_cost
from services.robots.ik import IKConfig, look_at
from services.robots.kinematics import camera_pose
from services.robots.model import BASE_NQ, FloatArray

# base paths to a goal (x, y, yaw) from where a state stands, most conservative first (navigation.base_paths
# on the contact's grids)
Routes = Callable[[PlanState, FloatArray], Iterator[FloatArray]]


def expand_candidate(
    ctx: PlannerContext,
    goal_grid: OccupancyGrid2D,
    routes: Routes,
    k: int,
    c: SourceContact,
    cand: Candidate,
    state: PlanState,
    roll: Rollout,
    replay_query: CollisionQuery,
) -> Candidate | None:
    """Contact ``k``'s feasible candidate with the drawn navigation start cone and Object State
    Expansion applied and re-validated, or None when neither was drawn or accepted. The target moves
    (co-rotated, perturbed), so both need it static since frame 0."""
    cse = ctx.cse
    assert cse is not None
    want_nav = cse.cfg.nav_start_cone is not None and cse.draw(NAV_START_CONE)
    want_obj = cse.cfg.object_state is not None and cse.draw(OBJECT_STATE)
    if not (want_nav or want_obj):
        return None
    if not static_target(ctx, k, c, state):
        for kind, want in ((NAV_START_CONE, want_nav), (OBJECT_STATE, want_obj)):
            if want:
                cse.reject(kind, "target_not_static")
        return None
    out = replace(cand, cse_events=())
    if want_nav:
        out = nav_start_cone(ctx, goal_grid, routes, k, c, out, state, roll, replay_query) or out
    if want_obj:
        out = object_state(ctx, k, c, out, roll, replay_query) or out
    return out if out.cse_events else None


def nav_start_cone(
    ctx: PlannerContext,
    goal_grid: OccupancyGrid2D,
    routes: Routes,
    k: int,
    c: SourceContact,
    cand: Candidate,
    state: PlanState,
    roll: Rollout,
    replay_query: CollisionQuery,
) -> Candidate | None:
    """Navigation start cone + co-rotation (Robot State Expansion) of a candidate, re-validated."""
    cse = ctx.cse
    assert cse is not None and cse.cfg.nav_start_cone is not None
    T_rest = cand.delta @ c.T_world_obj[0]
    p_o = T_rest[:3, 3]
    name = c.object

    def rotated_state(dpsi: float) -> PlanState:
        s = state.copy()
        s.objects[name] = rotate_about(T_rest, p_o, dpsi)
        return s

    def route(p_s: FloatArray, yaw: float) -> FloatArray | None:
        return next(iter(routes(state, np.array([p_s[0], p_s[1], yaw]))), None)

    def path_free(path: FloatArray, dpsi: float) -> bool:
        if ctx.object_pose_cause(name, rotate_about(T_rest, p_o, dpsi)) is not None:
            return False
        sweep = ctx.sweep_query(rotated_state(dpsi))
        return not any(sweep.in_collision(ctx.q(b, state.joints)) for b in path)

    head_cam = camera_pose(
        ctx.robot, ctx.data, ctx.q((0.0, 0.0, 0.0), state.joints), ctx.robot.spec.head_camera
    )
    lim = (ctx.robot.lower_limits, ctx.robot.upper_limits)
    pan = 0.0 if ctx.pan_index is None else max(abs(float(b[ctx.pan_index])) for b in lim)
    head = HeadModel.from_camera(head_cam, ctx.head_hfov_rad, pan)
    start, rejected = expand_nav_start(
        cse.cfg.nav_start_cone,
        cse.rng,
        b_world_end=np.asarray(cand.base_goal, dtype=float),
        p_world_obj=p_o,
        head=head,
        route=None if roll.n == 0 else route,
        yaw_current=float(state.base[2]),
        retime=ctx.retime,
        # the cone's straight drive ends next to the target: the grid without it
        drive_free=lambda a, b: goal_grid.segment_free(a, b, ctx.radius),
        path_free=path_free,
        ray_clear=lambda p_head, p_obj: not bool(ctx.world.raycaster.blocked(p_head[None], p_obj)[0]),
    )
    cse.reject(NAV_START_CONE, rejected)
    if start is None:
        cse.reject(NAV_START_CONE, "no_candidate")
        return None
    Rz = rotate_about(np.eye(4), p_o, start.dpsi)
    q_seed = cand.q_ik
    out, cause = revalidate(ctx, k, c, cand, Rz, start.b_world_end, q_seed, roll, replay_query)
    if out is None:
        cse.reject(NAV_START_CONE, cause)
        return None
    p_vis, d_vis = ctx.head_model(
        start.base_path, state.joints, (out.delta @ c.T_world_obj[ctx.windows[k][0]])[:3, 3]
    )
    assert out.moved is not None
    return replace(
        out,
        base_path=start.base_path,
        waypoints=start.waypoints,
        vis=visibility_cost(start.base_path, p_vis, d_vis, p_o, ctx.vis_cfg, ctx.world.raycaster),
        respin=False,
        cse_events=(*cand.cse_events, start.event(k, out.moved[1], roll.n > 0)),
    )


def object_state(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    cand: Candidate,
    roll: Rollout,
    replay_query: CollisionQuery,
) -> Candidate | None:
    """Object State Expansion of a candidate (base parked at its goal), re-validated."""
    cse = ctx.cse
    assert cse is not None and cse.cfg.object_state is not None
    ocfg = cse.cfg.object_state
    s0, s1 = ctx.windows[k]
    T_rest = cand.delta @ c.T_world_obj[0]
    base_goal = np.asarray(cand.base_goal, dtype=float)
    contact_ignore = frozenset({c.object, *c.carried_in})
    sample, rejected = expand_object_state(
        ctx.robot,
        ctx.data,
        ocfg,
        cse.rng,
        T_world_base=base_matrix(base_goal),
        p_world_pivot=group_pivot(T_rest),
        q_seed=cand.q_ik,
        T_world_ee_window={a: cand.delta @ c.T_world_ee[a][s0:s1] for a in c.arms},
        ik=ctx.cfg.ik,
        replay_ik=replace(ctx.cfg.ik, use_torso=False),
        configuration_free=lambda q: not replay_query.in_collision(q, ignore=contact_ignore),
        object_ok=lambda D: ctx.object_pose_cause(c.object, D @ T_rest),
    )
    cse.reject(OBJECT_STATE, rejected)
    if sample is None:
        cse.reject(OBJECT_STATE, "no_candidate")
        return None
    out, cause = revalidate(ctx, k, c, cand, sample.Delta_world, base_goal, sample.q, roll, replay_query)
    if out is None:
        cse.reject(OBJECT_STATE, cause)
        return None
    event = sample.event(k, ocfg.frame, base_matrix(base_goal), T_rest)
    return replace(out, cse_events=(*cand.cse_events, event))


def revalidate(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    cand: Candidate,
    Delta: FloatArray,
    base_goal: FloatArray,
    q_seed: FloatArray,
    roll: Rollout,
    replay_query: CollisionQuery,
) -> tuple[Candidate | None, str]:
    """``cand`` with its contact moved by the world-frame ``Delta`` (object, replay targets) and parked at
    ``base_goal``, its start posture ``q_seed`` re-aimed at the object, the replay re-run at the new pose
    (IK and collision on every frame) and the moved object checked against what was emitted before.
    Returns the candidate, or None and the cause."""
    delta = Delta @ cand.delta
    T_rest = delta @ c.T_world_obj[0]
    contact_ignore = frozenset({c.object, *c.carried_in})
    q_goal = look_at(
        ctx.robot,
        ctx.data,
        ctx.q(base_goal, q_seed[BASE_NQ:]),
        ctx.robot.spec.head_camera,
        ctx.gaze(k, delta)[0],
    )
    if replay_query.in_collision(q_goal, ignore=contact_ignore):
        return None, "collision"
    try:
        replayed = replay_joints(ctx, k, c, delta, base_goal, q_goal, replay_query)
    except PlanError:
        return None, "replay"
    if not history_free(ctx, c.object, T_rest, roll):
        return None, "history"
    moved = (c.object, T_rest)
    return replace(cand, delta=delta, base_goal=base_goal, q_ik=q_goal, replayed=replayed, moved=moved), ""


def static_target(ctx: PlannerContext, k: int, c: SourceContact, state: PlanState) -> bool:
    """Whether contact ``k``'s target has stood still since frame 0 (never touched, carried or a target
    before), so moving it means it always stood at the new pose."""
    earlier = ctx.source.contacts[:k]
    return (
        c.object not in c.carried_in
        and c.object not in state.carried
        and all(e.object != c.object and c.object not in e.carried_out for e in earlier)
    )


def history_free(ctx: PlannerContext, name: str, T_world_obj: FloatArray, roll: Rollout) -> bool:
    """Whether every frame emitted so far keeps the robot off object ``name`` moved to ``T_world_obj``
    (those frames passed their own checks, which this query's scene and self pairs repeat)."""
    if roll.n == 0:
        return True
    query = ctx.world.collision.query({name: (ctx.bodies[name], T_world_obj)}, {}, margins=(0.0, 0.0))
    return not any(query.in_collision(ctx.q(b, j)) for b, j in zip(roll.base, roll.joints, strict=True))


def arm_drift(ctx: PlannerContext, n_frames: int, joints: FloatArray) -> ArmDrift | None:
    """A drawn arm drift over a navigation of ``n_frames`` from the carried ``joints``, or None."""
    cse = ctx.cse
    if cse is None or cse.cfg.arm_drift is None or not cse.draw(ARM_DRIFT):
        return None
    return draw_drift(ctx, n_frames, joints)


def draw_drift(ctx: PlannerContext, n_frames: int, joints: FloatArray) -> ArmDrift | None:
    """One arm drift sample (:func:`arm_drift`, already drawn), or None for a short navigation."""
    cse = ctx.cse
    assert cse is not None and cse.cfg.arm_drift is not None
    drift = arm_drift_offsets(
        cse.cfg.arm_drift, cse.rng, ctx.robot, joints, n_frames, ctx.source.fps, ctx.v_max, ctx.a_max
    )
    if drift is None:
        cse.reject(ARM_DRIFT, "short_navigation")
    return drift


def approach_cycloid(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    base: FloatArray,
    goal_row: FloatArray,
    free: Callable[[FloatArray], bool],
) -> CycloidApproach | None:
    """A drawn cone-cycloid end of contact ``k``'s approach into ``goal_row`` (the replay's first
    posture), every frame passing ``free(q)``, or None."""
    cse = ctx.cse
    if cse is None or cse.cfg.approach_cycloid is None or not cse.draw(APPROACH_CYCLOID):
        return None
    ccfg = cse.cfg.approach_cycloid
    # converged far below the acceptance tolerances: at 30 fps a millimetre of IK residual noise
    # between neighbouring frames is already rad/s^2 of joint acceleration
    ik = IKConfig(
        max_iters=100,
        pos_tol_m=1e-5,
        rot_tol_rad=1e-4,
        use_torso=False,  # as in the replay: the torso holds the height the start IK chose
        use_base=False,
        n_random_seeds=0,
    )
    cyc, rejected = cycloid_approach(
        ctx.robot,
        ctx.data,
        ccfg,
        cse.rng,
        b_world=base,
        joints_goal=goal_row,
        arms=list(c.arms),
        fps=ctx.source.fps,
        v_max=ctx.v_max,
        a_max=ctx.a_max,
        ik=ik,
        frame_free=free,
    )
    cse.reject(APPROACH_CYCLOID, rejected)
    if cyc is None:
        cse.reject(APPROACH_CYCLOID, "no_candidate")
    return cyc
