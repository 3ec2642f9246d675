"""A contact's replay: the start IK at a base candidate, the relocated end-effector targets tracked frame by
frame, the closed chain's bridge, and the replayed segment emitted with its objects.

Paper eq. contact_transform: ``T_W^E(i) = Delta T_W^E,src(i)`` with ``Delta = T_W^o,new(ref)
T_W^o,src(ref)^-1`` (world frame, 4x4). The per-frame IK is seeded from the previous frame, the torso
held at the height the start IK chose; every frame is collision-checked with the segment's objects
excepted and must keep the joint limits the independent checker holds every trajectory to. Objects
carried out stay on the hand; a released object without a recorded motion (the can into the bin) falls
straight down to what is under it. Failures raise :class:`~services.planning.rollout.PlanError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from services.geometry.transforms import invert, pose_error
from services.planning.check_report import CONTACT_ACCEL_FACTOR, CheckConfig
from services.planning.closed_chain import ChainError, chain_transition
from services.planning.collision_world import CollisionQuery
from services.planning.context import PlannerContext, emit
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import SourceContact, contact_window
from services.planning.trajectory import TrajectorySegment
from services.robots.ik import IKConfig, look_at, solve_ik, solve_ik_multiseed
from services.robots.kinematics import ee_pose
from services.robots.model import BASE_NQ, FloatArray

GRAVITY = 9.81
# a contact's start IK tries its random seeds only when one of its given seeds (the demo's posture, the tuck,
# the carried posture) ended this near the targets. In 407 start IKs over 30 placements (30 fps) the random
# seeds found 23 solutions, each where a given seed had converged into a collision; where every given seed
# stopped farther off (median 19 cm) they found none
START_IK_RANDOM_WITHIN_M = 0.01


def solve_start(
    ctx: PlannerContext,
    cand: FloatArray,
    targets: dict[str, FloatArray],
    c: SourceContact,
    state: PlanState,
    rng: np.random.Generator,
    accept: Callable[[FloatArray], bool] | None = None,
) -> FloatArray | None:
    """Whole-body IK to the contact's first targets at base ``cand`` (the first converged solution
    ``accept`` takes), refined to the replay's tolerance; None when no seed gets there."""
    # the current posture (the navigation tuck), the carried one (the demo's free-space arms: near the
    # manipulation postures, where the tuck is far from them), the source's own posture at the replayed
    # window's first frame (where the targets are). Seeded from the source's posture first, the
    # solutions replayed more often but lay farther from the posture the robot arrives in: at 30 fps
    # the arm approaches took up to 12 s where 2.6 s did, 6 % more data for the same CPU and yield.
    # IK moves only the torso and the contact's arms, and
    # so does the approach: every seed keeps the other joints where they are (a seed's other arm would
    # stand in the replay's first frame, a jump from where the approach left it)
    moved = ctx.robot.joint_indices(
        [*ctx.robot.spec.torso, *(j for a in c.arms for j in ctx.robot.spec.arms[a].joints)]
    )

    def seed(joints: FloatArray) -> FloatArray:
        j = state.joints.copy()
        j[moved] = joints[moved]
        return ctx.q(cand, j)

    seeds = [ctx.q(cand, state.joints), seed(ctx.robot.carried_joints(state.joints))]
    if ctx.same_robot:
        seeds.append(seed(c.joints[contact_window(c)[0]]))  # the demo at the targets' frame
    res = solve_ik_multiseed(
        ctx.robot, ctx.data, targets, seeds, ctx.cfg.ik, rng, accept, START_IK_RANDOM_WITHIN_M
    )
    if not res.success:
        return None
    # a continuous roll (PR2's wrists) on the turn nearest where the arm is now: the answer of the carried
    # seed lies near the carried posture, and the approach would spin the wrist a needless turn
    res.q[BASE_NQ:] = ctx.robot.nearest_equivalent(res.q[BASE_NQ:], state.joints)
    # converge to the replay's tolerance here, where the approach will end: otherwise the first replayed
    # frame corrects the start's residual (up to the 2 mm IK tolerance) in one step, a 5-8 rad/s^2 kink
    fine = solve_ik(
        ctx.robot,
        ctx.data,
        targets,
        res.q,
        replace(ctx.replay_ik_config(c), lift_frames=(), min_iters=0),
    )
    return fine.q if fine.success else res.q


def segment_reachable(
    ctx: PlannerContext, q_start: FloatArray, delta: FloatArray, c: SourceContact, window: tuple[int, int]
) -> bool:
    """Whether IK (seeded along the way) reaches the relocated targets at a few keyframes of the
    segment from this base: the first-frame IK alone admits bases from which the lift or the drop
    is out of reach."""
    q = q_start
    s0, s1 = window
    n = s1 - s0
    for i in sorted({s0 + n // 3, s0 + (2 * n) // 3, s1 - 1} - {s0}):
        res = solve_ik(
            ctx.robot,
            ctx.data,
            {a: delta @ c.T_world_ee[a][i] for a in c.arms},
            q,
            replace(ctx.cfg.ik, use_torso=False),
        )
        if not res.success:
            return False
        q = res.q
    return True


def chain_bridge(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    delta: FloatArray,
    base: FloatArray,
    state: PlanState,
    q_ik: FloatArray,
    query: CollisionQuery,
) -> FloatArray:
    """Joints (N, J) at ``base`` carrying contact ``k``'s two-handed target from where the hands hold it
    to the replay's first targets (:func:`~services.planning.closed_chain.chain_transition`), the torso
    to the height the start IK ``q_ik`` chose, the head to the replay's first gaze; raises
    :class:`~services.planning.rollout.PlanError`."""
    primary = state.carried[c.object][0]
    arms = [primary, *state.co_held.get(c.object, {})]
    s0 = ctx.windows[k][0]
    T_end = {a: delta @ c.T_world_ee[a][s0] for a in arms}
    torso = ctx.robot.joint_indices(ctx.robot.spec.torso)
    # the head turns smoothly from where it looks to where the replay's first frame will look (the
    # camera rides on the torso, which ends at q_ik's height): tracking the box half a metre in front
    # of it, the tilt's acceleration ran to 3x its limit
    head_idx = ctx.head_idx
    h0 = state.joints[head_idx]
    q_end = look_at(ctx.robot, ctx.data, q_ik, ctx.robot.spec.head_camera, ctx.gaze(k, delta)[0])
    h1 = q_end[BASE_NQ:][head_idx]

    def look(q: FloatArray, s: float) -> FloatArray:
        out = q.copy()
        out[BASE_NQ:][head_idx] = (1.0 - s) * h0 + s * h1
        return out

    check = CheckConfig()
    try:
        return chain_transition(
            ctx.robot,
            ctx.data,
            base,
            state.joints,
            primary,
            T_end,
            q_ik[BASE_NQ:][torso],
            float(ctx.source.fps),
            ctx.replay_ik_config(c),
            look,
            lambda q: not query.in_collision(q),
            ctx.v_max,
            check.acceleration_tol * ctx.robot.spec.joint_acceleration_limit,
        )
    except ChainError as e:
        raise PlanError(
            "arm_plan", f"contact {k}: the two-handed bridge failed ({e.cause}): {e.detail}"
        ) from e


def replay_joints(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    delta: FloatArray,
    base: FloatArray,
    q_start: FloatArray,
    query: CollisionQuery,
) -> tuple[FloatArray, float, float]:
    """Per-frame IK tracking of ``Delta T_W^E,src(i)`` from ``q_start`` (base fixed), the head on the
    object (:meth:`PlannerContext.gaze`), every frame collision-checked (the segment's objects excepted).
    Returns the joints (N, J) and the worst position (m) and rotation (rad) errors; raises
    :class:`PlanError` on an IK miss or a collision."""
    robot = ctx.robot
    ik_cfg = ctx.replay_ik_config(c)
    gaze = ctx.gaze(k, delta)
    ignore = frozenset({c.object, *c.carried_in})
    q = ctx.q(base, q_start[BASE_NQ:])
    worst_p = worst_r = 0.0
    head = robot.spec.head_camera
    s0, s1 = ctx.windows[k]
    out = np.empty((s1 - s0, robot.n_joints))
    for i in range(s0, s1):
        targets = {a: delta @ c.T_world_ee[a][i] for a in c.arms}
        if i == s0 and meets(ctx, q, targets, ik_cfg):
            # the approach ends at this posture: the first replayed frame is exactly it (no jump)
            out[0] = q[BASE_NQ:]
            continue
        res = solve_ik(robot, ctx.data, targets, q, ik_cfg)
        if not res.success:
            res = solve_ik_multiseed(
                robot,
                ctx.data,
                targets,
                [q],
                replace(ctx.cfg.ik, use_torso=False),
                np.random.default_rng(i),
            )
        if not res.success:
            raise PlanError(
                "replay_ik", f"contact {k} frame {i}: replay IK error {res.worst_pos_err_m * 1000:.1f} mm"
            )
        q = look_at(robot, ctx.data, res.q, head, gaze[i - s0])
        if query.in_collision(q, ignore=ignore):
            raise PlanError(
                "collision",
                f"contact {k} frame {i}: the replayed posture collides: "
                f"{query.colliding_pairs(q, ignore=ignore)[:2]}",
            )
        for a in c.arms:
            dp, dr = pose_error(ee_pose(robot, ctx.data, q, a), targets[a])
            worst_p, worst_r = max(worst_p, float(dp)), max(worst_r, float(dr))
        out[i - s0] = q[BASE_NQ:]
    check_replay_limits(ctx, k, s0, out)
    return out, worst_p, worst_r


def meets(ctx: PlannerContext, q: FloatArray, targets: dict[str, FloatArray], cfg: IKConfig) -> bool:
    for a, T in targets.items():
        dp, dr = pose_error(ee_pose(ctx.robot, ctx.data, q, a), T)
        if float(dp) > cfg.pos_tol_m * 2 or float(dr) > cfg.rot_tol_rad * 2:
            return False
    return True


def check_replay_limits(ctx: PlannerContext, k: int, s0: int, joints: FloatArray) -> None:
    """The replayed joints (N, J) must keep the limits the independent checker holds every trajectory to
    (:class:`~services.planning.checker.CheckConfig`: the registry's velocity limits, and its acceleration
    limit or ``CONTACT_ACCEL_FACTOR`` x the demo's own peak over this contact, whichever is higher, both
    with the checker's tolerance), at the demo's rate, over the replay's own frames. A tracking IK that
    switched branches fails here, not in the checker after the whole trajectory was built. The junctions
    with the approach and the retreat are left to the checker: assuming rest there rejected trajectories
    the checker accepts."""
    fps = float(ctx.source.fps)
    check = CheckConfig()
    vel = np.diff(joints, axis=0) * fps
    acc = np.diff(joints, n=2, axis=0) * fps * fps
    src = np.asarray(ctx.source.contacts[k].joints, dtype=float)[s0 : s0 + len(joints)]
    peak = float(np.abs(np.diff(src, 2, axis=0)).max()) * fps * fps if len(src) >= 3 else 0.0
    v_lim = ctx.robot.velocity_limits * check.velocity_tol
    a_lim = check.acceleration_tol * max(ctx.robot.spec.joint_acceleration_limit, CONTACT_ACCEL_FACTOR * peak)
    bad_v = np.abs(vel) > v_lim
    bad_a = np.abs(acc) > a_lim
    if bad_v.any() or bad_a.any():
        kind, bad, value, lim = (
            ("velocity", bad_v, vel, v_lim) if bad_v.any() else ("acceleration", bad_a, acc, a_lim)
        )
        i, j = np.argwhere(bad)[0]
        limit = float(np.broadcast_to(lim, bad.shape[1:])[j])
        raise PlanError(
            "replay_limits",
            f"contact {k} frame {s0 + int(i) + (1 if kind == 'acceleration' else 0)}: joint "
            f"{ctx.robot.joint_names[j]} {kind} "
            f"{abs(float(value[i, j])):.2f} > {limit:.2f}",
        )


def emit_replay(
    ctx: PlannerContext,
    k: int,
    c: SourceContact,
    delta: FloatArray,
    state: PlanState,
    roll: Rollout,
    replayed: tuple[FloatArray, float, float],
) -> dict[str, Any]:
    """Emit the contact segment: the per-frame joints from :func:`replay_joints`, the gripper
    closures, the replayed object motion, carried, released and falling objects."""
    robot = ctx.robot
    joint_seq, worst_p, worst_r = replayed
    obj_track = delta @ c.T_world_obj
    start = roll.n
    released_at = c.released
    carried = dict(state.carried)
    falling: dict[str, tuple[FloatArray, float, float]] = {}  # obj -> (T at release, rest drop, t0)
    q = ctx.q(state.base, state.joints)
    s0, s1 = ctx.windows[k]
    for i in range(s0, s1):
        q = ctx.q(state.base, joint_seq[i - s0])
        joints = joint_seq[i - s0].copy()
        grippers = dict(state.grippers)
        for a in c.gripper:
            if a in c.arms and a in grippers:
                grippers[a] = float(c.gripper[a][i])
        objects = dict(state.objects)
        contact_now = {c.object, *carried}
        objects[c.object] = obj_track[i]
        for o, (arm, T_ee_obj) in list(carried.items()):
            if o in released_at and i >= released_at[o]:
                del carried[o]
                if o != c.object:
                    T_rel = ee_pose(robot, ctx.data, q, arm) @ T_ee_obj
                    falling[o] = (T_rel, drop_height(ctx, o, T_rel, objects), i)
                continue
            # in the hand until released, the target too: its track would jump from the hand by the
            # track's error where the replay takes over from the planned motion carrying it
            objects[o] = ee_pose(robot, ctx.data, q, arm) @ T_ee_obj
        for o, (T_rel, drop, i0) in falling.items():
            dt = (i - i0) / ctx.source.fps
            fall = min(0.5 * GRAVITY * dt * dt, drop)
            T = T_rel.copy()
            T[2, 3] -= fall
            objects[o] = T
            contact_now.add(o)
        emit(roll, state.base, joints, grippers, objects, contact_now)
        state.joints, state.grippers, state.objects = joints, grippers, objects
    state.carried, state.co_held = {}, {}
    for o, arm in c.carried_out.items():
        T_ee = ee_pose(robot, ctx.data, q, arm)
        state.carried[o] = (arm, invert(T_ee) @ state.objects[o])
    if c.two_handed_out:
        others = [a for a in c.holding_arms(c.n_frames - 1) if a != c.carried_out[c.object]]
        state.co_held[c.object] = {
            a: invert(ee_pose(robot, ctx.data, q, a)) @ state.objects[c.object] for a in others
        }
    roll.segments.append(
        TrajectorySegment(
            "contact",
            start,
            roll.n,
            c.label,
            arms=list(c.arms),
            object=c.object,
            contact=k,
            T_delta=np.round(delta, 9).tolist(),
            source_start=s0,
        )
    )
    return {
        "label": c.label,
        "replay_max_pos_err_mm": round(worst_p * 1000, 3),
        "replay_max_rot_err_deg": round(math.degrees(worst_r), 3),
        "frames": s1 - s0,
        "source_window": [s0, s1],
    }


def drop_height(
    ctx: PlannerContext, name: str, T_world_obj: FloatArray, objects: dict[str, FloatArray]
) -> float:
    """How far a released object falls: from its lowest point straight down to the scene or an object."""
    bottom = T_world_obj[2, 3] + ctx.bottom[name]
    origin = np.array([[T_world_obj[0, 3], T_world_obj[1, 3], bottom - 1e-3]])
    down = np.array([[0.0, 0.0, -1.0]])
    best = max(bottom, 0.0)  # the floor at z = 0 at worst
    meshes = [ctx.world.mesh] + [
        ctx.source.objects[o].mesh.copy().apply_transform(T) for o, T in objects.items() if o != name
    ]
    for m in meshes:
        loc, _, _ = m.ray.intersects_location(origin, down, multiple_hits=False)
        if len(loc):
            best = min(best, bottom - float(loc[0][2]))
    return max(best, 0.0)
