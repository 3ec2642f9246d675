"""How far an arm can reach: a bound from the kinematic tree alone, to skip hopeless inverse kinematics.

An arm's end-effector frame lies within ``radius_m`` of its first joint's origin whatever the joint angles:
the distance between two consecutive revolute joints' origins is fixed (the child's origin is a constant
point in the parent's frame), and the sum of those fixed offsets along the chain (triangle inequality)
bounds the end effector's distance from the first joint. The first joint's origin itself moves only with
the torso: with one prismatic torso joint (or none) it lies on a straight segment in the base frame,
``p_lo`` .. ``p_hi`` at the torso's limits. A target farther than ``radius_m`` from that segment cannot be
reached by any posture, so IK there fails on every seed (exactly: a necessary condition, never a
heuristic).

Frames: ``p_lo`` / ``p_hi`` in the robot's base frame (x forward, z up, metres); targets in the world frame
with the base pose ``(x, y, yaw)`` given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from services.robots.kinematics import base_pose_matrix
from services.robots.model import FloatArray, Robot


@dataclass(frozen=True)
class ArmReach:
    p_lo: FloatArray  # the arm's first joint origin in the base frame, torso at its lower limit
    p_hi: FloatArray  # the same at the torso's upper limit (equal to p_lo without a torso)
    radius_m: float  # upper bound of |end effector - first joint origin| over every posture


def _is_revolute(model: pin.Model, j: int) -> bool:
    return model.joints[j].shortname().startswith(("JointModelR", "JointModelRevolute"))


def _is_prismatic(model: pin.Model, j: int) -> bool:
    return model.joints[j].shortname().startswith(("JointModelP", "JointModelPrismatic"))


def arm_reach(robot: Robot, arm: str) -> ArmReach | None:
    """The arm's reach bound (module docstring); None when the tree does not admit it (a prismatic joint in
    the arm, or joints other than the base and one prismatic torso joint above its first joint)."""
    model = robot.model
    spec = robot.spec.arms[arm]
    first = int(model.getJointId(spec.joints[0]))
    ee = model.frames[robot.frame_id(spec.ee_frame)]
    # the chain from the end effector's joint up to the first arm joint: fixed offsets between origins
    radius = float(np.linalg.norm(ee.placement.translation))
    j = int(ee.parentJoint)
    while j != first:
        if j == 0 or not _is_revolute(model, j):
            return None
        radius += float(np.linalg.norm(model.jointPlacements[j].translation))
        j = int(model.parents[j])
    if not _is_revolute(model, first):
        return None
    # above the first joint: the planar base (the root joint) and at most one prismatic torso joint
    torso = {int(model.getJointId(n)) for n in robot.spec.torso}
    above = []
    j = int(model.parents[first])
    while j != 0 and int(model.parents[j]) != 0:  # stop below the root (the planar base) joint
        above.append(j)
        j = int(model.parents[j])
    if len(above) > 1 or (above and (above[0] not in torso or not _is_prismatic(model, above[0]))):
        return None
    data = robot.new_data()
    ends = []
    for limits in [robot.lower_limits, robot.upper_limits] if above else [None]:
        joints = robot.neutral_joints()
        if limits is not None:  # the torso joint at that limit
            k = robot.joint_index(str(model.names[above[0]]))
            joints[k] = limits[k]
        pin.forwardKinematics(model, data, robot.q((0.0, 0.0, 0.0), joints))
        ends.append(np.array(data.oMi[first].translation, dtype=float))
    return ArmReach(ends[0], ends[-1], radius)


def shoulder_distance(reach: ArmReach, base: FloatArray, p_world: FloatArray) -> float:
    """Distance of ``p_world`` from the nearest point the arm's first joint can take with the base at
    ``base`` (x, y, yaw): the segment ``p_lo`` .. ``p_hi`` in the base frame."""
    T = base_pose_matrix(float(base[0]), float(base[1]), float(base[2]))
    p = T[:3, :3].T @ (np.asarray(p_world, dtype=float) - T[:3, 3])  # in the base frame
    seg = reach.p_hi - reach.p_lo
    n2 = float(seg @ seg)
    u = 0.0 if n2 == 0.0 else min(1.0, max(0.0, float((p - reach.p_lo) @ seg) / n2))
    return float(np.linalg.norm(p - (reach.p_lo + u * seg)))


def out_of_reach(reach: ArmReach, base: FloatArray, p_world: FloatArray, slack_m: float = 0.0) -> bool:
    """True if ``p_world`` lies farther than ``reach.radius_m + slack_m`` from every point the arm's first
    joint can take with the base at ``base`` (x, y, yaw): no posture puts the end effector there."""
    return shoulder_distance(reach, base, p_world) > reach.radius_m + slack_m
