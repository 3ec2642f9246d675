"""Search a registry robot's ``carried_posture`` and ``navigation_posture`` (docs/robots.md, "Postures").

Usage: ``python scripts/robot_postures.py --robot pr2 [--source tiago_dual] [--samples 4000] [--seed 0]``.
Prints the two postures of every arm as YAML lines for the robot's registry entry, and what they measure.

* carried: the arm holds the hand where the source robot carries it, as a pose in the base frame (base
  frame: x forward, z up, on the floor): IK of every arm to the source robot's end-effector pose in its own
  carried posture (the same arm name), from several seeds, the first self-collision-free answer (the
  planner's meshes at the registry's ``self_collision_margin_m`` and the checker's convex hulls); where
  it is out of reach, the reachable posture nearest to it in position.
* navigation: a compact tuck so the robot sweeps a small disc when it turns: random postures 0.05 rad
  inside the joint limits, self-collision free (the planner's meshes with its margin, the checker's hulls)
  at every head pan and tilt on a 5 x 4 grid, the gripper 0.6-1.0 m up (below the head, above the base),
  on its own side and not in front of the torso (``|y| >= 0.15`` m, where the other arm reaches), no
  farther forward than the base's front edge; of those the one with the smallest swept radius (the
  farthest robot point from the base axis, ``services.planning.world.swept_radius``), each arm searched
  with the other one held in its own best tuck so far (twice round; the first pass starts from the
  carried postures, so where no sample beats them an arm keeps its carried posture).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LIMIT_MARGIN_RAD = 0.05
HAND_Z_M = (0.6, 1.0)
HAND_MIN_ABS_Y_M = 0.15
HEAD_GRID = (5, 4)


def _fmt(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


def main() -> None:
    from services.planning.checker import TrajectoryChecker
    from services.planning.collision_world import self_margins
    from services.planning.world import swept_radius
    from services.robots.collision import SelfCollisionChecker
    from services.robots.ik import IKConfig, solve_ik_multiseed
    from services.robots.kinematics import ee_pose
    from services.robots.model import load_robot

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", required=True)
    ap.add_argument("--source", default="tiago_dual")
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    robot, source = load_robot(args.robot), load_robot(args.source)
    data, sdata = robot.new_data(), source.new_data()
    rng = np.random.default_rng(args.seed)
    origin = (0.0, 0.0, 0.0)
    selfcol = SelfCollisionChecker(robot)
    # the planner keeps every pair self_collision_margin_m apart except those that close in its reference
    # postures: a posture searched here must keep that margin on every pair not already that close in the
    # neutral posture, or it would switch a pair's margin off
    for k, margin in enumerate(self_margins(robot, selfcol, [robot.neutral_joints()])):
        selfcol.geom_data.collisionRequests[k].security_margin = margin
    # the trajectory checker's own self test (pybullet, the links' convex hulls: larger than the meshes)
    floor = np.array([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [5.0, 5.0, 0.0], [-5.0, 5.0, 0.0]])
    check = TrajectoryChecker(robot, floor, np.array([[0, 1, 2], [0, 2, 3]]), {})

    # ---- carried ---------------------------------------------------------------------------------------
    carried = robot.neutral_joints()
    q_src = source.q(origin, source.carried_joints())
    for arm in robot.spec.arms:
        src_arm = arm if arm in source.spec.arms else next(iter(source.spec.arms))
        target = ee_pose(source, sdata, q_src, src_arm)
        res = solve_ik_multiseed(
            robot,
            data,
            {arm: target},
            [robot.q(origin, carried)],
            IKConfig(use_torso=False, n_random_seeds=200),
            rng,
            accept=lambda q: (
                not selfcol.in_collision(q) and check.self_overlap(robot.split(q)[1])[0] == np.inf
            ),
        )
        carried = robot.split(res.q)[1]
        print(
            f"# carried {arm}: to {args.source}'s {src_arm} hand at {np.round(target[:3, 3], 3)}: "
            f"{'reached' if res.success else 'nearest'} ({res.worst_pos_err_m * 1000:.0f} mm, "
            f"{np.degrees(res.worst_rot_err_rad):.1f} deg)"
        )
        print(f"carried_posture ({arm}): {_fmt(carried[robot.arm_joint_indices(arm)])}")

    # ---- navigation ------------------------------------------------------------------------------------
    head_idx = robot.joint_indices(robot.spec.head)
    lo = robot.lower_limits + LIMIT_MARGIN_RAD
    hi = robot.upper_limits - LIMIT_MARGIN_RAD
    lo[robot.continuous_idx], hi[robot.continuous_idx] = -np.pi, np.pi  # one turn of a roll is all of it
    head_grid = [
        np.array(v)
        for v in np.stack(
            np.meshgrid(*(np.linspace(lo[i], hi[i], n) for i, n in zip(head_idx, HEAD_GRID, strict=False))),
            axis=-1,
        ).reshape(-1, len(head_idx))
    ]
    tuck = carried.copy()
    # each hand stays on its own side (the side it carries on), and over the base (not ahead of its front)
    front_m = max(x for x, _ in robot.spec.base.footprint)
    side = {
        a: float(np.sign(ee_pose(robot, data, robot.q(origin, carried), a)[1, 3])) for a in robot.spec.arms
    }
    # twice round: the first pass's arms are searched against the other arm's carried posture, whose
    # reach may bound the swept radius on its own
    for arm in [*robot.spec.arms, *robot.spec.arms]:
        idx = robot.arm_joint_indices(arm)
        best, best_r = tuck.copy(), swept_radius(robot, data, tuck)
        for _ in range(args.samples):
            joints = tuck.copy()
            joints[idx] = rng.uniform(lo[idx], hi[idx])
            p = ee_pose(robot, data, robot.q(origin, joints), arm)[:3, 3]
            if not (
                HAND_Z_M[0] <= p[2] <= HAND_Z_M[1]
                and side[arm] * p[1] >= HAND_MIN_ABS_Y_M
                and p[0] <= front_m
            ):
                continue
            r = swept_radius(robot, data, joints)
            if r >= best_r - 1e-4:
                continue
            ok = True
            for h in head_grid:
                joints[head_idx] = h
                if selfcol.in_collision(robot.q(origin, joints)) or check.self_overlap(joints)[0] < np.inf:
                    ok = False
                    break
            if ok:
                joints[head_idx] = tuck[head_idx]
                best, best_r = joints.copy(), r
        tuck = best
        p = ee_pose(robot, data, robot.q(origin, tuck), arm)[:3, 3]
        print(f"# navigation {arm}: hand at {np.round(p, 3)}, swept radius {best_r:.3f} m")
    for arm in robot.spec.arms:
        print(f"navigation_posture ({arm}): {_fmt(tuck[robot.arm_joint_indices(arm)])}")
    print(
        f"# swept radius: carried {swept_radius(robot, data, carried):.3f} m, "
        f"navigation {swept_radius(robot, data, tuck):.3f} m"
    )


if __name__ == "__main__":
    main()
