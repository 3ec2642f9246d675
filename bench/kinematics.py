"""Kinematics benchmark: FK and Jacobian cost, IK success and speed on random reachable dual-arm targets.

Targets come from random self-collision-free joint vectors of tiago_dual (base fixed, torso free),
so every target is reachable. "warm" seeds are the true solution plus N(0, 0.1 rad) joint noise
(a neighbouring trajectory sample); "multiseed" starts from the neutral posture, then the carried
posture, then random seeds. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pinocchio as pin

from services.robots.collision import SelfCollisionChecker, sample_collision_free
from services.robots.ik import IKConfig, solve_ik, solve_ik_multiseed
from services.robots.kinematics import ee_pose
from services.robots.model import load_robot


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="tiago_dual")
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    robot = load_robot(args.robot)
    data = robot.new_data()
    rng = np.random.default_rng(args.seed)
    checker = SelfCollisionChecker(robot)
    q = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    ee_fid = robot.frame_id(robot.spec.arms[next(iter(robot.spec.arms))].ee_frame)

    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        pin.framesForwardKinematics(robot.model, data, q)
    fk_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        pin.computeFrameJacobian(robot.model, data, q, ee_fid, pin.LOCAL_WORLD_ALIGNED)
    jac_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(2000):
        checker.in_collision(q)
    coll_us = (time.perf_counter() - t0) / 2000 * 1e6

    cfg = IKConfig()
    warm_ms, multi_ms, warm_ok, multi_ok, seeds_tried = [], [], 0, 0, []
    neutral = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    carried = robot.q((0.0, 0.0, 0.0), robot.carried_joints())
    for _ in range(args.targets):
        q_true = robot.q((0.0, 0.0, 0.0), sample_collision_free(robot, checker, rng))
        targets = {a: ee_pose(robot, data, q_true, a) for a in robot.spec.arms}
        seed = q_true.copy()
        seed[4:] = robot.clip_to_limits(seed[4:] + rng.normal(0.0, 0.1, robot.n_joints))
        t0 = time.perf_counter()
        res = solve_ik(robot, data, targets, seed, cfg)
        warm_ms.append((time.perf_counter() - t0) * 1e3)
        warm_ok += res.success
        t0 = time.perf_counter()
        res = solve_ik_multiseed(robot, data, targets, [neutral, carried], cfg, rng)
        multi_ms.append((time.perf_counter() - t0) * 1e3)
        multi_ok += res.success
        seeds_tried.append(res.seeds_tried)

    out = {
        "robot": args.robot,
        "targets": args.targets,
        "fk_us": round(fk_us, 3),
        "jacobian_us": round(jac_us, 3),
        "self_collision_us": round(coll_us, 1),
        "self_collision_pairs": checker.n_pairs,
        "ik_success": round(multi_ok / args.targets, 4),
        "ik_success_warm": round(warm_ok / args.targets, 4),
        "ik_median_ms_warm": round(float(np.median(warm_ms)), 3),
        "ik_median_ms_multiseed": round(float(np.median(multi_ms)), 3),
        "ik_p90_ms_multiseed": round(float(np.percentile(multi_ms, 90)), 3),
        "ik_median_seeds_tried": float(np.median(seeds_tried)),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
