"""Arm approach: joint-space RRT-Connect (OMPL), shortcutting, and rest-to-rest time parameterisation."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from services.geometry.motion import trapezoid_duration
from services.planning.arm_path import (
    FloatArray,
    JointPathConfig,
    JointPathError,
    edge_valid,
    joint_limits_ok,
    plan_joint_path,
    time_parameterize,
)
from services.robots.collision import SelfCollisionChecker
from services.robots.model import load_robot

LOWER = np.array([-1.0, -1.0])
UPPER = np.array([1.0, 1.0])
START = np.array([-0.8, 0.0])
GOAL = np.array([0.8, 0.0])


def box_free(q: FloatArray) -> bool:
    """Free unless inside the box |x| < 0.3, |y| < 0.6 that sits between START and GOAL."""
    return not (abs(q[0]) < 0.3 and abs(q[1]) < 0.6)


def densify(path: FloatArray, step: float) -> FloatArray:
    """All states along the path's straight edges at most ``step`` apart (inf-norm), ends included."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        m = max(1, math.ceil(np.max(np.abs(b - a)) / step))
        out.append(a + (np.arange(1, m + 1)[:, None] / m) * (b - a))
    return np.concatenate(out)


def test_edge_valid_checks_far_end_and_steps_at_resolution() -> None:
    seen: list[FloatArray] = []

    def record(q: FloatArray) -> bool:
        seen.append(q.copy())
        return True

    a, b = np.array([0.0, 0.0]), np.array([0.1, -0.05])
    assert edge_valid(a, b, record, 0.02)
    # m = ceil(0.1 / 0.02) = 5 states: k/5 * b for k = 1..5, the start excluded, b exact
    got = np.array(sorted(seen, key=lambda q: q[0]))
    np.testing.assert_allclose(got, (np.arange(1, 6)[:, None] / 5) * b, atol=1e-15)
    assert np.array_equal(seen[0], b)  # far end first
    # an obstacle covering x in [0.035, 0.045] contains the state x = 0.04 (k = 2)
    assert not edge_valid(a, b, lambda q: not 0.035 <= q[0] <= 0.045, 0.02)
    # ... but a sliver between two checked states is invisible at this resolution
    assert edge_valid(a, b, lambda q: not 0.045 <= q[0] <= 0.055, 0.02)


def test_straight_edge_in_free_space_skips_ompl() -> None:
    res = plan_joint_path(np.array([-0.5, -0.5]), np.array([0.5, 0.3]), LOWER, UPPER, lambda q: True)
    assert res.reason == "ok"
    assert res.path is not None
    np.testing.assert_array_equal(res.path, [[-0.5, -0.5], [0.5, 0.3]])
    # start + goal validity, then ceil(max|dq| / 0.02) = ceil(1.0 / 0.02) = 50 edge states
    assert res.checks == 2 + 50


def test_plans_around_box_with_valid_edges() -> None:
    assert not edge_valid(START, GOAL, box_free, 0.02)
    res = plan_joint_path(START, GOAL, LOWER, UPPER, box_free, JointPathConfig(seed=3))
    assert res.reason == "ok" and res.path is not None
    path = res.path
    np.testing.assert_array_equal(path[0], START)
    np.testing.assert_array_equal(path[-1], GOAL)
    assert np.all(path >= LOWER) and np.all(path <= UPPER)
    assert all(edge_valid(a, b, box_free, 0.02) for a, b in zip(path[:-1], path[1:], strict=True))
    dense = densify(path, 0.005)
    assert all(box_free(q) for q in dense)
    # it goes around: where it crosses the box's x-span it is above or below the box
    over = dense[np.abs(dense[:, 0]) < 0.3]
    assert len(over) > 0 and np.all(np.abs(over[:, 1]) >= 0.6 - 0.02)
    # no path is shorter than the one via two box corners: 2 * hypot(0.5, 0.6) + 0.6 = 2.162
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    assert 2.162 - 0.05 < length < 1.5 * 2.162
    assert res.checks > 50 and res.planning_time_s < 1.0


def test_same_seed_same_path_and_other_seed_differs() -> None:
    cfg = JointPathConfig(seed=11)
    first = plan_joint_path(START, GOAL, LOWER, UPPER, box_free, cfg)
    # an unrelated plan in between must not change the next plan with the same seed
    plan_joint_path(
        np.array([0.0, 0.9]), np.array([0.0, -0.9]), LOWER, UPPER, box_free, JointPathConfig(seed=5)
    )
    again = plan_joint_path(START, GOAL, LOWER, UPPER, box_free, cfg)
    assert first.path is not None and again.path is not None
    np.testing.assert_array_equal(first.path, again.path)
    assert first.checks == again.checks
    paths = [
        plan_joint_path(START, GOAL, LOWER, UPPER, box_free, JointPathConfig(seed=s)).path for s in range(4)
    ]
    assert any(
        p is not None and (p.shape != first.path.shape or not np.allclose(p, first.path)) for p in paths
    )


def test_start_or_goal_invalid() -> None:
    inside = np.array([0.0, 0.1])
    res = plan_joint_path(inside, GOAL, LOWER, UPPER, box_free)
    assert (res.reason, res.path, res.checks) == ("start_invalid", None, 1)
    res = plan_joint_path(START, inside, LOWER, UPPER, box_free)
    assert (res.reason, res.path, res.checks) == ("goal_invalid", None, 2)
    res = plan_joint_path(np.array([-1.2, 0.0]), GOAL, LOWER, UPPER, box_free)
    assert res.reason == "start_invalid" and res.checks == 0  # outside the bounds: not even checked


def test_enclosed_goal_gives_no_path_within_time_limit() -> None:
    def ring_free(q: FloatArray) -> bool:
        r = max(abs(q[0] - 0.5), abs(q[1] - 0.5))  # square ring 0.2 <= r <= 0.3 around (0.5, 0.5)
        return not 0.2 <= r <= 0.3

    cfg = JointPathConfig(time_limit_s=0.2, max_checks=None)
    res = plan_joint_path(START, np.array([0.5, 0.5]), LOWER, UPPER, ring_free, cfg)
    assert res.reason == "no_path" and res.path is None
    assert 0.2 <= res.planning_time_s < 0.2 + 0.5


def test_the_search_stops_at_its_check_budget_whatever_the_clock() -> None:
    def slow_ring_free(q: FloatArray) -> bool:
        time.sleep(2e-5)  # a slow machine: the budget, not the time limit, ends the search
        r = max(abs(q[0] - 0.5), abs(q[1] - 0.5))
        return not 0.2 <= r <= 0.3

    cfg = JointPathConfig(time_limit_s=60.0, max_checks=3000)
    runs = [plan_joint_path(START, np.array([0.5, 0.5]), LOWER, UPPER, slow_ring_free, cfg) for _ in range(2)]
    for res in runs:
        assert res.reason == "no_path" and res.planning_time_s < 30.0
        # one RRT-Connect iteration checks at most one extension's states past the budget
        assert 3000 <= res.checks < 3000 + 200
    assert runs[0].checks == runs[1].checks  # deterministic


def test_bad_input_raises() -> None:
    with pytest.raises(JointPathError, match="q_goal must have shape"):
        plan_joint_path(START, np.zeros(3), LOWER, UPPER, box_free)
    with pytest.raises(JointPathError, match="lower limits must be below"):
        plan_joint_path(START, GOAL, UPPER, LOWER, box_free)


def test_time_parameterize_hand_computed_profile() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.2], [1.0, -0.3]])
    v_max, a_max, fps = np.array([1.0, 0.5]), np.array([2.0, 1.0]), 50.0
    # edge 1: joint 0 limits (|dq| = 1: v^2/a = 0.5 < 1, T = 1/1 + 1/2 = 1.5 s); joint 1 needs less
    assert trapezoid_duration(1.0, 1.0, 2.0) == 1.5 > trapezoid_duration(0.2, 0.5, 1.0)
    # edge 2: only joint 1 moves, |dq| = 0.5: T = 0.5/0.5 + 0.5/1 = 1.5 s; 75 frames each
    samples = time_parameterize(path, v_max, a_max, fps)
    assert samples.shape == (1 + 75 + 75, 2)
    np.testing.assert_array_equal(samples[0], path[0])
    np.testing.assert_array_equal(samples[75], path[1])
    np.testing.assert_array_equal(samples[-1], path[-1])
    # geometry unchanged: on edge 1 joint 1 stays proportional to joint 0
    np.testing.assert_allclose(samples[:76, 1], 0.2 * samples[:76, 0], atol=1e-15)
    np.testing.assert_allclose(samples[75:, 0], 1.0)
    check = joint_limits_ok(samples, fps, np.array([-2.0, -2.0]), np.array([2.0, 2.0]), v_max, a_max)
    assert check["position_ok"] and check["velocity_ok"] and check["acceleration_ok"]
    # cruise at exactly v_max and acceleration at exactly a_max show up in the finite differences
    assert check["max_velocity_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert check["max_acceleration_ratio"] == pytest.approx(1.0, abs=1e-9)


def test_time_parameterize_keeps_every_joint_within_its_limits() -> None:
    """Following the slowest joint's own profile is not enough: here joint 0 alone needs
    2 sqrt(1 / 0.1) = 6.325 s (triangular, peak progress rate sqrt(0.1) = 0.316 / s), which would
    drive joint 1 (|dq| = 2) at 0.632 > 0.5 rad/s. The shared profile uses V = min(1/1, 0.5/2) = 0.25
    and A = min(0.1/1, 10/2) = 0.1 per unit progress: T = 1/0.25 + 0.25/0.1 = 6.5 s."""
    path = np.array([[0.0, 0.0], [1.0, 2.0]])
    v_max, a_max, fps = np.array([1.0, 0.5]), np.array([0.1, 10.0]), 40.0
    assert max(trapezoid_duration(1.0, 1.0, 0.1), trapezoid_duration(2.0, 0.5, 10.0)) == pytest.approx(
        2 * math.sqrt(10)
    )
    samples = time_parameterize(path, v_max, a_max, fps)
    assert len(samples) == 1 + 6.5 * 40
    check = joint_limits_ok(samples, fps, np.array([-5.0, -5.0]), np.array([5.0, 5.0]), v_max, a_max)
    assert check["velocity_ok"] and check["acceleration_ok"]
    assert check["max_velocity_ratio"] == pytest.approx(1.0, abs=1e-9)  # joint 1 cruises at 0.5


def test_time_parameterize_stretches_to_whole_frames_and_passes_waypoints() -> None:
    path = np.array([[0.0, 0.0, 0.0], [0.3, -0.1, 0.2], [0.3, -0.1, 0.2], [-0.2, 0.4, 0.0]])
    v_max, a_max, fps = np.array([1.0, 1.5, 0.7]), np.array([3.0, 2.0, 1.0]), 30.0
    samples = time_parameterize(path, v_max, a_max, fps)
    step = np.max(np.abs(np.diff(samples, axis=0)))
    for w in path:  # every waypoint is a sample (the repeated one included)
        assert np.min(np.max(np.abs(samples - w), axis=1)) <= step
        assert np.any(np.all(samples == w, axis=1))
    np.testing.assert_array_equal(samples[-1], path[-1])
    check = joint_limits_ok(samples, fps, -np.ones(3), np.ones(3), v_max, a_max)
    assert check["velocity_ok"] and check["acceleration_ok"] and check["position_ok"]


def test_joint_limits_ok_flags_too_fast_motion() -> None:
    # at rest, then 0.1 rad per frame at 50 fps = 5 rad/s; the jump from rest is 0.1 * 50^2 = 250 rad/s^2
    samples = np.concatenate([[0.0], np.linspace(0.0, 1.0, 11)])[:, None]
    check = joint_limits_ok(
        samples, 50.0, np.array([-0.5]), np.array([0.5]), np.array([1.0]), np.array([50.0])
    )
    assert not check["position_ok"] and not check["velocity_ok"] and not check["acceleration_ok"]
    assert check["max_velocity_ratio"] == pytest.approx(5.0)
    assert check["max_acceleration_ratio"] == pytest.approx(5.0)
    ok = joint_limits_ok(samples, 5.0, np.array([0.0]), np.array([1.0]), np.array([1.0]), np.array([50.0]))
    assert ok["position_ok"] and ok["velocity_ok"] and ok["acceleration_ok"]
    assert ok["max_velocity_ratio"] == pytest.approx(0.5)


def test_tiago_right_arm_approach_is_self_collision_free() -> None:
    robot = load_robot("tiago_dual")
    checker = SelfCollisionChecker(robot)
    arm = robot.arm_joint_indices("right")
    fixed = robot.neutral_joints()
    lower, upper = robot.lower_limits[arm], robot.upper_limits[arm]

    def arm_free(q_arm: FloatArray) -> bool:
        joints = fixed.copy()
        joints[arm] = q_arm
        return robot.within_limits(joints) and not checker.in_collision(robot.q((0.0, 0.0, 0.0), joints))

    start = robot.carried_joints()[arm]
    # a collision-free posture with the arm raised and turned out (found by seeded random search);
    # the straight joint-space move to it sweeps the arm through the body, so RRT-Connect is needed
    goal = np.array([0.59, -1.0, -0.74, 1.93, -0.81, 0.7, 0.12])
    assert arm_free(start) and arm_free(goal)
    assert not edge_valid(start, goal, arm_free, 0.02)

    res = plan_joint_path(start, goal, lower, upper, arm_free, JointPathConfig(time_limit_s=5.0, seed=0))
    print(f"tiago right arm: {res.reason}, {res.planning_time_s:.3f} s, {res.checks} checks")
    assert res.reason == "ok" and res.path is not None
    np.testing.assert_array_equal(res.path[0], start)
    np.testing.assert_array_equal(res.path[-1], goal)
    dense = densify(res.path, 0.005)
    assert len(dense) > 100
    assert all(arm_free(q) for q in dense)

    v_max, a_max, fps = robot.velocity_limits[arm], np.full(7, 2.0), 30.0
    samples = time_parameterize(res.path, v_max, a_max, fps)
    np.testing.assert_array_equal(samples[-1], goal)
    check = joint_limits_ok(samples, fps, lower, upper, v_max, a_max)
    assert check["position_ok"] and check["velocity_ok"] and check["acceleration_ok"]


def test_a_free_via_posture_takes_two_straight_edges_and_a_blocked_one_falls_back() -> None:
    # over the box (its top is y = 0.6; the edges pass x = -+0.3 at y = 0.625): START -> via -> GOAL, no RRT
    via = np.array([0.0, 1.0])
    res = plan_joint_path(START, GOAL, LOWER, UPPER, box_free, JointPathConfig(seed=3), via=[via])
    assert res.reason == "ok" and res.path is not None
    np.testing.assert_array_equal(res.path, [START, via, GOAL])
    # a via inside the box (or whose edges cross it) is skipped: RRT-Connect plans around as before
    for bad in (np.array([0.0, 0.0]), np.array([0.0, 0.5])):
        res = plan_joint_path(START, GOAL, LOWER, UPPER, box_free, JointPathConfig(seed=3), via=[bad])
        assert res.reason == "ok" and res.path is not None
        assert not any(np.array_equal(p, bad) for p in res.path)
        assert all(edge_valid(a, b, box_free, 0.02) for a, b in zip(res.path[:-1], res.path[1:], strict=True))
