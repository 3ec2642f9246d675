"""Navigation between contacts: base paths to a candidate (most conservative first), the line-of-sight
re-spin, and the per-frame joints of a committed drive (head on the target, every frame swept).

Frames: world frame (z up); planar base poses ``(x, y, yaw)``; waypoints ``(K, 2)``. Base paths run on the
contact's occupancy grids (:class:`~services.planning.contact_search.ContactSearch`): ``grid`` with every
task object marked, ``goal_grid`` without the contact's own target (the demo parked a few centimetres from
it; the grid's cell-conservative outline would push every base out of reach, the exact 3-D gates decide).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from services.planning.base_path import plan_base_path
from services.planning.body_path import BodyChecker, plan_body_path, poses_clear
from services.planning.context import PlannerContext
from services.planning.occupancy import OccupancyGrid2D
from services.planning.rollout import PlanError, PlanState
from services.planning.visibility import first_lost_step, step_visibility
from services.planning.world import SWEEP_MARGIN_M, sweep_clear_slack
from services.robots.ik import look_at
from services.robots.model import BASE_NQ, FloatArray

FINAL_APPROACH_M = 0.6


def base_paths(
    ctx: PlannerContext,
    grid: OccupancyGrid2D,
    goal_grid: OccupancyGrid2D,
    reuse: dict[tuple[str, float], list[FloatArray]],
    state: PlanState,
    cand: FloatArray,
) -> Iterator[FloatArray]:
    """Base paths (waypoints, K x 2) to ``cand``, most conservative first: RRT-Connect for discs from
    the robot's whole sweep (arms held, :meth:`PlannerContext.sweep_clear_radius`) down to its footprint, each
    to a point ``FINAL_APPROACH_M`` before the goal on its heading then straight in (the way an operator
    parks at furniture), and finally to the goal itself. The caller keeps the first whose retimed
    whole-body sweep is free. ``reuse``: RRT-Connect answers from where this navigation starts, by grid and
    radius (``plan_base_path`` grows from them)."""
    cfg = ctx.cfg
    r_swept = ctx.sweep_clear_radius(state)
    pre = cand[:2] - FINAL_APPROACH_M * np.array([np.cos(cand[2]), np.sin(cand[2])])
    straight_in = goal_grid.segment_free(pre, cand[:2], ctx.radius)
    for i, r in enumerate(np.linspace(r_swept, ctx.radius, 3)):
        if straight_in and grid.free(pre[None], r)[0] and grid.free(state.base[None, :2], r)[0]:
            cache = reuse.setdefault(("grid", float(r)), [])
            path = plan_base_path(grid, state.base[:2], pre, float(r), cfg.base_path, cache)
            if path.waypoints is not None:
                yield np.vstack([path.waypoints, cand[None, :2]])
        if i == 0 and cfg.body_path is not None:
            # the real body (arms out to the sides, turning only where it fits), to the pre-goal
            body = ctx.body_discs(state.joints)
            bp = cfg.body_path
            ends = (state.base[:2], cand[:2])
            if BodyChecker(goal_grid, body, bp.turn_step_rad, ends, bp.near_ends_m).drive_free(pre, cand[:2]):
                res = plan_body_path(
                    grid,
                    body,
                    state.base[:2],
                    float(state.base[2]),
                    pre,
                    float(cand[2]),
                    cfg.body_path,
                    reuse.setdefault(("body", 0.0), []),
                )
                if res.waypoints is not None:
                    yield np.vstack([res.waypoints, cand[None, :2]])
    for r in (0.5 * (r_swept + ctx.radius), ctx.radius):
        if goal_grid.free(state.base[None, :2], r)[0]:
            cache = reuse.setdefault(("goal_grid", float(r)), [])
            path = plan_base_path(goal_grid, state.base[:2], cand[:2], float(r), cfg.base_path, cache)
            if path.waypoints is not None:
                yield path.waypoints


def respin(
    ctx: PlannerContext,
    base: FloatArray,
    waypoints: FloatArray,
    joints: FloatArray,
    p_obj: FloatArray,
    end_yaw: float,
) -> tuple[FloatArray, int]:
    """Insert a yaw-only spin where line of sight is first lost: at the last waypoint reached before that
    step (where turn-drive-turn is at rest, so every limit still holds) the robot turns to face the
    object, and the rest of the route is retimed from the new heading. Kept only when it raises the
    visible ratio. Returns the drive and the number of spins (0 or 1)."""
    if not ctx.cfg.respin:
        return base, 0
    p_head, d_head = ctx.head_model(base, joints, p_obj)
    vis, _ = step_visibility(p_head, d_head, p_obj, ctx.vis_cfg, ctx.world.raycaster)
    i = first_lost_step(vis)
    if i is None or i >= len(base) - 2:
        return base, 0
    d_done = float(np.linalg.norm(np.diff(base[: i + 1, :2], axis=0), axis=1).sum())
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    r = int(np.searchsorted(cum, d_done + 1e-9, side="right")) - 1  # last waypoint reached at step i
    w = waypoints[r]
    face = math.atan2(p_obj[1] - w[1], p_obj[0] - w[0])
    head = ctx.retime(waypoints[: r + 1] if r > 0 else np.array([w, w]), float(base[0, 2]), face)
    tail = ctx.retime(waypoints[r:], float(head[-1, 2]), end_yaw)
    new = np.vstack([head, tail[1:]])
    p2, d2 = ctx.head_model(new, joints, p_obj)
    vis2, _ = step_visibility(p2, d2, p_obj, ctx.vis_cfg, ctx.world.raycaster)
    if vis2.mean() <= vis.mean():
        return base, 0
    return new, 1


def navigation_joints(
    ctx: PlannerContext,
    k: int,
    base: FloatArray,
    p_obj: FloatArray,
    state: PlanState,
    offsets: FloatArray | None,
) -> FloatArray:
    """Joints (N, J) along the navigation ``base`` (N, 3): ``state.joints`` plus ``offsets`` (N, J, the
    arm drift; None: none), the head looking at ``p_obj``, every frame checked as the driving sweep
    (:meth:`PlannerContext.sweep_query` of ``state``'s objects); raises :class:`PlanError` on a collision."""
    robot = ctx.robot
    joints0 = state.joints
    sweep = ctx.sweep_query(state)
    nav_joints = []
    joints = joints0.copy()
    head = robot.spec.head_camera
    # arms held, only the head turns: of the self pairs only the head's can change (all are checked on
    # the first frame); the robot against the world is checked in full on every frame where the grid
    # does not clear it: every disc of the driving body, the head's at any pan and tilt, clears the
    # obstacle band by the sweep's margin plus a cell's diagonal (as the candidate sweeps do)
    world_only = ctx.query(state, SWEEP_MARGIN_M, self_collision=False)
    head_joints = frozenset(robot.spec.head)
    if offsets is None:
        grid = ctx.grid_with_objects(state)  # where they stand now (an expansion may move one)
        discs = ctx.drive_discs(state, turning=tuple(robot.spec.head))
        clear = poses_clear(grid, discs, base, sweep_clear_slack(grid))

    def collides(q: FloatArray, i: int) -> bool:
        if offsets is not None:
            return sweep.in_collision(q)
        moving = head_joints if i > 0 else None
        return (not clear[i] and world_only.in_collision(q)) or ctx.world.collision.self_collides(q, moving)

    for i, b in enumerate(base):
        if offsets is None:
            q = look_at(robot, ctx.data, ctx.q(b, joints), head, p_obj)
            joints = q[BASE_NQ:]
        else:
            q = look_at(robot, ctx.data, ctx.q(b, joints + offsets[i]), head, p_obj)
            head_now = q[BASE_NQ:][ctx.head_idx]
            joints = joints0.copy()
            joints[ctx.head_idx] = head_now  # the head carries on from frame to frame; the drift does not
        if collides(q, i):
            raise PlanError(
                "collision",
                f"contact {k}: the navigation sweep collides at base {np.round(b, 2)}: "
                f"{sweep.colliding_pairs(q)[:2]}",
            )
        nav_joints.append(q[BASE_NQ:].copy())
    return np.asarray(nav_joints)
