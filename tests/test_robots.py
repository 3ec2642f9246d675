"""Robot registry, kinematics (against pybullet's FK), IK and self-collision."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest
import yaml

from services.robots.collision import SelfCollisionChecker
from services.robots.ik import IKConfig, solve_ik, solve_ik_multiseed
from services.robots.kinematics import base_pose_matrix, camera_pose, ee_pose, frame_jacobian, frame_pose
from services.robots.model import Robot, camera_intrinsics, load_robot
from services.robots.pybullet_urdf import load_pybullet_robot, set_pybullet_state
from services.robots.registry import UnknownRobotError, get_robot_spec, known_robots

ROBOTS = ["tiago_dual", "tiago", "pr2", "tiago_pro"]


def test_registry_lists_both_robots() -> None:
    assert {"tiago_dual", "tiago"} <= set(known_robots())
    with pytest.raises(UnknownRobotError, match="registered robots"):
        get_robot_spec("no_such_robot")


def test_new_robot_is_data_only(tmp_path, monkeypatch) -> None:
    """A registry folder added by env var adds a robot without code."""
    raw = yaml.safe_load((get_robot_spec.__globals__["BUILTIN_REGISTRY"] / "tiago.yaml").read_text())
    raw["id"] = "tiago_lab_copy"
    raw["neutral"]["torso_lift_joint"] = 0.3
    (tmp_path / "tiago_lab_copy.yaml").write_text(yaml.safe_dump(raw))
    monkeypatch.setenv("WANDA_ROBOT_REGISTRY", str(tmp_path))
    assert "tiago_lab_copy" in known_robots()
    robot = Robot.from_spec(get_robot_spec("tiago_lab_copy"))
    assert robot.neutral_joints()[robot.joint_index("torso_lift_joint")] == pytest.approx(0.3)


@pytest.mark.parametrize("robot_id", ROBOTS)
def test_reduced_model_locks_hands_and_wheels(robot_id: str) -> None:
    robot = load_robot(robot_id)
    assert not any(n.startswith(("hand_", "wheel_", "caster_")) for n in robot.joint_names)
    assert robot.model.nq == 4 + robot.n_joints
    for arm in robot.spec.arms.values():
        assert all(j in robot.joint_names for j in arm.joints)


def _pybullet_link_poses(
    robot: Robot, base_xyyaw, joints, planar_base: bool = False
) -> dict[str, np.ndarray]:
    cid = p.connect(p.DIRECT)
    try:
        body, index = load_pybullet_robot(cid, robot, planar_base)
        set_pybullet_state(cid, body, index, base_xyyaw, dict(zip(robot.joint_names, joints, strict=True)))
        out = {}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            link = p.getJointInfo(body, j, physicsClientId=cid)[12].decode()
            st = p.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=cid)
            T = np.eye(4)
            T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            T[:3, 3] = st[4]
            out[link] = T
        return out
    finally:
        p.disconnect(cid)


@pytest.mark.parametrize("planar_base", [False, True])
@pytest.mark.parametrize("robot_id", ROBOTS)
def test_fk_matches_pybullet(robot_id: str, planar_base: bool) -> None:
    robot = load_robot(robot_id)
    data = robot.new_data()
    rng = np.random.default_rng(3)
    for _ in range(3):
        # yaw beyond +-pi: the checker's trajectories carry it unwrapped
        base = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-3 * np.pi, 3 * np.pi))
        joints = robot.random_joints(rng)
        ref = _pybullet_link_poses(robot, base, joints, planar_base)
        q = robot.q(base, joints)
        checked = 0
        for link, T_ref in ref.items():
            if not robot.has_frame(link):
                continue
            T = frame_pose(robot, data, q, link)
            assert np.abs(T[:3, 3] - T_ref[:3, 3]).max() <= 1e-6, link
            assert np.abs(T[:3, :3] - T_ref[:3, :3]).max() <= 1e-6, link
            checked += 1
        assert checked >= 20
        for frame in robot.spec.frames:  # registry frames (grasp frames): a URDF link times their offset
            link, T_link_frame = robot.urdf_anchor(frame)
            np.testing.assert_allclose(frame_pose(robot, data, q, frame), ref[link] @ T_link_frame, atol=1e-6)


def test_camera_pose_is_optical_and_intrinsics() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    q = robot.q((1.0, 2.0, 0.3), robot.neutral_joints())
    T = camera_pose(robot, data, q, "head")
    # OpenCV optical: z forward roughly along the base heading, y down.
    heading = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    assert T[:3, 2] @ heading > 0.8
    assert T[:3, 1] @ np.array([0, 0, -1.0]) > 0.3
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    K = camera_intrinsics(robot.camera("head"))
    assert K[0, 2] == 319.5 and K[1, 2] == 199.5  # OpenCV: pixel centres at integers
    # a point on the optical axis 2 m ahead projects to the principal point
    p_cam = np.array([0.0, 0.0, 2.0])
    uvw = K @ p_cam
    assert np.allclose(uvw[:2] / uvw[2], [319.5, 199.5])
    # wrist cameras look along the approach axis (x of the grasping frame)
    for arm, cam in (("right", "right_wrist"), ("left", "left_wrist")):
        T_cam = camera_pose(robot, data, q, cam)
        T_ee = ee_pose(robot, data, q, arm)
        assert T_cam[:3, 2] @ T_ee[:3, 0] > 0.9


def test_jacobian_matches_finite_differences() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    rng = np.random.default_rng(1)
    q = robot.q((0.5, -0.2, 0.4), robot.random_joints(rng))
    frame = robot.spec.arms["right"].ee_frame
    J = frame_jacobian(robot, data, q, frame)
    import pinocchio as pin

    eps = 1e-6
    p0 = frame_pose(robot, data, q, frame)[:3, 3]
    for k in range(robot.model.nv):
        dv = np.zeros(robot.model.nv)
        dv[k] = eps
        p1 = frame_pose(robot, data, pin.integrate(robot.model, q, dv), frame)[:3, 3]
        assert np.allclose((p1 - p0) / eps, J[:3, k], atol=1e-4)


def test_base_pose_matrix_matches_fk() -> None:
    robot = load_robot("tiago_dual")
    q = robot.q((1.5, -0.5, 2.0), robot.neutral_joints())
    T = frame_pose(robot, robot.new_data(), q, robot.spec.base.frame)
    assert np.allclose(T, base_pose_matrix(1.5, -0.5, 2.0), atol=1e-12)


def _random_targets(robot: Robot, data, rng, n: int):
    checker = SelfCollisionChecker(robot)
    out = []
    while len(out) < n:
        joints = robot.random_joints(rng)
        q = robot.q((0.0, 0.0, 0.0), joints)
        if checker.in_collision(q):
            continue
        out.append((q, {a: ee_pose(robot, data, q, a) for a in robot.spec.arms}))
    return out


def test_dual_arm_ik_converges_within_limits() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    rng = np.random.default_rng(7)
    cfg = IKConfig()
    n_ok = 0
    cases = _random_targets(robot, data, rng, 30)
    for _, targets in cases:
        seed = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
        res = solve_ik_multiseed(robot, data, targets, [seed], cfg, rng)
        assert robot.within_limits(res.q[4:])
        if res.success:
            n_ok += 1
            for arm, T in targets.items():
                T_got = ee_pose(robot, data, res.q, arm)
                assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) <= cfg.pos_tol_m + 1e-9
                cos = (np.trace(T_got[:3, :3].T @ T[:3, :3]) - 1) / 2
                assert np.arccos(np.clip(cos, -1, 1)) <= cfg.rot_tol_rad + 1e-9
    assert n_ok >= 28


def test_ik_respects_joint_limits_for_unreachable_target() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    q0 = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    far = ee_pose(robot, data, q0, "right")
    far[:3, 3] += [3.0, 0.0, 0.0]  # 3 m away: out of reach without the base
    res = solve_ik(robot, data, {"right": far}, q0)
    assert not res.success
    assert robot.within_limits(res.q[4:])
    # with the base free, the same target becomes reachable
    res_base = solve_ik(robot, data, {"right": far}, q0, IKConfig(use_base=True, max_iters=300))
    assert res_base.success
    assert robot.within_limits(res_base.q[4:])


def test_random_seeds_run_only_when_a_given_seed_came_near() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    q0 = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    cfg = IKConfig(n_random_seeds=5)
    far = ee_pose(robot, data, q0, "right")
    far[:3, 3] += [3.0, 0.0, 0.0]  # out of reach: every seed stops metres off
    res = solve_ik_multiseed(robot, data, {"right": far}, [q0], cfg, np.random.default_rng(0), None, 0.01)
    assert not res.success and res.seeds_tried == 1
    res = solve_ik_multiseed(robot, data, {"right": far}, [q0], cfg, np.random.default_rng(0))
    assert not res.success and res.seeds_tried == 6  # without the bound: all of them
    # a reachable target whose given seed converges into a rejected solution: the random seeds run
    near = ee_pose(robot, data, q0, "right")
    near[:3, 3] += [0.05, 0.0, 0.02]
    first: list[np.ndarray] = []

    def reject_first(q: np.ndarray) -> bool:
        first.append(q)
        return len(first) > 1

    res = solve_ik_multiseed(
        robot, data, {"right": near}, [q0], cfg, np.random.default_rng(0), reject_first, 0.01
    )
    assert res.success and res.seed_index >= 1 and len(first) >= 2


def test_self_collision_detects_arm_through_torso() -> None:
    robot = load_robot("tiago_dual")
    checker = SelfCollisionChecker(robot)
    assert not checker.in_collision(robot.q((0, 0, 0), robot.neutral_joints()))
    assert not checker.in_collision(robot.q((0, 0, 0), robot.carried_joints()))
    # swing the right arm down into the mobile base
    joints = robot.carried_joints()
    joints[robot.arm_joint_indices("right")] = [1.17, 1.19, 3.35, 0.9, -0.95, -1.39, 0.61]
    bad = robot.q((0, 0, 0), joints)
    assert checker.in_collision(bad)
    assert ("base_link", "arm_right_5_link") in checker.colliding_pairs(bad)
    # broadphase and narrow-phase agree on random postures
    rng = np.random.default_rng(5)
    for _ in range(50):
        q = robot.q((0, 0, 0), robot.random_joints(rng))
        assert checker.in_collision(q) == bool(checker.colliding_pairs(q))


def test_look_at_points_the_head_camera() -> None:
    from services.robots.ik import look_at

    robot = load_robot("tiago_dual")
    data = robot.new_data()
    q0 = robot.q((0.5, 0.2, 0.7), robot.carried_joints())
    for target in ([2.0, 1.5, 0.8], [1.4, 0.9, 0.3], [0.9, 1.4, 1.6]):
        q = look_at(robot, data, q0, "head", np.asarray(target))
        T = camera_pose(robot, data, q, "head")
        d = np.asarray(target) - T[:3, 3]
        angle = np.degrees(np.arccos(T[:3, 2] @ d / np.linalg.norm(d)))
        assert angle < 0.5, target
        assert robot.within_limits(q[4:])
        assert np.array_equal(
            np.delete(q, robot.joint_indices(robot.spec.head) + np.array(4)),
            np.delete(q0, robot.joint_indices(robot.spec.head) + np.array(4)),
        )


def test_look_at_beyond_the_head_range_rests_at_the_nearest_limit_posture() -> None:
    from services.robots.ik import look_at

    robot = load_robot("tiago_dual")
    data = robot.new_data()
    head = robot.joint_indices(robot.spec.head)
    lo, hi = robot.lower_limits[head], robot.upper_limits[head]
    q0 = robot.q((0.5, 0.2, 0.7), robot.carried_joints())

    def angle_deg(q: np.ndarray, target: np.ndarray) -> float:
        T = camera_pose(robot, data, q, "head")
        d = target - T[:3, 3]
        return float(np.degrees(np.arccos(np.clip(T[:3, 2] @ d / np.linalg.norm(d), -1.0, 1.0))))

    # behind the robot's left shoulder (pan range +-75 deg), and far below the head: beyond the ranges
    behind = 0.7 + 2.6
    for target in (
        np.array([0.5 + 1.5 * math.cos(behind), 0.2 + 1.5 * math.sin(behind), 1.0]),
        np.array([0.75, 0.4, -3.0]),
    ):
        q = look_at(robot, data, q0, "head", target)
        assert robot.within_limits(q[4:])
        # brute force over the head's joint box: nothing there points nearer the target
        grid = [np.linspace(lo[k], hi[k], 41) for k in range(len(head))]
        best = math.inf
        for values in itertools.product(*grid):
            qb = q0.copy()
            qb[4 + np.asarray(head)] = values
            best = min(best, angle_deg(qb, target))
        assert best > 5.0, target  # out of the head's range
        # within half a degree: the steps model the optical axis turning, not the camera moving with the head
        assert angle_deg(q, target) <= best + 0.5, target
        at_limit = np.isclose(q[4 + np.asarray(head)], lo) | np.isclose(q[4 + np.asarray(head)], hi)
        assert at_limit.any()


def test_look_at_below_the_tilt_range_converges_to_one_pan_from_any_start() -> None:
    """The floor right before the robot lies below the tilt limit: the tilt holds there and the pan turns
    to the one heading that points nearest. Started from other pans it ends at the same one, and a target
    sliding along the floor moves it smoothly (a per-frame replay's head, whose jitter broke the
    acceleration limit at 30 fps)."""
    from services.robots.ik import look_at

    robot = load_robot("tiago_dual")
    data = robot.new_data()
    head = 4 + np.asarray(robot.joint_indices(robot.spec.head))
    pan, tilt = head
    q0 = robot.q((0.5, 0.2, 0.7), robot.carried_joints())
    target = np.array([0.5 + 0.45 * math.cos(0.2), 0.2 + 0.45 * math.sin(0.2), 0.05])
    pans = []
    for start in (-1.0, -0.3, 0.4, 1.2):
        qs = q0.copy()
        qs[pan] = start
        q = look_at(robot, data, qs, "head", target)
        assert q[tilt] == pytest.approx(robot.lower_limits[tilt - 4])  # below the range: at the limit
        pans.append(q[pan])
    assert np.ptp(pans) < 1e-4, pans
    # brute force over the pan with the tilt at its limit: no heading points nearer by more than half a
    # degree (the target sits on the image's centre column; the camera moving with the pan is not modelled)

    def angle(p_: float) -> float:
        qb = q0.copy()
        qb[pan], qb[tilt] = p_, robot.lower_limits[tilt - 4]
        Tc = camera_pose(robot, data, qb, "head")
        d = target - Tc[:3, 3]
        return float(np.arccos(np.clip(Tc[:3, 2] @ d / np.linalg.norm(d), -1.0, 1.0)))

    sweep = np.linspace(robot.lower_limits[pan - 4], robot.upper_limits[pan - 4], 2001)
    assert angle(pans[0]) <= min(angle(v) for v in sweep) + math.radians(0.5)
    # tracked frame by frame along the floor (30 fps): second differences stay at the motion's own
    q, track = q0.copy(), []
    for i in range(30):
        a = 0.2 + 0.01 * i
        q = look_at(
            robot, data, q, "head", np.array([0.5 + 0.45 * math.cos(a), 0.2 + 0.45 * math.sin(a), 0.05])
        )
        track.append(q[pan])
    assert np.abs(np.diff(track, 2)).max() < 1e-4


def test_null_space_lift_raises_elbows_and_keeps_the_target() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    # reach low in front of the base: the elbow has room to rise while the hand stays put
    T = np.eye(4)
    T[:3, :3] = np.column_stack([(1.0, 0, 0), (0, 0, 1.0), (0, -1.0, 0)])
    T[:3, 3] = (0.6, -0.25, 0.65)
    elbow = robot.spec.arms["right"].elbow_link
    assert elbow is not None
    rng = np.random.default_rng(0)
    solutions = []
    for _ in range(10):  # the arm is redundant: start from the solution with the lowest elbow
        seed = robot.q((0.0, 0.0, 0.0), robot.random_joints(rng))
        res = solve_ik_multiseed(robot, data, {"right": T}, [seed], IKConfig(use_torso=False), rng)
        if res.success:
            solutions.append((frame_pose(robot, data, res.q, elbow)[2, 3], res.q))
    q = min(solutions, key=lambda s: s[0])[1]
    target = {"right": T}
    z0 = frame_pose(robot, data, q, elbow)[2, 3]
    cfg = IKConfig(use_torso=False, lift_frames=(elbow,), lift_gain=0.06, min_iters=1)
    for _ in range(60):
        res = solve_ik(robot, data, target, q, cfg)
        assert res.success
        q = res.q
    assert frame_pose(robot, data, q, elbow)[2, 3] > z0 + 0.02
    assert np.linalg.norm(ee_pose(robot, data, q, "right")[:3, 3] - target["right"][:3, 3]) <= cfg.pos_tol_m


def test_continuous_joints_are_one_angle_each() -> None:
    """PR2's forearm and wrist rolls (URDF continuous, pinocchio nq 2 / nv 1) are one angle per DoF over
    more than a turn each way, and a whole turn is the same posture."""
    robot = load_robot("pr2")
    assert set(robot.continuous_joints) == {
        f"{s}_{j}_roll_joint" for s in ("l", "r") for j in ("forearm", "wrist")
    }
    assert robot.model.nq == 4 + robot.n_joints == robot.model.nv + 1  # only the planar root has (cos, sin)
    idx = robot.continuous_idx
    assert np.all(robot.lower_limits[idx] <= -2 * np.pi + 1e-9) and np.all(
        robot.upper_limits[idx] >= 2 * np.pi - 1e-9
    )
    data = robot.new_data()
    joints = robot.carried_joints()
    turned = joints.copy()
    turned[idx] += 2 * np.pi * np.where(joints[idx] >= 0.0, -1.0, 1.0)  # a turn, toward the range's middle
    assert robot.within_limits(turned)
    for arm in robot.spec.arms:
        np.testing.assert_allclose(
            ee_pose(robot, data, robot.q((0, 0, 0), joints), arm),
            ee_pose(robot, data, robot.q((0, 0, 0), turned), arm),
            atol=1e-9,
        )
    np.testing.assert_allclose(robot.nearest_equivalent(turned, joints), joints, atol=1e-12)


def test_ik_keeps_a_roll_on_the_turn_nearest_its_seed() -> None:
    """A target whose wrist roll is 3.3 rad, reached from a seed at 3.0 rad and from random seeds: the answer
    is 3.3 (0.3 rad from the seed), never its equivalent -2.98 rad (a needless turn back)."""
    robot = load_robot("pr2")
    data = robot.new_data()
    roll = robot.joint_index("r_wrist_roll_joint")
    goal = robot.carried_joints()
    goal[roll] = 3.3
    target = {"right": ee_pose(robot, data, robot.q((0, 0, 0), goal), "right")}
    seed = goal.copy()
    seed[roll] = 3.0
    res = solve_ik(robot, data, target, robot.q((0, 0, 0), seed), IKConfig(use_torso=False))
    assert res.success and robot.split(res.q)[1][roll] == pytest.approx(3.3, abs=0.1)  # IK tolerances
    # the first seed far off (the elbow straight): the random seeds answer, wrapped toward the first seed
    far = seed.copy()
    far[robot.joint_index("r_elbow_flex_joint")] = 0.0
    rng = np.random.default_rng(0)
    many = solve_ik_multiseed(
        robot, data, target, [robot.q((0, 0, 0), far)], IKConfig(use_torso=False, n_random_seeds=60), rng
    )
    assert many.success
    got = robot.split(many.q)[1]
    assert abs(got[roll] - far[roll]) <= np.pi + 1e-9
    raw = got[roll] - 2 * np.pi  # the same posture a turn away: what an unwrapped answer could be
    assert abs(raw - far[roll]) > np.pi  # must fail as an answer: it spins the wrist by a needless turn


# the links a gripper closes with (opposing sides) and one on its palm, per robot
_GRASP_LINKS = {
    "tiago_dual": (
        "hand_right_thumb_flex_2_link",
        "hand_right_little_flex_3_link",
        "wrist_right_ft_tool_link",
    ),
    "pr2": ("r_gripper_l_finger_tip_link", "r_gripper_r_finger_tip_link", "r_gripper_palm_link"),
    "tiago_pro": (
        "gripper_right_fingertip_left_link",
        "gripper_right_fingertip_right_link",
        "arm_right_7_link",
    ),
}


@pytest.mark.parametrize("robot_id", sorted(_GRASP_LINKS))
def test_grasp_frames_share_the_tiago_convention(robot_id: str) -> None:
    """docs/robots.md "Grasp frames": in every robot's ee frame the palm lies back along -x (x the approach)
    and the gripper closes along z, so a TIAGo++ grasp (end effector relative to the object) maps onto it;
    the frame turned a quarter turn about x (closing along y) fails."""
    robot = load_robot(robot_id)
    data = robot.new_data()
    q = robot.q((0.0, 0.0, 0.0), robot.carried_joints())
    a, b, palm = _GRASP_LINKS[robot_id]
    T_ee = ee_pose(robot, data, q, "right")

    def in_ee(T: np.ndarray, link: str) -> np.ndarray:
        return (np.linalg.inv(T) @ frame_pose(robot, data, q, link))[:3, 3]

    def closing_axis(T: np.ndarray) -> np.ndarray:
        d = in_ee(T, a) - in_ee(T, b)
        return np.abs(d) / np.linalg.norm(d)

    assert closing_axis(T_ee)[2] > 0.85, closing_axis(T_ee)
    p_palm = in_ee(T_ee, palm)
    assert p_palm[0] < -0.08 and np.hypot(p_palm[1], p_palm[2]) < 0.5 * abs(p_palm[0]), p_palm
    turned = T_ee.copy()
    turned[:3, :3] = T_ee[:3, :3] @ pin.rpy.rpyToMatrix(math.pi / 2, 0.0, 0.0)
    assert closing_axis(turned)[2] < 0.5  # must fail the convention
