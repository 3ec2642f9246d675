"""Corrective State Expansion in the planner, on a synthetic world (paper appendix "Corrective State
Expansion"): every expanded trajectory passes the independent checker, and each expansion does what the
paper says, measured against the same seed planned without it (the CSE draws come from their own stream,
so the plain planner's choices -- the parked base above all -- are the same with and without it).

The world: a 10 m floor, a 0.8 x 1.2 m table (top at 0.75 m), a wall. The source task (10 fps): TIAGo++
lowers its right hand from 24 cm above a box on the table to 4 cm above it, dips 1.5 cm while its
gripper half closes and opens (the replayed window), and lifts it back; joints by IK of those hand
poses at the source base.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
import trimesh

from services.expansion.config import (
    ApproachCycloidConfig,
    ArmDriftConfig,
    CSEConfig,
    NavStartConeConfig,
    ObjectStateConfig,
)
from services.expansion.robot_state import graduated_arm_sigmas
from services.geometry.motion import min_jerk
from services.geometry.transforms import base_matrix, invert, pose_error, wrap_angle, yaw_pose
from services.planning.checker import TrajectoryChecker
from services.planning.planner import PlannerConfig, PlanningWorld, TrajectoryPlanner, build_planning_world
from services.planning.source_task import ContactInput, SourceSegment, SourceTask, assemble_source_task
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.robots.ik import IKConfig, solve_ik
from services.robots.kinematics import ee_pose
from services.robots.model import Robot, load_robot
from services.spec import CSESpec, ObjectStateExpansionSpec, PlanningSpec, Range

FPS = 10.0
TABLE_TOP_Z = 0.75
BOX = (0.05, 0.05, 0.10)
T_BOX_SRC = yaw_pose(0.93, -0.2, TABLE_TOP_Z + BOX[2] / 2 + 0.002, 0.0)
BASE_SRC = np.array([0.25, 0.0, 0.0])
ARM_TOUCH = np.array([0.82, 0.10, 1.38, 1.23, -1.49, 0.51, -0.23])  # right hand just above the box top
PLACEMENT = yaw_pose(0.98, -0.1, TABLE_TOP_Z + BOX[2] / 2 + 0.002, 0.0)
START = np.array([-0.8, 0.6, 0.0])
SEED = 0

Plan = Callable[..., Trajectory]  # plan(cse, seed=SEED, fresh=False): one trajectory, cached per (cse, seed)

OFF = None
ALL = CSEConfig()
ZERO = CSEConfig(
    ObjectStateConfig(probability=0.0),
    NavStartConeConfig(probability=0.0),
    ArmDriftConfig(probability=0.0),
    ApproachCycloidConfig(probability=0.0),
)
ONLY_OBJECT = CSEConfig(ObjectStateConfig(), None, None, None)
ONLY_OBJECT_BASE = CSEConfig(
    ObjectStateConfig(frame="base", x_range_m=(-0.06, -0.03), y_range_m=(0.0, 0.0), yaw_range_rad=(0.0, 0.0)),
    None,
    None,
    None,
)
ONLY_NAV = CSEConfig(None, NavStartConeConfig(), None, None)
ONLY_DRIFT = CSEConfig(None, None, ArmDriftConfig(), None)
ONLY_CYCLOID = CSEConfig(None, None, None, ApproachCycloidConfig())


def _box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def make_scene() -> trimesh.Trimesh:
    parts = [
        _box((0.0, 0.0, -0.01), (10.0, 10.0, 0.02)),
        _box((1.05, -0.1, TABLE_TOP_Z - 0.02), (0.8, 1.2, 0.04)),
        _box((-1.5, 0.0, 1.0), (0.1, 4.0, 2.0)),
    ]
    scene = trimesh.util.concatenate(parts)
    assert isinstance(scene, trimesh.Trimesh)
    return scene


def make_source(robot: Robot) -> SourceTask:
    data = robot.new_data()
    q_touch = robot.carried_joints()
    q_touch[robot.arm_joint_indices("right")] = ARM_TOUCH
    hover = ee_pose(robot, data, robot.q(BASE_SRC, q_touch), "right")
    hover[2, 3] += 0.04
    far, low = hover.copy(), hover.copy()
    far[2, 3] += 0.20
    low[2, 3] -= 0.015
    s_long, s_short = min_jerk(np.linspace(0, 1, 15)), min_jerk(np.linspace(0, 1, 5))
    p_far, p_hover, p_low = far[:3, 3], hover[:3, 3], low[:3, 3]
    pos = np.concatenate(
        [
            p_far + s_long[:, None] * (p_hover - p_far),
            p_hover + s_short[:, None] * (p_low - p_hover),
            p_low + s_short[:, None] * (p_hover - p_low),
            p_hover + s_long[:, None] * (p_far - p_hover),
        ]
    )
    n = len(pos)
    T_ee = np.repeat(hover[None], n, axis=0)
    T_ee[:, :3, 3] = pos
    gripper = np.zeros(n)
    gripper[17:22] = 0.3  # half closed at the bottom of the dip: changes the gripper, carries nothing
    ik = IKConfig(max_iters=200, pos_tol_m=1e-5, rot_tol_rad=1e-4, use_torso=False, n_random_seeds=0)
    joints = np.empty((n, robot.n_joints))
    q = robot.q(BASE_SRC, q_touch)
    for i in range(n):
        res = solve_ik(robot, data, {"right": T_ee[i]}, q, ik)
        assert res.success, f"source frame {i}: IK missed by {res.worst_pos_err_m * 1e3:.2f} mm"
        q = res.q
        joints[i] = robot.split(q)[1]
    ee = {
        a: np.stack([ee_pose(robot, data, robot.q(BASE_SRC, j), a) for j in joints])
        for a in ("right", "left")
    }
    contact = ContactInput(
        segment_index=1,
        label="touch box",
        object="box",
        arms=["right"],
        frames=np.arange(60, 60 + n),
        T_world_obj_track=np.repeat(T_BOX_SRC[None], n, axis=0),
        mesh=_box((0.0, 0.0, 0.0), BOX),
        T_world_ee=ee,
        gripper={"right": gripper, "left": np.zeros(n)},
        joints=joints,
        base=np.repeat(BASE_SRC[None], n, axis=0),
    )
    segments = [
        SourceSegment("navigation", 0, 60, "go to table", [], None),
        SourceSegment("contact", 60, 60 + n, "touch box", ["right"], "box"),
    ]
    return assemble_source_task(
        robot.id, FPS, "touch the box", list(robot.joint_names), segments, [contact], {"box": False}
    )


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("tiago_dual")


@pytest.fixture(scope="module")
def source(robot: Robot) -> SourceTask:
    return make_source(robot)


@pytest.fixture(scope="module")
def scene() -> trimesh.Trimesh:
    return make_scene()


@pytest.fixture(scope="module")
def world(robot: Robot, scene: trimesh.Trimesh) -> PlanningWorld:
    return build_planning_world("synthetic", scene, robot)


@pytest.fixture(scope="module")
def plan(robot: Robot, source: SourceTask, world: PlanningWorld) -> Plan:
    cache: dict[tuple[int, int], Trajectory] = {}

    def run(cse: CSEConfig | None, seed: int = SEED, fresh: bool = False) -> Trajectory:
        key = (id(cse), seed)
        if fresh or key not in cache:
            res = TrajectoryPlanner(robot, world, source, PlannerConfig(cse=cse)).plan(
                {0: PLACEMENT}, START, seed
            )
            assert isinstance(res, Trajectory), res
            if fresh:
                return res
            cache[key] = res
        return cache[key]

    return run


def _segment(traj: Trajectory, kind: str) -> TrajectorySegment:
    [seg] = [s for s in traj.segments if s.kind == kind]
    return seg


def _same_arrays(a: Trajectory, b: Trajectory) -> None:
    assert a.n_frames == b.n_frames
    np.testing.assert_array_equal(a.base, b.base)
    np.testing.assert_array_equal(a.joints, b.joints)
    for name in a.objects:
        np.testing.assert_array_equal(a.objects[name], b.objects[name])
    for arm in a.grippers:
        np.testing.assert_array_equal(a.grippers[arm], b.grippers[arm])
    assert [(s.kind, s.start, s.end, s.T_delta) for s in a.segments] == [
        (s.kind, s.start, s.end, s.T_delta) for s in b.segments
    ]


def test_expanded_trajectory_passes_the_independent_checker(
    plan: Plan, robot: Robot, source: SourceTask, scene: trimesh.Trimesh
) -> None:
    traj = plan(ALL)
    cse = traj.feasibility["cse"]
    assert cse["applied"] == ["object_state", "nav_start_cone", "arm_drift", "approach_cycloid"], cse
    assert traj.feasibility["expansion_type"] == "object_state+robot_state"
    assert [s.kind for s in traj.segments] == ["navigation", "approach", "contact", "retreat"]
    with TrajectoryChecker(
        robot, scene.vertices, scene.faces, {n: o.mesh for n, o in source.objects.items()}
    ) as checker:
        report = checker.check(Trajectory.from_bytes(traj.to_bytes()), source)
    assert report.ok, report.violations
    # the checker's replay targets are T_delta @ T_ee_src: T_delta carries the perturbation, so the
    # replayed hand follows the moved box (<= 2 mm), not where the box was placed
    assert report.max_ee_pos_err_m <= 0.002
    contact = _segment(traj, "contact")
    T_box = traj.objects["box"][contact.start]
    np.testing.assert_allclose(
        np.asarray(contact.T_delta) @ source.contacts[0].T_world_obj[0], T_box, atol=1e-6
    )
    assert np.linalg.norm(T_box[:2, 3] - PLACEMENT[:2, 3]) > 1e-3
    off = plan(OFF)
    assert off.feasibility["expansion_type"] == "none" and "cse" not in off.feasibility


def test_object_state_expansion_moves_the_object_relative_to_the_parked_base(plan: Plan) -> None:
    cfg = ONLY_OBJECT.object_state
    assert cfg is not None
    off, on = plan(OFF), plan(ONLY_OBJECT)
    assert on.feasibility["cse"]["applied"] == ["object_state"]
    c_off, c_on = _segment(off, "contact"), _segment(on, "contact")
    # same parked base (the perturbation comes after the base is parked) ...
    np.testing.assert_allclose(on.base[c_on.start], off.base[c_off.start], atol=1e-12)
    np.testing.assert_array_equal(
        on.base[: _segment(on, "navigation").end], off.base[: _segment(off, "navigation").end]
    )
    # ... and the box stood at its perturbed pose from frame 0 on (it never jumps)
    T_on, T_off = on.objects["box"], off.objects["box"]
    np.testing.assert_allclose(T_on[: c_on.start], np.repeat(T_on[:1], c_on.start, axis=0), atol=1e-12)
    dp = T_on[0, :3, 3] - T_off[0, :3, 3]  # world frame; the pivot is the box itself, so this is (dx, dy, dz)
    dyaw = float(
        wrap_angle(math.atan2(T_on[0, 1, 0], T_on[0, 0, 0]) - math.atan2(T_off[0, 1, 0], T_off[0, 0, 0]))
    )
    assert cfg.x_range_m[0] <= dp[0] <= cfg.x_range_m[1] and cfg.y_range_m[0] <= dp[1] <= cfg.y_range_m[1]
    assert abs(dp[2]) < 1e-9 and cfg.yaw_range_rad[0] <= dyaw <= cfg.yaw_range_rad[1]
    assert np.hypot(dp[0], dp[1]) > 1e-3
    # relative to the parked base the box moved by the same offset, rotated into the base frame
    T_base = base_matrix(on.base[c_on.start])
    p_base_on = (invert(T_base) @ T_on[c_on.start])[:3, 3]
    p_base_off = (invert(T_base) @ T_off[c_off.start])[:3, 3]
    np.testing.assert_allclose(p_base_on - p_base_off, T_base[:3, :3].T @ dp, atol=1e-9)
    [event] = on.feasibility["cse"]["events"]
    np.testing.assert_allclose(event["object_offset"], dp, atol=1e-5)


def test_object_state_offsets_in_the_base_frame(plan: Plan) -> None:
    off, on = plan(OFF), plan(ONLY_OBJECT_BASE)
    assert on.feasibility["cse"]["applied"] == ["object_state"]
    c_off, c_on = _segment(off, "contact"), _segment(on, "contact")
    T_base = base_matrix(on.base[c_on.start])
    d_base = T_base[:3, :3].T @ (on.objects["box"][0, :3, 3] - off.objects["box"][0, :3, 3])
    assert -0.06 <= d_base[0] <= -0.03 and abs(d_base[1]) < 1e-9  # toward the robot, not sideways
    np.testing.assert_allclose(on.objects["box"][0, :3, :3], off.objects["box"][0, :3, :3], atol=1e-12)
    assert c_on.start > 0 and c_off.start > 0


def test_nav_start_cone_start_lies_in_the_cone_and_the_drive_is_straight(plan: Plan) -> None:
    cfg = ONLY_NAV.nav_start_cone
    assert cfg is not None
    off, on = plan(OFF), plan(ONLY_NAV)
    assert on.feasibility["cse"]["applied"] == ["nav_start_cone"]
    n_off, n_on = _segment(off, "navigation"), _segment(on, "navigation")
    b_end = off.base[n_off.end - 1]  # the planned endpoint (the same candidate is chosen without CSE)
    p_s = on.base[0, :2]
    v = p_s - b_end[:2]
    back = -np.array([math.cos(b_end[2]), math.sin(b_end[2])])
    assert np.linalg.norm(v) <= cfg.radius_m + 1e-9
    assert math.acos(float(np.clip(v @ back / np.linalg.norm(v), -1, 1))) <= cfg.half_angle_rad + 1e-9
    # co-rotation: the object-relative endpoint pose is the planned one
    T_obj_off, T_obj_on = off.objects["box"][0], on.objects["box"][0]
    b_end_on = on.base[n_on.end - 1]
    np.testing.assert_allclose(
        invert(T_obj_on) @ base_matrix(b_end_on), invert(T_obj_off) @ base_matrix(b_end), atol=1e-6
    )
    np.testing.assert_allclose(T_obj_on[:3, 3], T_obj_off[:3, 3], atol=1e-12)  # turned about itself
    # every navigation frame on the segment p_s -> rotated endpoint, moving monotonically, heading along it
    xy = on.base[n_on.start : n_on.end, :2]
    d = b_end_on[:2] - p_s
    u = d / np.linalg.norm(d)
    rel = xy - p_s
    assert np.max(np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])) < 1e-6
    s = rel @ u
    assert np.all(np.diff(s) >= -1e-9) and s[-1] == pytest.approx(np.linalg.norm(d), abs=1e-6)
    moving = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6
    heading = math.atan2(u[1], u[0])
    assert np.max(np.abs(wrap_angle(on.base[n_on.start : n_on.end - 1][moving, 2] - heading))) < 1e-6
    assert abs(float(wrap_angle(b_end_on[2] - heading))) < 1e-6


def test_arm_drift_shows_in_the_navigation_joints_and_recovers(plan: Plan, robot: Robot) -> None:
    cfg = ONLY_DRIFT.arm_drift
    assert cfg is not None
    off, on = plan(OFF), plan(ONLY_DRIFT)
    assert on.feasibility["cse"]["applied"] == ["arm_drift"], on.feasibility["cse"]
    nav = _segment(on, "navigation")
    np.testing.assert_array_equal(on.base[: nav.end], off.base[: nav.end])  # the base path is the plain one
    carried = robot.navigation_joints()  # the posture the arms drive in
    for arm in robot.spec.arms:
        idx = robot.arm_joint_indices(arm)
        dev = on.joints[nav.start : nav.end][:, idx] - carried[idx]
        bound = np.minimum(cfg.max_rad, cfg.n_sigma_bound * graduated_arm_sigmas(cfg.sigma_rad, len(idx)))
        assert np.all(np.abs(dev) <= bound + 1e-12), (arm, np.abs(dev).max(axis=0), bound)
        assert np.abs(dev).max() > 1e-3, f"no visible drift on the {arm} arm"
        np.testing.assert_array_equal(on.joints[nav.end - 1, idx], carried[idx])  # recovered exactly
        np.testing.assert_array_equal(
            off.joints[nav.start : nav.end][:, idx], np.broadcast_to(carried[idx], dev.shape)
        )
    [event] = on.feasibility["cse"]["events"]
    f0, f1 = event["inject_frame"], event["recovered_frame"]
    assert nav.start <= f0 < event["peak_frame"] < f1 < nav.end
    arm_idx = [i for a in robot.spec.arms for i in robot.arm_joint_indices(a)]
    moving = np.abs(on.joints[:, arm_idx] - carried[arm_idx]).max(axis=1) > 0
    assert not moving[: f0 + 1].any() and not moving[f1 : nav.end].any() and moving[event["peak_frame"]]


def test_cycloid_approach_ends_exactly_at_the_contact_start_pose(
    plan: Plan, robot: Robot, source: SourceTask
) -> None:
    cfg = ONLY_CYCLOID.approach_cycloid
    assert cfg is not None
    on = plan(ONLY_CYCLOID)
    assert on.feasibility["cse"]["applied"] == ["approach_cycloid"]
    app, con = _segment(on, "approach"), _segment(on, "contact")
    np.testing.assert_array_equal(on.joints[app.end - 1], on.joints[con.start])
    data = robot.new_data()
    ee = np.stack(
        [ee_pose(robot, data, robot.q(on.base[i], on.joints[i]), "right") for i in range(app.start, app.end)]
    )
    target = np.asarray(con.T_delta) @ source.contacts[0].T_world_ee["right"][con.source_start]
    dp, dr = pose_error(ee[-1], target)
    assert float(dp) <= 0.002 and float(dr) <= math.radians(1.0)
    # the last frames are the cone-cycloid: inside the cone behind the target, no farther than its radius
    [event] = on.feasibility["cse"]["events"]
    tail = ee[-event["frames"] :, :3, 3] - ee[-1, :3, 3]
    axis = -(ee[-1, :3, :3] @ np.asarray(robot.spec.arms["right"].approach_axis))
    dist = np.linalg.norm(tail, axis=1)
    assert dist[0] == pytest.approx(event["start_distance_m"]["right"], abs=1e-4)
    assert cfg.start_distance_m[0] - 1e-9 <= dist[0] <= cfg.start_distance_m[1] + 1e-9
    inside = dist[:-1] > 1e-4
    cos = (tail[:-1][inside] @ axis) / dist[:-1][inside]
    assert np.all(cos >= math.cos(cfg.half_angle_rad) - 1e-6)
    assert np.all(np.diff(dist) <= 1e-9)  # closes in on the target all the way (min-jerk progress)


def test_probability_zero_is_plain_planning(plan: Plan) -> None:
    zero = plan(ZERO)
    _same_arrays(zero, plan(OFF))
    assert zero.feasibility["cse"]["applied"] == [] and zero.feasibility["expansion_type"] == "none"


def test_same_seed_same_trajectory(plan: Plan) -> None:
    a, b = plan(ALL), plan(ALL, fresh=True)
    _same_arrays(a, b)
    assert a.feasibility["cse"]["events"] == b.feasibility["cse"]["events"]
    other = plan(ALL, seed=SEED + 1)
    assert not np.array_equal(other.base[0], a.base[0])  # another seed draws another start


def test_spec_maps_onto_the_planner_config() -> None:
    cfg = PlannerConfig.from_spec(PlanningSpec(), CSESpec())
    assert cfg.cse is not None and cfg.cse.object_state is not None
    assert cfg.cse.object_state.yaw_range_rad == pytest.approx((math.radians(-10.0), math.radians(10.0)))
    assert cfg.cse.nav_start_cone is not None and cfg.cse.nav_start_cone.half_angle_rad == pytest.approx(
        math.radians(30.0)
    )
    assert PlannerConfig.from_spec(PlanningSpec(), CSESpec(enabled=False)).cse is None
    assert PlannerConfig.from_spec(PlanningSpec()).cse is None
    spec = CSESpec(
        object_state_expansion=ObjectStateExpansionSpec(enabled=False, x_range_m=Range(min=-0.2, max=0.1))
    )
    mapped = PlannerConfig.from_spec(PlanningSpec(), spec).cse
    assert mapped is not None and mapped.object_state is None and mapped.arm_drift is not None
    ose = PlannerConfig.from_spec(
        PlanningSpec(),
        CSESpec(object_state_expansion=ObjectStateExpansionSpec(x_range_m=Range(min=-0.2, max=0.1))),
    ).cse
    assert ose is not None and ose.object_state is not None and ose.object_state.x_range_m == (-0.2, 0.1)
    assert dataclasses.replace(ose.object_state, frame="base").frame == "base"
