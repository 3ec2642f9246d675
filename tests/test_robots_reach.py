"""The arm reach bound (services/robots/reach.py): never wrong, close to the real workspace."""

from __future__ import annotations

import numpy as np
import pytest

from services.robots.ik import IKConfig, solve_ik
from services.robots.kinematics import ee_pose
from services.robots.model import load_robot
from services.robots.reach import arm_reach, out_of_reach, shoulder_distance


@pytest.mark.parametrize("robot_id", ["tiago_dual", "tiago"])
def test_every_posture_is_within_the_bound_and_the_bound_is_tight(robot_id: str) -> None:
    robot = load_robot(robot_id)
    data = robot.new_data()
    rng = np.random.default_rng(0)
    for arm in robot.spec.arms:
        reach = arm_reach(robot, arm)
        assert reach is not None
        farthest = 0.0
        for _ in range(3000):
            base = rng.uniform([-2.0, -2.0, -np.pi], [2.0, 2.0, np.pi])
            p = ee_pose(robot, data, robot.q(base, robot.random_joints(rng)), arm)[:3, 3]
            assert not out_of_reach(reach, base, p)
            farthest = max(farthest, shoulder_distance(reach, base, p))
        assert reach.radius_m - 0.05 < farthest <= reach.radius_m  # random postures come within 5 cm


def test_a_target_beyond_the_bound_defeats_ik_from_any_seed() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    reach = arm_reach(robot, "right")
    assert reach is not None
    base = np.array([0.3, -0.2, 0.4])
    T = ee_pose(robot, data, robot.q(base, robot.neutral_joints()), "right")
    # straight out in front of the shoulder's top position, just past the bound
    c, s = np.cos(base[2]), np.sin(base[2])
    p_b = reach.p_hi + np.array([reach.radius_m + 0.01, 0.0, 0.0])
    T[:3, 3] = [base[0] + c * p_b[0] - s * p_b[1], base[1] + s * p_b[0] + c * p_b[1], p_b[2]]
    assert out_of_reach(reach, base, T[:3, 3])
    p_in = reach.p_hi + np.array([reach.radius_m - 0.2, 0.0, 0.0])
    T_in = T.copy()
    T_in[:3, 3] = [base[0] + c * p_in[0] - s * p_in[1], base[1] + s * p_in[0] + c * p_in[1], p_in[2]]
    assert not out_of_reach(reach, base, T_in[:3, 3])
    rng = np.random.default_rng(1)
    for _ in range(20):
        q0 = robot.q(base, robot.random_joints(rng))
        res = solve_ik(robot, data, {"right": T}, q0, IKConfig(max_iters=200))
        assert not res.success and res.worst_pos_err_m > 0.005
