"""Committing one candidate of a contact: the navigation drive, the arm approach, and after them the replay,
the retreat and the back-off (paper appendix "Whole-Body Motion Planning", steps 1-3 for the chosen base).

Frames: world frame (z up); the base drives along the candidate's retimed path and stays parked from the
approach to the retreat. The arm approach moves the torso and the acting arms only, from the navigation
posture to the replay's first posture, every state collision-checked: against the scene, placed and carried
objects and self, the target allowed within ``APPROACH_WINDOW_M`` of the approach's end (where the demo's
hand touches it). Where two hands hold the target, its rigid bridge (:func:`replay.chain_bridge`) is the
approach. A commit either emits every frame of the contact or raises
:class:`~services.planning.rollout.PlanError`, ``budget_spent`` set when an arm search ran out of the first
pass's reduced budget; the contact search undoes the frames and tries the next candidate.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from services.expansion.config import APPROACH_CYCLOID, ARM_DRIFT
from services.planning.arm_path import ArmBudget, plan_joint_path, time_parameterize
from services.planning.candidate import Candidate
from services.planning.context import PlannerContext
from services.planning.cse_step import approach_cycloid, arm_drift, draw_drift
from services.planning.navigation import navigation_joints, respin
from services.planning.occupancy import OccupancyGrid2D
from services.planning.recovery import backoff, retreat
from services.planning.replay import emit_replay
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import APPROACH_WINDOW_M, SourceContact
from services.planning.trajectory import TrajectorySegment
from services.robots.kinematics import ee_pose
from services.robots.model import BASE_NQ, FloatArray


class CommitScope(Protocol):
    """What a commit needs of its contact's search
    (:class:`services.planning.contact_search.ContactSearch`)."""

    ctx: PlannerContext
    k: int
    c: SourceContact
    state: PlanState
    roll: Rollout
    timings: dict[str, float]
    budget: ArmBudget
    goal_grid: OccupancyGrid2D


def commit_candidate(search: CommitScope, cand: Candidate) -> dict[str, Any]:
    """Commit ``cand`` for the search's contact: the navigation (re-spun, with the arm drift where drawn),
    the arm approach (joint-space RRT-Connect, ending in the cone-cycloid where drawn; the held object's
    bridge where two hands hold it), then :func:`replay_and_leave`. Emits into the search's rollout and
    moves its state along; returns the contact's record; raises :class:`PlanError` (the caller undoes
    what was emitted)."""
    ctx, k, c = search.ctx, search.k, search.c
    state, roll, timings = search.state, search.roll, search.timings
    t = time.perf_counter()
    events: list[dict[str, Any]] = list(cand.cse_events)
    if cand.moved is not None:  # an expansion moved the (static) target object: it stands there from now on
        state.objects[cand.moved[0]] = cand.moved[1].copy()
    p_obj = (cand.delta @ c.T_world_obj[ctx.windows[k][0]])[:3, 3]
    base = cand.base_path
    spins = 0
    if cand.respin:  # a nav-start-cone drive stays straight
        base, spins = respin(ctx, base, cand.waypoints, state.joints, p_obj, float(cand.base_goal[2]))
    # the approach ends at the replayed window's first posture, itself checked for penetration only
    query = ctx.query(state, 0.0)
    drift = arm_drift(ctx, len(base), state.joints)
    if drift is not None and state.co_held:
        # the drift moves each arm on its own: between two hands on one object it would break the
        # closed chain, so both hold still (coherent drift would need a closed-chain IK per frame)
        assert ctx.cse is not None
        ctx.cse.reject(ARM_DRIFT, "closed_chain")
        drift = None
    nav_joints = None
    tries = 0
    while drift is not None:
        try:
            nav_joints = navigation_joints(ctx, k, base, p_obj, state, drift.offsets)
            break
        except PlanError:
            assert ctx.cse is not None and ctx.cse.cfg.arm_drift is not None
            ctx.cse.reject(ARM_DRIFT, "collision")
            tries += 1
            # another offset (the arms tuck close to the body: a wrist's noise can reach it)
            drift = (
                draw_drift(ctx, len(base), state.joints) if tries < ctx.cse.cfg.arm_drift.attempts else None
            )
    if nav_joints is None:
        nav_joints = navigation_joints(ctx, k, base, p_obj, state, None)
    elif drift is not None:
        events.append(drift.event(k, roll.n))
    start = roll.n
    ctx.emit_many(roll, state, base, nav_joints)
    state.base, state.joints = base[-1].copy(), nav_joints[-1].copy()
    roll.segments.append(
        TrajectorySegment("navigation", start, roll.n, f"navigate: {c.label}", object=c.object)
    )
    timings[f"contact{k}_navigation"] = time.perf_counter() - t

    # arm approach
    t = time.perf_counter()
    q_goal = cand.q_ik  # the look-at posture the replay was computed from
    moving = [*ctx.robot.spec.torso, *(j for a in c.arms for j in ctx.robot.spec.arms[a].joints)]
    idx = ctx.robot.joint_indices(moving)
    # the arm search moves only these joints, the base parked: the pairs they do not move are checked
    # once, at the start
    arm_query = ctx.query(state, 0.0, moving=frozenset(moving))
    head_idx = ctx.robot.joint_indices(ctx.robot.spec.head)
    j0 = state.joints.copy()
    goal_j = q_goal[BASE_NQ:]
    approach_ignore = frozenset(c.carried_in)
    near_ignore = frozenset({c.object, *c.carried_in})
    q_goal_full = ctx.q(state.base, goal_j)
    ee_goal = {a: ee_pose(ctx.robot, ctx.data, q_goal_full, a)[:3, 3] for a in c.arms}

    def approach_near(q: FloatArray) -> bool:
        # within the replayed window's reach of its first posture the hand may touch the target, as
        # it does in the demo there; farther away the target is an obstacle like any other
        return all(
            np.linalg.norm(ee_pose(ctx.robot, ctx.data, q, a)[:3, 3] - ee_goal[a]) <= APPROACH_WINDOW_M
            for a in c.arms
        )

    def ignored(q: FloatArray) -> frozenset[str]:
        return near_ignore if approach_near(q) else approach_ignore

    def free(q: FloatArray) -> bool:
        return not arm_query.in_collision(q, ignore=ignored(q))

    def valid(x: FloatArray) -> bool:
        jj = j0.copy()
        jj[idx] = x
        jj[head_idx] = goal_j[head_idx]
        return free(ctx.q(state.base, jj))

    if cand.bridge is not None:  # both hands hold the target: its bridge is the approach
        emit_approach(ctx, k, c, state, roll, cand.bridge, None)
        timings[f"contact{k}_approach"] = time.perf_counter() - t
        return replay_and_leave(search, cand, events, spins, 0)
    j0[head_idx] = goal_j[head_idx]
    q_start = ctx.q(state.base, j0)
    if query.in_collision(q_start, ignore=ignored(q_start)):
        raise PlanError("arm_plan", f"contact {k}: the arm approach starts in collision")

    lo, hi = ctx.robot.lower_limits[idx], ctx.robot.upper_limits[idx]
    # the acting arms up in the demo's free-space posture (its rolls on the turns nearest the start's)
    via = [ctx.robot.nearest_equivalent(ctx.robot.carried_joints(j0), j0)[idx]]
    goal_row = j0.copy()
    goal_row[idx] = goal_j[idx]  # the approach's last row: the replay's first posture on these joints
    # the cone-cycloid end of the approach (Robot State Expansion), after a joint path to its start
    cycloid = approach_cycloid(ctx, k, c, state.base, goal_row, free)
    tail = np.zeros((0, len(j0)))
    res = None
    if cycloid is not None:
        res = plan_joint_path(j0[idx], cycloid.joints[0][idx], lo, hi, valid, search.budget.cfg, via)
        if res.path is None:
            assert ctx.cse is not None
            ctx.cse.reject(APPROACH_CYCLOID, "arm_plan")
            res = None
        else:
            tail = cycloid.joints[1:]
            events.append(cycloid.event(k))
    if res is None:
        res = plan_joint_path(j0[idx], goal_j[idx], lo, hi, valid, search.budget.cfg, via)
    if res.path is None:
        raise PlanError(
            "arm_plan",
            f"contact {k}: arm approach RRT-Connect failed ({res.reason}, {res.checks} checks)",
            search.budget.spent(res),
        )
    samples = time_parameterize(res.path, ctx.v_max[idx], ctx.a_max[idx], ctx.source.fps)
    seq = np.repeat(j0[None], len(samples), axis=0)
    seq[:, idx] = samples
    seq[:, head_idx] = goal_j[head_idx]
    if len(tail):
        seq = np.vstack([seq, tail])
    touching = [
        {c.object} if approach_near(ctx.q(state.base, jj)) else set() for jj in seq
    ]  # the last centimetres before the replayed window, where the demo's hand may touch the target
    emit_approach(ctx, k, c, state, roll, seq, touching)
    timings[f"contact{k}_approach"] = time.perf_counter() - t
    return replay_and_leave(search, cand, events, spins, len(res.path))


def emit_approach(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    state: PlanState,
    roll: Rollout,
    seq: FloatArray,
    touching: list[set[str]] | None,
) -> None:
    """Emit the arm approach ``seq`` (N, J) of contact ``k`` at the parked base as its segment."""
    start = roll.n
    ctx.emit_many(roll, state, np.repeat(state.base[None], len(seq), axis=0), seq, touching)
    state.joints = seq[-1].copy()
    roll.segments.append(
        TrajectorySegment(
            "approach",
            start,
            roll.n,
            f"approach: {c.label}",
            arms=list(c.arms),
            object=c.object,
            contact=k,
        )
    )


def replay_and_leave(
    search: CommitScope, cand: Candidate, events: list[dict[str, Any]], spins: int, approach_waypoints: int
) -> dict[str, Any]:
    """The rest of a commit after the approach: the replay, the retreat and the back-off; the record."""
    ctx, k, c = search.ctx, search.k, search.c
    state, roll, timings = search.state, search.roll, search.timings
    t = time.perf_counter()
    record = emit_replay(ctx, k, c, cand.delta, state, roll, cand.replayed)
    timings[f"contact{k}_replay"] = time.perf_counter() - t
    t = time.perf_counter()
    record["retreat_waypoints"] = retreat(ctx, search.budget, k, c, state, roll)
    if k + 1 < len(ctx.source.contacts):
        record["backoff_m"] = backoff(ctx, search.goal_grid, c, state, roll)
    timings[f"contact{k}_retreat"] = time.perf_counter() - t
    vis = cand.vis
    record.update(
        base_goal=np.round(cand.base_goal, 4).tolist(),
        yaw_variant=cand.variant,
        visibility={
            "rho_vis": round(vis.rho_vis, 4),
            "c_bar": round(vis.c_bar, 4),
            "theta_err": round(vis.theta_err, 4),
            "L_xy": round(vis.L_xy, 3),
            "Psi_yaw": round(vis.Psi_yaw, 3),
            "cost": round(vis.cost, 4),
        },
        respins=spins,
        approach_waypoints=approach_waypoints,
    )
    if ctx.cse is not None:
        record["cse"] = events
    return record
