"""Body-aware base paths (``services/planning/body_path.py``): a robot with arms out to the sides through a
doorway its turning disc cannot pass, turns only where they fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.base_path import plan_base_path, retime_base_path
from services.planning.body_path import (
    BodyChecker,
    BodyDiscs,
    BodyPathConfig,
    body_discs,
    disc_clearance,
    plan_body_path,
)
from services.planning.occupancy import OccupancyGrid2D, PlanningInputError, _clearance

RES = 0.05
# a 0.28 m base, 0.08 m "hands" 0.3 m out to the sides and a 0.1 m held object 0.35 m ahead: 0.76 m wide,
# turning radius 0.45 m
BODY = BodyDiscs(
    np.array([[0.0, 0.0], [0.0, 0.3], [0.0, -0.3], [0.35, 0.0]]), np.array([0.28, 0.08, 0.08, 0.1]), 0.28
)


def _grid(blocked: np.ndarray) -> OccupancyGrid2D:
    known = np.ones_like(blocked)
    return OccupancyGrid2D((0.0, 0.0), RES, blocked, known, _clearance(blocked, RES))


def _two_rooms(door_m: float) -> OccupancyGrid2D:
    """Two 3 x 3 m rooms joined at x = 3 m by a wall with a ``door_m`` wide doorway centred at y = 1.5 m."""
    h, w = int(3.0 / RES), int(6.0 / RES)
    blocked = np.zeros((h, w), dtype=bool)
    blocked[[0, -1], :] = True
    blocked[:, [0, -1]] = True
    wall = slice(int(2.9 / RES), int(3.1 / RES))
    blocked[:, wall] = True
    lo, hi = round((1.5 - door_m / 2) / RES), round((1.5 + door_m / 2) / RES)
    blocked[lo:hi, wall] = False
    return _grid(blocked)


def _poses_free(grid: OccupancyGrid2D, path: np.ndarray, start_yaw: float, goal_yaw: float) -> np.ndarray:
    """The retimed turn-drive-turn poses, each checked for the whole body (no end zones)."""
    traj = retime_base_path(path, start_yaw, goal_yaw, 30.0, 0.5, 1.0, 0.5, 1.0)
    chk = BodyChecker(grid, BODY, math.radians(1.0))
    return np.array([chk.pose_free(p[:2], float(p[2])) for p in traj])


def test_through_a_doorway_narrower_than_the_turning_disc() -> None:
    grid = _two_rooms(door_m=0.8)  # the body (0.76 m wide) fits, its 0.9 m turning disc does not
    start, goal = np.array([1.5, 1.5]), np.array([4.5, 1.5])
    assert plan_base_path(grid, start, goal, BODY.turning_radius_m).waypoints is None
    res = plan_body_path(grid, BODY, start, math.pi / 2, goal, -math.pi / 2, BodyPathConfig(seed=1))
    assert res.reason == "ok" and res.waypoints is not None
    np.testing.assert_array_equal(res.waypoints[0], start)
    np.testing.assert_array_equal(res.waypoints[-1], goal)
    # every pose of the motion as the robot drives it: turning in the rooms, straight through the door
    assert _poses_free(grid, res.waypoints, math.pi / 2, -math.pi / 2).all()


def test_a_doorway_narrower_than_the_body_has_no_path_and_turns_need_room() -> None:
    grid = _two_rooms(door_m=0.6)  # the base fits (0.56 m), the hands (0.76 m) do not
    start, goal = np.array([1.5, 1.5]), np.array([4.5, 1.5])
    assert plan_base_path(grid, start, goal, BODY.footprint_m).waypoints is not None
    res = plan_body_path(grid, BODY, start, 0.0, goal, None, BodyPathConfig(seed=0, max_iters=600))
    assert res.reason == "no_path" and res.waypoints is None
    # in the doorway of a passable wall the robot can drive through but not turn
    grid = _two_rooms(door_m=0.8)
    chk = BodyChecker(grid, BODY, math.radians(6.0))
    door = np.array([3.0, 1.5])
    assert chk.drive_free(np.array([2.0, 1.5]), np.array([4.0, 1.5]))
    assert chk.pose_free(door, 0.0) and not chk.turn_free(door, 0.0, math.pi / 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paths_are_deterministic_per_seed_and_valid(seed: int) -> None:
    grid = _two_rooms(door_m=1.0)
    args = (grid, BODY, np.array([0.8, 0.8]), 0.0, np.array([5.2, 2.2]), math.pi)
    a = plan_body_path(*args, BodyPathConfig(seed=seed))
    b = plan_body_path(*args, BodyPathConfig(seed=seed))
    assert a.waypoints is not None and b.waypoints is not None
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert _poses_free(grid, a.waypoints, 0.0, math.pi).all()


def test_end_zones_check_only_the_footprint() -> None:
    """Parked at furniture (the hands over a 'table' cell block), the robot may start and leave there."""
    grid = _two_rooms(door_m=1.0)
    blocked = grid.occupied.copy()
    blocked[int(1.9 / RES) : int(2.2 / RES), int(1.3 / RES) : int(1.7 / RES)] = True  # a table left of it
    grid = _grid(blocked)
    start = np.array([1.5, 1.5])
    strict = plan_body_path(grid, BODY, start, 0.0, np.array([4.5, 1.5]), None, BodyPathConfig())
    assert strict.reason == "start_in_collision"
    goal = np.array([4.5, 1.5])
    relaxed = plan_body_path(grid, BODY, start, 0.0, goal, None, BodyPathConfig(near_ends_m=0.5))
    assert relaxed.reason == "ok"


def test_a_later_goal_reuses_an_earlier_answer_through_the_doorway() -> None:
    # the first goal in the far room needs a search; a second goal near it is reached from the first
    # answer's way through the door by one straight drive, with every retimed pose free for the body
    grid = _two_rooms(door_m=0.8)
    start, yaw0 = np.array([1.5, 0.9]), math.pi / 2
    previous: list[np.ndarray] = []
    first = plan_body_path(
        grid, BODY, start, yaw0, np.array([4.5, 0.9]), 0.0, BodyPathConfig(seed=1), previous
    )
    assert first.waypoints is not None and len(previous) == 1  # a search's answer is kept
    goal2 = np.array([4.8, 1.2])
    cfg = BodyPathConfig(seed=1, max_iters=1)  # one iteration: only reuse can find the way through the door
    assert plan_body_path(grid, BODY, start, yaw0, goal2, math.pi, cfg).waypoints is None
    res = plan_body_path(grid, BODY, start, yaw0, goal2, math.pi, cfg, previous)
    assert res.reason == "ok" and res.waypoints is not None and len(previous) == 1
    np.testing.assert_array_equal(res.waypoints[0], start)
    np.testing.assert_array_equal(res.waypoints[-1], goal2)
    assert _poses_free(grid, res.waypoints, yaw0, math.pi).all()
    # another start does not reuse it
    other = plan_body_path(grid, BODY, np.array([1.6, 0.9]), yaw0, goal2, math.pi, cfg, previous)
    assert other.waypoints is None


def test_turning_joints_discs_hold_the_head_at_any_pan_and_tilt() -> None:
    # the navigation's grid shortcut bounds the robot while its head tracks the target: every geometry
    # disc at any head posture lies inside one of the discs built with the head joints turning
    from services.planning.body_path import body_discs
    from services.robots.model import load_robot

    robot = load_robot("tiago_dual")
    data = robot.new_data()
    joints = robot.navigation_joints(robot.carried_joints())
    head = robot.joint_indices(robot.spec.head)
    held = body_discs(robot, data, joints, 0.27, margin_m=0.0, turning=tuple(robot.spec.head))
    plain = body_discs(robot, data, joints, 0.27, margin_m=0.0)
    rng = np.random.default_rng(0)
    lo, hi = robot.lower_limits[head], robot.upper_limits[head]
    for _ in range(60):
        j = joints.copy()
        j[head] = rng.uniform(lo, hi)
        at = body_discs(robot, data, j, 0.27, margin_m=0.0)
        for c, r in zip(at.centres, at.radii, strict=True):
            inside = np.linalg.norm(held.centres - c, axis=1) + r <= held.radii + 1e-9
            assert inside.any(), (j[head], c, r)
    with pytest.raises(PlanningInputError, match="revolute"):  # the bound holds for rotations only
        body_discs(robot, data, joints, 0.27, turning=("torso_lift_joint",))
    with pytest.raises(PlanningInputError, match="revolute"):
        body_discs(robot, data, joints, 0.27, turning=("no_such_joint",))
    # and the head does move its geometry: a disc fixed at one head posture would not do
    with pytest.raises(AssertionError):
        for _ in range(60):
            j = joints.copy()
            j[head] = rng.uniform(lo, hi)
            at = body_discs(robot, data, j, 0.27, margin_m=0.0)
            for c, r in zip(at.centres, at.radii, strict=True):
                assert (np.linalg.norm(plain.centres - c, axis=1) + r <= plain.radii + 1e-9).any()


def _motion_free_numpy(chk: BodyChecker, xy: np.ndarray, yaw: np.ndarray, radii: np.ndarray) -> bool:
    """The motion test written out over arrays: end zones need the footprint, other poses every disc."""
    near = np.zeros(len(xy), dtype=bool)
    if len(chk.ends) and chk.near_ends > 0:
        near = np.linalg.norm(xy[:, None] - chk.ends[None], axis=2).min(axis=1) <= chk.near_ends
    if not np.all(chk.grid.clearance_at(xy[near]) >= chk.footprint):
        return False
    far = ~near
    return bool(np.all(disc_clearance(chk.grid, chk.c, xy[far], yaw[far]) >= radii[None]))


def test_the_compiled_motion_test_agrees_with_the_disc_clearances() -> None:
    """Drives, turns and poses on a cluttered grid (with end zones, and leaving the grid) against the same
    test over numpy arrays; a blocked cell on one drive's line is caught."""
    rng = np.random.default_rng(3)
    blocked = rng.random((60, 120)) < 0.0015
    grid = _grid(blocked)
    ends = (np.array([1.0, 1.0]), np.array([5.0, 2.0]))
    chk = BodyChecker(grid, BODY, math.radians(6.0), ends, near_ends_m=0.4)
    outcomes = []
    for _ in range(1500):
        a = rng.uniform([-0.3, -0.3], [6.3, 3.3])
        b = a + rng.normal(0.0, 0.5, 2)
        y0, y1 = rng.uniform(-4.0, 4.0, 2)
        n = max(2, math.ceil(float(np.hypot(*(b - a))) / (0.5 * RES)) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        want = _motion_free_numpy(chk, a[None] + s * (b - a)[None], np.full(n, heading), chk.r)
        assert chk.drive_free(a, b) == want
        dyaw = (y1 - y0 + math.pi) % (2 * math.pi) - math.pi
        m = max(2, math.ceil(abs(dyaw) / chk.turn_step) + 1)
        yaws = y0 + np.linspace(0.0, dyaw, m)
        assert chk.turn_free(a, y0, y1) == _motion_free_numpy(chk, np.repeat(a[None], m, 0), yaws, chk.r_turn)
        assert chk.pose_free(a, y0) == _motion_free_numpy(chk, a[None], np.array([y0]), chk.r)
        outcomes.append(want)
    assert 0.2 < np.mean(outcomes) < 0.8  # both answers are exercised
    # one blocked cell on an open drive's line, away from the end zones
    open_grid = _grid(np.zeros((60, 120), dtype=bool))
    a, b = np.array([2.0, 1.5]), np.array([4.0, 1.5])
    assert BodyChecker(open_grid, BODY, math.radians(6.0)).drive_free(a, b)
    blocked = np.zeros((60, 120), dtype=bool)
    blocked[int(1.5 / RES), int(3.0 / RES)] = True
    assert not BodyChecker(_grid(blocked), BODY, math.radians(6.0)).drive_free(a, b)


@pytest.mark.parametrize("robot_id", ["tiago_dual", "pr2", "tiago_pro"])
def test_body_discs_hold_every_collision_vertex_of_the_driving_posture(robot_id: str) -> None:
    """The grid shortcut is exact only if the discs cover the body's floor shadow: every collision mesh
    vertex (and primitive corner) in the navigation posture lies in some disc; with a margin below zero
    (the discs shrunk by 2 cm) some vertex of the outermost geometry falls outside."""
    import pinocchio as pin

    from services.reconstruction.unobserved import _geometry_points
    from services.robots.model import load_robot

    robot = load_robot(robot_id)
    data = robot.new_data()
    joints = robot.navigation_joints()
    discs = body_discs(robot, data, joints, 0.3, margin_m=0.0)
    gm = robot.collision_model
    gd = pin.GeometryData(gm)
    pin.updateGeometryPlacements(robot.model, data, gm, gd, robot.q((0.0, 0.0, 0.0), joints))
    outside = 0.0
    for g, M in zip(gm.geometryObjects, gd.oMg, strict=True):
        pts = _geometry_points(g.geometry)
        assert pts is not None, g.name
        xy = (pts @ np.asarray(M.rotation).T + np.asarray(M.translation))[:, :2]
        d = np.linalg.norm(xy[:, None] - discs.centres[None], axis=2) - discs.radii[None]
        assert float(d.min(axis=1).max()) <= 1e-9, g.name
        outside = max(outside, float((d + 0.02).min(axis=1).max()))
    assert outside > 0.0
