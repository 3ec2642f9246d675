"""Units of the whole-body planner that its end-to-end tests cannot pin down.

The start IK of a contact (:func:`services.planning.replay.solve_start`) moves only the joints the approach
moves: its seeds include the demo's carried posture and the source's own start posture; the IK then changes
the torso and the contact's arms only. A seed's other arm would therefore stand in the replay's first frame,
while the approach (torso + contact arms) leaves it where navigation did: a jump of up to 3 rad in one
frame, found by the independent checker as a joint velocity / acceleration violation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

import services.planning.contact_search as contact_search
from services.geometry.transforms import rot_z
from services.planning.arm_path import ArmBudget
from services.planning.candidate import Candidate
from services.planning.context import PlannerContext
from services.planning.planner import PlannerConfig, PlanningWorld, TrajectoryPlanner, build_planning_world
from services.planning.recovery import brake, retreat
from services.planning.replay import replay_joints, solve_start
from services.planning.rollout import PlanError, PlanState, Rollout
from services.planning.source_task import SourceObject, contact_window
from services.planning.trajectory import Trajectory
from services.robots.model import BASE_NQ, load_robot
from services.scenes.mesh_collision import MeshBody
from tests.test_expansion_planner import (
    BASE_SRC,
    PLACEMENT,
    SEED,
    START,
    T_BOX_SRC,
    make_scene,
    make_source,
)


def test_every_seed_keeps_the_idle_arm_where_navigation_left_it() -> None:
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    scene: trimesh.Trimesh = make_scene()
    world: PlanningWorld = build_planning_world("synthetic", scene, robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    c = source.contacts[0]
    s0, _ = contact_window(c)
    targets = {a: c.T_world_ee[a][s0] for a in c.arms}
    nav = robot.navigation_joints(robot.carried_joints())
    state = PlanState(BASE_SRC.copy(), nav.copy(), {"right": 0.0, "left": 0.0}, {"box": c.T_world_obj[0]}, {})
    idle = robot.arm_joint_indices("left")
    assert not np.allclose(robot.carried_joints()[idle], nav[idle])  # the seeds differ there
    assert not np.allclose(c.joints[0][idle], nav[idle])

    # reject the first converged solutions: the later seeds (carried posture, source start) answer
    for skip in (0, 1, 2):
        answers: list[np.ndarray] = []

        def accept(q: np.ndarray, answers: list[np.ndarray] = answers, skip: int = skip) -> bool:
            answers.append(q)
            return len(answers) > skip

        q = solve_start(planner.ctx, BASE_SRC, targets, c, state, np.random.default_rng(0), accept)
        assert q is not None and len(answers) == skip + 1
        np.testing.assert_array_equal(q[BASE_NQ:][idle], nav[idle])
        head = robot.joint_indices(robot.spec.head)
        np.testing.assert_array_equal(q[BASE_NQ:][head], nav[head])


def test_the_robot_collides_with_an_objects_hull_not_only_its_surface() -> None:
    # a reconstructed object is an open surface (the sides the cameras saw): three walls of a 1.6 m box,
    # open at one side, the top and the bottom. A base parked inside passes between its triangles; the
    # planner tests the hull, as the independent checker does.
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    h, z0, z1 = 0.8, 0.05, 0.65
    corners = [(h, -h), (h, h), (-h, h), (-h, -h)]
    vertices: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for (xa, ya), (xb, yb) in zip(corners[:-1], corners[1:], strict=True):
        i = len(vertices)
        vertices += [(xa, ya, z0), (xb, yb, z0), (xb, yb, z1), (xa, ya, z1)]
        faces += [(i, i + 1, i + 2), (i, i + 2, i + 3)]
    shell = trimesh.Trimesh(np.array(vertices), np.array(faces), process=False)
    source.objects["box"] = SourceObject("box", shell, False)
    world = build_planning_world("synthetic", make_scene(), robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    T_shell = np.eye(4)
    T_shell[:2, 3] = (3.0, 3.0)
    base = np.array([3.0, 3.0, 0.3])
    joints = robot.navigation_joints(robot.carried_joints())
    state = PlanState(base, joints, {}, {"box": T_shell}, {})
    q = robot.q(base, joints)
    surface = world.collision.query({"box": (MeshBody.from_trimesh(shell), T_shell)}, {}, margins=(0.0, 0.0))
    assert not surface.in_collision(q)  # nothing of the robot crosses a wall
    assert planner.ctx.query(state, 0.0).in_collision(q)
    T_shell[:2, 3] = (6.0, 3.0)  # and it is the hull of the object where it stands, nothing more
    assert not planner.ctx.query(state, 0.0).in_collision(q)


def test_first_feasible_gives_way_to_the_next_candidate_when_a_commit_fails(monkeypatch: Any) -> None:
    # the first feasible candidate (generation order: the demo's object-relative pose first) is committed;
    # when its commit fails (an arm approach RRT-Connect that finds no path, here injected), the next
    # feasible candidate in the same order is committed, as min_cost does in cost order
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    cfg = PlannerConfig(policy="first_feasible")
    plain = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, SEED)
    assert isinstance(plain, Trajectory), plain
    [contact] = [s for s in plain.segments if s.kind == "contact"]

    goals: list[np.ndarray] = []
    real_commit = contact_search.commit_candidate

    def first_commit_fails(search: Any, cand: Candidate) -> dict[str, Any]:
        goals.append(np.array(cand.base_goal))
        if len(goals) == 1:
            raise PlanError("arm_plan", "injected: no arm approach")
        return real_commit(search, cand)

    monkeypatch.setattr(contact_search, "commit_candidate", first_commit_fails)
    res = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, SEED)
    assert isinstance(res, Trajectory), res
    assert len(goals) == 2
    np.testing.assert_allclose(goals[0], plain.base[contact.start], atol=1e-9)  # the one plain committed
    assert np.linalg.norm(goals[1][:2] - goals[0][:2]) > 0.01 or abs(goals[1][2] - goals[0][2]) > 0.01
    [contact_res] = [s for s in res.segments if s.kind == "contact"]
    np.testing.assert_allclose(res.base[contact_res.start], goals[1], atol=1e-9)


def test_a_search_that_runs_out_of_its_first_pass_budget_is_retried_last_with_the_full_one(
    monkeypatch: Any,
) -> None:
    # candidate A's arm search runs out of the reduced first-pass budget (injected), B fails outright; with
    # two commit tries the planner then retries A with the full budget and commits it
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    cfg = PlannerConfig(commit_tries=2)
    assert cfg.first_pass_arm_checks is not None and cfg.joint_path.max_checks is not None
    assert cfg.first_pass_arm_checks < cfg.joint_path.max_checks
    goals: list[np.ndarray] = []
    budgets: list[int | None] = []

    real_commit = contact_search.commit_candidate

    def hard_then_failing(search: Any, cand: Candidate) -> dict[str, Any]:
        goals.append(np.array(cand.base_goal))
        budgets.append(search.budget.cfg.max_checks)
        if len(goals) == 1:
            raise PlanError("arm_plan", "injected: out of checks", budget_spent=True)
        if len(goals) == 2:
            raise PlanError("arm_plan", "injected: no path")
        return real_commit(search, cand)

    monkeypatch.setattr(contact_search, "commit_candidate", hard_then_failing)
    res = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, SEED)
    assert isinstance(res, Trajectory), res
    assert budgets == [cfg.first_pass_arm_checks, cfg.first_pass_arm_checks, cfg.joint_path.max_checks]
    np.testing.assert_array_equal(goals[2], goals[0])
    assert not np.array_equal(goals[1], goals[0])
    [contact] = [s for s in res.segments if s.kind == "contact"]
    np.testing.assert_allclose(res.base[contact.start], goals[0], atol=1e-9)

    # a first-pass failure that is not the budget's is not retried: the contact fails
    def always_failing(search: Any, cand: Candidate) -> dict[str, Any]:
        raise PlanError("arm_plan", "injected: no path")

    monkeypatch.setattr(contact_search, "commit_candidate", always_failing)
    failed = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, SEED)
    assert not isinstance(failed, Trajectory) and failed.cause == "arm_plan"


def test_the_arms_come_to_rest_after_a_replay_that_ends_moving() -> None:
    # the replayed window may end with the arm still moving (the demo's hand leaving the contact); the
    # retreat starts at rest. Stopping within one frame is an acceleration of |v| fps (at 30 fps three
    # times the 10 fps one): the planner brakes first, every joint within its acceleration limit
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    c = source.contacts[0]
    fps = source.fps
    nav = robot.navigation_joints(robot.carried_joints())
    state = PlanState(BASE_SRC.copy(), nav.copy(), {"right": 0.0, "left": 0.0}, {"box": c.T_world_obj[0]}, {})
    roll = Rollout(grippers={a: [] for a in robot.spec.arms}, objects={"box": []}, contact={"box": []})
    arm = robot.arm_joint_indices("right")
    v = np.zeros(robot.n_joints)
    v[arm] = np.linspace(0.3, -0.6, len(arm))  # rad/s, the last replayed step
    moving = np.stack([nav - v / fps, nav])
    planner.ctx.emit_many(roll, state, np.repeat(BASE_SRC[None], 2, axis=0), moving)
    state.joints = nav.copy()
    brake(planner.ctx, 0, state, roll)
    joints = np.stack(roll.joints)
    assert len(joints) > 3  # 0.6 rad/s at 10 fps: 6 rad/s^2 in one frame, so it brakes over several
    np.testing.assert_array_equal(state.joints, joints[-1])
    rest = np.vstack([joints, joints[-1:]])  # the retreat starts at rest there
    acc = np.diff(rest, n=2, axis=0) * fps * fps
    assert np.all(np.abs(acc) <= planner.ctx.a_max + 1e-9)
    vel = np.diff(joints, axis=0) * fps
    assert np.all(np.abs(vel[-1]) < np.abs(v).max() / 2)  # slowing to rest
    # still in the direction it moved: no reversal
    assert np.all(vel[:, arm] * np.sign(v[arm]) >= -1e-12)

    # moving slowly enough to stop within a frame: nothing added
    roll2 = Rollout(grippers={a: [] for a in robot.spec.arms}, objects={"box": []}, contact={"box": []})
    slow = np.stack([nav - 0.01 * v / fps, nav])
    planner.ctx.emit_many(roll2, state, np.repeat(BASE_SRC[None], 2, axis=0), slow)
    brake(planner.ctx, 0, state, roll2)
    assert roll2.n == 2


def test_a_retreat_whose_tuck_meets_furniture_ends_in_the_carried_posture() -> None:
    # parked close to furniture, the tucked arm (the navigation posture) would stand in it: the retreat
    # goes to the carried posture, the demo's own way through free space, instead of failing the contact
    from services.robots.kinematics import frame_pose

    robot = load_robot("tiago_dual")
    source = make_source(robot)
    arm = robot.arm_joint_indices("right")
    carried = robot.carried_joints()
    nav = robot.navigation_joints(carried)
    wrist = robot.spec.arms["right"].wrist_link
    p_nav = frame_pose(robot, robot.new_data(), robot.q(BASE_SRC, nav), wrist)[:3, 3]
    p_car = frame_pose(robot, robot.new_data(), robot.q(BASE_SRC, carried), wrist)[:3, 3]
    assert np.linalg.norm(p_nav - p_car) > 0.2
    post = trimesh.creation.box(extents=(0.08, 0.08, 0.08))
    post.apply_translation(p_nav)
    scene = trimesh.util.concatenate([make_scene(), post])
    assert isinstance(scene, trimesh.Trimesh)
    world = build_planning_world("synthetic", scene, robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    c = source.contacts[0]
    start = carried.copy()
    start[arm] += 0.1  # the replay ends near the carried posture, not in it
    state = PlanState(
        BASE_SRC.copy(), start.copy(), {"right": 0.0, "left": 0.0}, {"box": c.T_world_obj[0]}, {}
    )
    query = planner.ctx.query(state, 0.0)
    assert not query.in_collision(robot.q(BASE_SRC, start))
    assert query.in_collision(robot.q(BASE_SRC, nav))  # the tuck meets the post
    roll = Rollout(grippers={a: [] for a in robot.spec.arms}, objects={"box": []}, contact={"box": []})
    planner.ctx.emit_many(roll, state, BASE_SRC[None], start[None])
    retreat(planner.ctx, ArmBudget(planner.cfg.joint_path), 0, c, state, roll)
    np.testing.assert_allclose(state.joints[arm], carried[arm], atol=1e-9)
    assert all(not query.in_collision(robot.q(BASE_SRC, j)) for j in roll.joints)


def test_the_replayed_head_looks_at_the_smoothed_track_not_its_jitter() -> None:
    # a reconstruction tracks a standing object to a millimetre or so per frame; pointing the head at each
    # raw estimate turns it frame by frame for nothing (2-3 rad/s^2 at 30 fps past the acceleration limit,
    # seen as replay_limits failures). The replay looks at the track smoothed over GAZE_SMOOTHING_S.
    from services.planning.planner import GAZE_SMOOTHING_S
    from services.robots.ik import look_at

    robot = load_robot("tiago_dual")
    source = make_source(robot)
    c = source.contacts[0]
    rng = np.random.default_rng(3)
    c.T_world_obj[:, :3, 3] += rng.normal(0.0, 0.003, (len(c.T_world_obj), 3))  # the box stands still
    world = build_planning_world("synthetic", make_scene(), robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    s0, s1 = contact_window(c)
    delta = np.eye(4)
    gaze = planner.ctx.gaze(0, delta)
    assert gaze.shape == (s1 - s0, 3)
    # smoothed: the jitter's second differences shrink several times; still centred on the box
    raw = c.T_world_obj[s0:s1, :3, 3]
    assert np.abs(np.diff(gaze, 2, axis=0)).max() < 0.3 * np.abs(np.diff(raw, 2, axis=0)).max()
    assert np.abs(gaze - T_BOX_SRC[:3, 3]).max() < 0.008
    # and relocated rigidly with the contact
    moved = np.eye(4)
    moved[:3, :3] = rot_z(0.7)
    moved[:3, 3] = (0.4, -0.2, 0.05)
    np.testing.assert_allclose(planner.ctx.gaze(0, moved), gaze @ moved[:3, :3].T + moved[:3, 3], atol=1e-12)

    nav = robot.navigation_joints(robot.carried_joints())
    state = PlanState(BASE_SRC.copy(), nav.copy(), {"right": 0.0, "left": 0.0}, {"box": c.T_world_obj[0]}, {})
    q_goal = look_at(
        robot, planner.ctx.data, robot.q(BASE_SRC, c.joints[s0]), robot.spec.head_camera, gaze[0]
    )
    joints, _, _ = replay_joints(planner.ctx, 0, c, delta, BASE_SRC, q_goal, planner.ctx.query(state, 0.0))
    head = robot.joint_indices(robot.spec.head)
    # the same postures with the head on every raw estimate instead
    raw_head = np.array(
        [
            look_at(robot, planner.ctx.data, robot.q(BASE_SRC, j), robot.spec.head_camera, p)[BASE_NQ:][head]
            for j, p in zip(joints, raw, strict=True)
        ]
    )
    acc = np.abs(np.diff(joints[:, head], 2, axis=0)).max()
    acc_raw = np.abs(np.diff(raw_head, 2, axis=0)).max()
    assert acc < 0.35 * acc_raw, (acc, acc_raw)
    assert GAZE_SMOOTHING_S > 0.0


def test_min_cost_sweeps_candidates_lazily_in_cost_order(monkeypatch: Any) -> None:
    # every drivable candidate's first path is planned and costed, but only the ones that come first in
    # line are swept: with every commit failing (injected), the candidates reach the commit in
    # non-decreasing cost, and fewer paths are swept than were costed
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    cfg = PlannerConfig(commit_tries=3)
    sweeps = 0
    real_poses_clear = contact_search.poses_clear

    def counted(*args: Any) -> Any:
        nonlocal sweeps
        sweeps += 1
        return real_poses_clear(*args)

    monkeypatch.setattr(contact_search, "poses_clear", counted)
    costs: list[float] = []
    costed = 0

    real_head_model = PlannerContext.head_model

    def counted_head_model(self: PlannerContext, *args: Any) -> Any:
        nonlocal costed
        costed += 1
        return real_head_model(self, *args)

    def failing(search: Any, cand: Candidate) -> dict[str, Any]:
        costs.append(float(cand.vis.cost))
        raise PlanError("arm_plan", "injected: no path")

    monkeypatch.setattr(PlannerContext, "head_model", counted_head_model)
    monkeypatch.setattr(contact_search, "commit_candidate", failing)
    res = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, SEED)
    assert not isinstance(res, Trajectory) and res.cause == "arm_plan"
    assert len(costs) == cfg.commit_tries
    assert costs == sorted(costs)
    assert costed >= 8, costed
    assert sweeps < costed, (sweeps, costed)  # sweeping every candidate first: one per costed path


def test_navigation_frames_the_grid_clears_never_touch_the_world() -> None:
    # navigation skips the exact whole-body test where every disc of the driving body (the head's at any
    # pan and tilt) clears the grid's obstacle band by the sweep margin plus a cell's diagonal: at such base
    # poses, with the head anywhere, the exact test must agree
    import math

    from services.planning.body_path import poses_clear
    from services.planning.planner import SWEEP_MARGIN_M, sweep_clear_slack

    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    planner = TrajectoryPlanner(robot, world, source, PlannerConfig())
    nav = robot.navigation_joints(robot.carried_joints())
    c = source.contacts[0]
    state = PlanState(START.copy(), nav.copy(), {"right": 0.0, "left": 0.0}, {"box": c.T_world_obj[0]}, {})
    grid = planner.ctx.grid_with_objects(state)
    discs = planner.ctx.drive_discs(state, turning=tuple(robot.spec.head))
    world_only = planner.ctx.query(state, SWEEP_MARGIN_M, self_collision=False)
    rng = np.random.default_rng(1)
    lo, hi = grid.origin_xy, grid.origin_xy + grid.resolution_m * np.array(grid.shape[::-1])
    poses = np.column_stack([rng.uniform(lo[0], hi[0], 3000), rng.uniform(lo[1], hi[1], 3000)])
    poses = np.column_stack([poses, rng.uniform(-math.pi, math.pi, len(poses))])
    clear = poses_clear(grid, discs, poses, sweep_clear_slack(grid))
    head = robot.joint_indices(robot.spec.head)
    n_near = 0
    for b in poses[clear]:
        j = nav.copy()
        j[head] = rng.uniform(robot.lower_limits[head], robot.upper_limits[head])
        assert not world_only.in_collision(robot.q(b, j)), b
        n_near += int(grid.clearance_at(b[None, :2])[0] < discs.turning_radius_m + 0.15)
    assert clear.sum() > 100 and n_near > 20, (clear.sum(), n_near)
