"""The independent trajectory checker (pybullet) against trajectories built by hand.

The valid trajectory: TIAGo++ drives 0.8 m toward a table (trapezoid at 0.4 m/s, 0.4 m/s^2), brings its
right arm from the carried posture to a pre-contact posture (one triangular profile for all joints: at most
1.9 rad/s^2, the fastest joint peaking near 0.6 of its velocity limit), then replays a hand-made contact
motion (min-jerk, 40 frames at 30 fps) that lowers the hand onto a box on the table. The source task's
end-effector poses are pinocchio FK of the same joints at the source base ``Delta^-1 b``, with ``Delta`` a
pure yaw about a point: FK commutes with a rigid world motion, so the replay targets
``Delta T_world_ee_src`` are met exactly. Each failure case edits a copy of it.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Iterator

import numpy as np
import pytest
import trimesh

from services.geometry.motion import min_jerk, trapezoid_duration, trapezoid_progress
from services.planning.checker import (
    CheckConfig,
    CheckReport,
    TrajectoryChecker,
    TrajectoryCheckError,
    dense_substeps,
    floor_faces,
    interpolate_states,
    matrix_to_quat_xyzw,
    pose_distance,
    quat_xyzw_to_matrix,
)
from services.planning.source_task import ContactInput, SourceSegment, SourceTask, assemble_source_task
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.robots.collision import SelfCollisionChecker
from services.robots.kinematics import camera_pose, ee_pose
from services.robots.model import Robot, load_robot

FPS = 30.0
ROBOT = "tiago_dual"
CAMERAS = ("head", "right_wrist")
OBJECT = "box"
OBJECT_EXTENTS = (0.05, 0.05, 0.10)
TABLE_TOP_Z = 0.75
TABLE_CENTER_XY = (1.05, -0.1)
TABLE_SIZE_XY = (0.8, 1.2)
WALL_X = -1.5  # a wall 0.1 m thick, y in [-2, 2], 2 m tall
POST_XY = (-0.5, 2.5)  # a 5 cm x 5 cm post, 2 m tall (the teleport case sweeps across it)

BASE_START = np.array([-0.55, 0.0, 0.0])
BASE_CONTACT = np.array([0.25, 0.0, 0.0])
# right arm (arm_right_1..7): pre-contact and contact-end postures, torso and left arm stay carried
ARM_PRE = np.array([0.74, 0.0, 1.37, 1.39, -1.45, 0.40, -0.15])
ARM_END = np.array([0.82, 0.10, 1.38, 1.23, -1.49, 0.51, -0.23])
N_CONTACT = 40
APPROACH_ACCEL = 1.9  # rad/s^2 of the fastest approach joint (registry limit 2.0)
DELTA_YAW = 0.5
DELTA_PIVOT = (0.4, -0.3)


def _box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def make_scene() -> trimesh.Trimesh:
    floor = _box((0.0, 0.0, -0.01), (10.0, 10.0, 0.02))
    table = _box((*TABLE_CENTER_XY, TABLE_TOP_Z - 0.02), (*TABLE_SIZE_XY, 0.04))
    wall = _box((WALL_X, 0.0, 1.0), (0.1, 4.0, 2.0))
    post = _box((*POST_XY, 1.0), (0.05, 0.05, 2.0))
    scene = trimesh.util.concatenate([floor, table, wall, post])
    assert isinstance(scene, trimesh.Trimesh)
    return scene


def yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def delta() -> np.ndarray:
    """A pure yaw of DELTA_YAW about the vertical axis through DELTA_PIVOT."""
    px, py = DELTA_PIVOT
    return yaw_pose(px, py, 0.0, 0.0) @ yaw_pose(0.0, 0.0, 0.0, DELTA_YAW) @ yaw_pose(-px, -py, 0.0, 0.0)


def base_of(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])


def arm_joints(robot: Robot, arm_right: np.ndarray) -> np.ndarray:
    q = robot.carried_joints()
    q[robot.arm_joint_indices("right")] = arm_right
    return q


def with_cameras(robot: Robot, traj: Trajectory) -> Trajectory:
    """Camera poses of every frame from pinocchio FK (the planner's path)."""
    data = robot.new_data()
    for cam in CAMERAS:
        traj.cameras[cam] = np.stack(
            [
                camera_pose(robot, data, robot.q(b, q), cam)
                for b, q in zip(traj.base, traj.joints, strict=True)
            ]
        )
    return traj


def make_source(robot: Robot) -> SourceTask:
    """One contact segment: the hand-made right-arm motion at the source base Delta^-1 BASE_CONTACT."""
    data = robot.new_data()
    s = min_jerk(np.linspace(0.0, 1.0, N_CONTACT))
    joints = np.stack([arm_joints(robot, ARM_PRE + si * (ARM_END - ARM_PRE)) for si in s])
    x, y, yaw = BASE_CONTACT
    T_src_base = np.linalg.inv(delta()) @ yaw_pose(x, y, 0.0, yaw)
    b_src = base_of(T_src_base)
    ee = {
        arm: np.stack([ee_pose(robot, data, robot.q(b_src, q), arm) for q in joints])
        for arm in ("right", "left")
    }
    T_obj_src = np.linalg.inv(delta()) @ object_pose_target()
    ci = ContactInput(
        segment_index=1,
        label="touch box",
        object=OBJECT,
        arms=["right"],
        frames=np.arange(90, 90 + N_CONTACT),
        T_world_obj_track=np.repeat(T_obj_src[None], N_CONTACT, axis=0),
        mesh=_box((0.0, 0.0, 0.0), OBJECT_EXTENTS),
        T_world_ee=ee,
        gripper={"right": np.linspace(0.0, 0.6, N_CONTACT), "left": np.zeros(N_CONTACT)},
        joints=joints,
        base=np.repeat(b_src[None], N_CONTACT, axis=0),
    )
    segments = [
        SourceSegment("navigation", 0, 90, "go to table", [], None),
        SourceSegment("contact", 90, 90 + N_CONTACT, "touch box", ["right"], OBJECT),
    ]
    return assemble_source_task(
        ROBOT, FPS, "touch the box", list(robot.joint_names), segments, [ci], {OBJECT: False}
    )


def object_pose_target() -> np.ndarray:
    """The box on the table, in front of the contact-end hand (target world)."""
    return yaw_pose(0.93, -0.2, TABLE_TOP_Z + OBJECT_EXTENTS[2] / 2, 0.0)


def make_trajectory(robot: Robot, source: SourceTask, approach_time_scale: float = 1.0) -> Trajectory:
    """Navigation (frames 0..90), arm approach, contact replay; cameras from pinocchio FK.

    ``approach_time_scale`` > 1 plays the same approach path that many times faster."""
    # navigation: straight along +x, trapezoid 0.4 m/s, 0.4 m/s^2, arms carried, head neutral
    d_nav = float(np.linalg.norm(BASE_CONTACT[:2] - BASE_START[:2]))
    t_nav = trapezoid_duration(d_nav, 0.4, 0.4)
    s_nav = trapezoid_progress(np.arange(round(t_nav * FPS) + 1) / FPS, d_nav, 0.4, 0.4)
    base_nav = BASE_START + s_nav[:, None] * (BASE_CONTACT - BASE_START)
    q_carried = robot.carried_joints()
    joints_nav = np.repeat(q_carried[None], len(s_nav), axis=0)
    # approach: carried -> pre-contact along one progress s(t) (triangular profile, no joint above
    # 1.9 rad/s^2); the fastest joint peaks near 0.6 of its velocity limit
    q_pre = arm_joints(robot, ARM_PRE)
    dq = q_pre - q_carried
    a_s = APPROACH_ACCEL / float(np.max(np.abs(dq)))
    t_app = trapezoid_duration(1.0, 10.0, a_s)
    t = np.arange(1, math.ceil(t_app * FPS / approach_time_scale) + 2) / FPS
    s_app = trapezoid_progress(approach_time_scale * t, 1.0, 10.0, a_s)
    joints_app = q_carried + s_app[:, None] * dq
    base_app = np.repeat(BASE_CONTACT[None], len(s_app), axis=0)
    # contact: the source joints replayed at the relocated base
    contact = source.contacts[0]
    joints_con = contact.joints.copy()
    base_con = np.repeat(BASE_CONTACT[None], N_CONTACT, axis=0)
    n_nav, n_app = len(base_nav), len(base_app)
    n = n_nav + n_app + N_CONTACT
    grip_right = np.concatenate([np.zeros(n_nav + n_app), contact.gripper["right"]])
    contact_mask = np.zeros(n, dtype=bool)
    contact_mask[n_nav + n_app :] = True
    traj = Trajectory(
        robot_id=ROBOT,
        world="test",
        fps=FPS,
        seed=0,
        joint_names=list(robot.joint_names),
        base=np.concatenate([base_nav, base_app, base_con]),
        joints=np.concatenate([joints_nav, joints_app, joints_con]),
        grippers={"right": grip_right, "left": np.zeros(n)},
        objects={OBJECT: np.repeat(object_pose_target()[None], n, axis=0)},
        object_contact={OBJECT: contact_mask},
        cameras={},
        segments=[
            TrajectorySegment("navigation", 0, n_nav, "go to table"),
            TrajectorySegment("approach", n_nav, n_nav + n_app, "approach box", ["right"], OBJECT, 0),
            TrajectorySegment(
                "contact", n_nav + n_app, n, "touch box", ["right"], OBJECT, 0, delta().tolist()
            ),
        ],
    )
    return with_cameras(robot, traj)


HIDDEN = "hidden"
HIDDEN_POSE = yaw_pose(1.35, -0.1, 0.6, 0.0)  # under the table top, in the head camera's view
FOLDED_RIGHT_ARM = np.array([-0.33, 1.41, 2.97, 2.16, -0.03, 1.07, 1.83])  # forearm folded into the torso
TELEPORT_Y = POST_XY[1] + 0.24  # a 0.5 m jump along x here passes the post between two free frames


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot(ROBOT)


@pytest.fixture(scope="module")
def source(robot: Robot) -> SourceTask:
    return make_source(robot)


@pytest.fixture(scope="module")
def valid(robot: Robot, source: SourceTask) -> Trajectory:
    traj = make_trajectory(robot, source)
    traj.objects[HIDDEN] = np.repeat(HIDDEN_POSE[None], traj.n_frames, axis=0)
    traj.object_contact[HIDDEN] = np.zeros(traj.n_frames, dtype=bool)
    return traj


@pytest.fixture(scope="module")
def checker(robot: Robot, source: SourceTask) -> Iterator[TrajectoryChecker]:
    scene = make_scene()
    meshes = {OBJECT: source.objects[OBJECT].mesh, HIDDEN: _box((0.0, 0.0, 0.0), OBJECT_EXTENTS)}
    with TrajectoryChecker(
        robot, scene.vertices, scene.faces, meshes, CheckConfig(min_nav_visible_fraction=0.5)
    ) as ch:
        yield ch


def edited(valid: Trajectory) -> Trajectory:
    return copy.deepcopy(valid)


def failing(report: CheckReport) -> dict[str, int]:
    return {k: v for k, v in report.counts.items() if v}


def pinhole_visible(robot: Robot, T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    mount = robot.camera("head")
    tan_h = math.tan(math.radians(mount.hfov_deg) / 2)
    tan_v = tan_h * mount.height / mount.width
    p = np.einsum("nji,nj->ni", T_world_cam[:, :3, :3], p_world - T_world_cam[:, :3, 3])
    z = p[:, 2]
    return (z > 0) & (np.abs(p[:, 0]) <= tan_h * z) & (np.abs(p[:, 1]) <= tan_v * z)


def test_valid_trajectory_passes(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    report = checker.check(valid, source)
    assert report.ok, report.violations
    assert report.violations == []
    assert set(report.counts) == {
        "robot_scene",
        "self",
        "robot_object",
        "object_scene",
        "joint_limits",
        "velocity",
        "acceleration",
        "base_limits",
        "replay_ee",
        "closed_chain",
        "camera",
        "visibility",
    }
    assert not any(report.counts.values())
    assert report.chain_frames == 0  # one hand acts: no closed chain
    assert report.max_ee_pos_err_m < 1e-4 and report.max_ee_rot_err_deg < 0.01
    # the box's centre seen by the pinhole model in pinocchio's head camera poses: all but the last frames
    nav = valid.segments[0]
    seen = pinhole_visible(robot, valid.cameras["head"][nav.start : nav.end], object_pose_target()[:3, 3])
    assert seen.sum() == 80 and not seen[-11:].any()  # close to the table it drops below the image
    assert report.nav_visible_fraction == pytest.approx(80 / 91, abs=1e-12)
    assert report.nav_visibility == {"go to table": pytest.approx(80 / 91, abs=1e-12)}
    # every frame plus the dense states: 1.3 cm base steps -> 2 states per step while cruising
    assert report.checked_states > valid.n_frames + 40
    doc = json.loads(json.dumps(report.to_json()))
    assert doc["ok"] is True and doc["checked_states"] == report.checked_states


def test_base_in_wall_fails_at_exactly_those_frames(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    traj.base[5:9] = (WALL_X, 0.0, 0.0)
    with_cameras(robot, traj)
    report = checker.check(traj, source)
    assert not report.ok
    assert report.frames["robot_scene"] == [5, 6, 7, 8]
    assert set(report.dense_between["robot_scene"]) <= {4, 8}  # entering and leaving the wall
    assert any(
        m.startswith("frame 5: robot link base_link penetrates the scene by ") for m in report.violations
    )
    assert report.counts["self"] == report.counts["replay_ee"] == report.counts["camera"] == 0


def test_joint_beyond_limit(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    j = robot.joint_index("arm_right_4_joint")
    traj.joints[100, j] = robot.upper_limits[j] + 0.05  # pinocchio reads the same URDF limit
    with_cameras(robot, traj)
    report = checker.check(traj, source)
    assert report.frames["joint_limits"] == [100]
    assert f"joint arm_right_4_joint = {robot.upper_limits[j] + 0.05:.4f}" in " ".join(report.violations)


def test_twice_too_fast_arm_motion_fails_velocity(
    robot: Robot, source: SourceTask, checker: TrajectoryChecker
) -> None:
    slow = make_trajectory(robot, source)
    fast = make_trajectory(robot, source, approach_time_scale=2.0)
    ratio_slow = np.abs(np.diff(slow.joints, axis=0)) * FPS / robot.velocity_limits
    ratio_fast = np.abs(np.diff(fast.joints, axis=0)) * FPS / robot.velocity_limits
    assert 0.55 < ratio_slow.max() < 0.65 and ratio_fast.max() > 1.1
    assert checker.check(slow, source).ok
    report = checker.check(fast, source)
    app = fast.segments[1]
    expected = np.flatnonzero((ratio_fast > 1.05).any(axis=1)).tolist()
    assert expected and all(app.start - 1 <= i < app.end for i in expected)
    assert report.frames["velocity"] == expected
    assert report.counts["acceleration"] > 0  # four times the acceleration too
    assert report.counts["robot_scene"] == report.counts["replay_ee"] == 0


def test_folded_arm_fails_self_collision(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    traj.joints[10:13, robot.arm_joint_indices("right")] = FOLDED_RIGHT_ARM
    with_cameras(robot, traj)
    pinocchio = SelfCollisionChecker(robot)
    for i in range(10, 13):
        q = robot.q(traj.base[i], traj.joints[i])
        assert pinocchio.in_collision(q)
        assert ("torso_lift_link", "arm_right_5_link") in pinocchio.colliding_pairs(q)
    assert not pinocchio.in_collision(robot.q(valid.base[10], valid.joints[10]))
    report = checker.check(traj, source)
    assert report.frames["self"] == [10, 11, 12]
    assert any(
        m.startswith("frame 10: robot links ") and "arm_right_5_link" in m and "torso" in m
        for m in report.violations
    )


def test_object_inside_table_fails_unless_in_contact(
    source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    traj.objects[OBJECT][3:7, 2, 3] -= 0.03  # 3 cm of the box below the table top
    report = checker.check(traj, source)
    assert report.frames["object_scene"] == [3, 4, 5, 6]
    assert failing(report) == {"object_scene": 4}
    assert "frame 3: object box penetrates the scene by 3.0 cm" in report.violations
    traj.object_contact[OBJECT][3:7] = True
    assert checker.check(traj, source).ok


def test_replay_joint_offset_fails_replay_ee(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    seg = traj.segments[2]
    i = seg.start + 10
    traj.joints[i, robot.joint_index("arm_right_2_joint")] += 0.05
    with_cameras(robot, traj)
    target = delta() @ source.contacts[0].T_world_ee["right"][10]
    actual = ee_pose(robot, robot.new_data(), robot.q(traj.base[i], traj.joints[i]), "right")
    err = float(np.linalg.norm(actual[:3, 3] - target[:3, 3]))
    assert err > 0.01
    report = checker.check(traj, source)
    assert report.frames["replay_ee"] == [i]
    assert report.max_ee_pos_err_m == pytest.approx(err, abs=1e-5)
    assert report.counts["robot_scene"] == report.counts["camera"] == 0


def test_stale_camera_pose_fails_camera(
    source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    assert np.linalg.norm(traj.base[45, :2] - traj.base[44, :2]) > 0.013  # cruising at 0.4 m/s
    traj.cameras["head"][45] = traj.cameras["head"][44]
    report = checker.check(traj, source)
    assert failing(report) == {"camera": 1}
    assert report.frames["camera"] == [45]


def _standing(robot: Robot, valid: Trajectory, bases: np.ndarray) -> Trajectory:
    n = len(bases)
    traj = Trajectory(
        robot_id=ROBOT,
        world="test",
        fps=FPS,
        seed=0,
        joint_names=list(robot.joint_names),
        base=np.asarray(bases, dtype=float),
        joints=np.repeat(robot.carried_joints()[None], n, axis=0),
        grippers={"right": np.zeros(n), "left": np.zeros(n)},
        objects={name: np.repeat(T[:1], n, axis=0) for name, T in valid.objects.items()},
        object_contact={name: np.zeros(n, dtype=bool) for name in valid.objects},
        cameras={},
        segments=[TrajectorySegment("navigation", 0, n, "wander")],
    )
    return with_cameras(robot, traj)


def test_teleport_fails_base_limits_and_dense_check_finds_the_post(
    robot: Robot,
    source: SourceTask,
    valid: Trajectory,
    checker: TrajectoryChecker,
) -> None:
    x0 = POST_XY[0] - 0.25
    bases = np.array([(x0, TELEPORT_Y, 0.0)] * 3 + [(x0 + 0.5, TELEPORT_Y, 0.0)] * 3)
    report = checker.check(_standing(robot, valid, bases), source)
    # 5 m/s over the jump (frame 2 -> 3), +-50 m/s^2 at frames 2 and 3
    assert report.frames["base_limits"] == [2, 3]
    assert report.frames["robot_scene"] == []  # both ends are free ...
    assert report.dense_between["robot_scene"] == [2]  # ... the robot sweeps through the post between them
    assert report.checked_states == 6 + 49  # 0.5 m in 1 cm steps
    assert report.nav_visible_fraction is None  # no contact follows: no target to keep in view
    # the same jump 1.5 m away from the post only breaks the base limits
    far = checker.check(_standing(robot, valid, bases + (0.0, 1.5, 0.0)), source)
    assert failing(far) == {"base_limits": 2}


def test_navigation_visibility(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    # the target under the table top is inside the image on every navigation frame but occluded
    nav = valid.segments[0]
    assert pinhole_visible(robot, valid.cameras["head"][nav.start : nav.end], HIDDEN_POSE[:3, 3]).all()
    report = checker.check(valid, source, visibility_target={"go to table": HIDDEN})
    assert report.nav_visible_fraction == 0.0
    assert failing(report) == {"visibility": 1}
    # head panned fully left: the box leaves the image
    traj = edited(valid)
    traj.joints[nav.start : nav.end, robot.joint_index("head_1_joint")] = robot.upper_limits[
        robot.joint_index("head_1_joint")
    ]
    with_cameras(robot, traj)
    report = checker.check(traj, source)
    assert report.nav_visibility["go to table"] == 0.0
    assert report.counts["visibility"] == 1


def test_bad_input_is_a_typed_error(
    robot: Robot, source: SourceTask, valid: Trajectory, checker: TrajectoryChecker
) -> None:
    traj = edited(valid)
    traj.robot_id = "tiago"
    with pytest.raises(TrajectoryCheckError, match="robot 'tiago'"):
        checker.check(traj, source)
    traj = edited(valid)
    traj.objects["ghost"] = traj.objects[OBJECT]
    traj.object_contact["ghost"] = traj.object_contact[OBJECT]
    with pytest.raises(TrajectoryCheckError, match="ghost"):
        checker.check(traj, source)
    with pytest.raises(TrajectoryCheckError, match="visibility target"):
        checker.check(valid, source, visibility_target={"go to table": "ghost"})
    with pytest.raises(TrajectoryCheckError, match="penetration_tol_m"):
        CheckConfig(penetration_tol_m=0.0)


def test_pose_math() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_xyzw_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    for k in range(5):
        back = matrix_to_quat_xyzw(R[k])
        assert np.allclose(back, q[k] * np.sign(back @ q[k]), atol=1e-12)
    # a 1e-6 rad rotation and a 1 mm shift are resolved exactly
    A = np.eye(4)
    B = yaw_pose(0.001, 0.0, 0.0, 1e-6)
    pos, rot = pose_distance(A[None], B[None])
    assert pos[0] == pytest.approx(0.001, abs=1e-15)
    assert rot[0] == pytest.approx(math.degrees(1e-6), rel=1e-9)


def test_dense_substeps() -> None:
    base = np.array([[0.0, 0.0, 3.1], [0.05, 0.0, -3.1], [0.05, 0.0, -3.1]])
    joints = np.array([[0.0, 0.0], [0.0, 0.1], [0.001, 0.1]])
    # frame 0 -> 1: 5 cm (5 steps of 1 cm), yaw wraps by 0.083 rad (5 steps), joint 0.1 rad (5 steps)
    assert dense_substeps(base, joints, 0.02, 0.01).tolist() == [5, 1]
    s, b, q = interpolate_states(base[0], base[1], joints[0], joints[1], 4)
    assert s.tolist() == [0.25, 0.5, 0.75]
    assert np.allclose(b[:, 2], 3.1 + s * (2 * math.pi - 6.2))  # the short way, across +-pi
    assert np.allclose(q[:, 1], [0.025, 0.05, 0.075])
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.02], [0, 0, 0.5]], dtype=float)
    F = np.array([[0, 1, 2], [0, 1, 3]])
    assert floor_faces(V, F, 0.03).tolist() == [True, False]
