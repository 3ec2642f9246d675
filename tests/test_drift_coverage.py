"""Drift coverage (issue 25): the covered-sample tests against hand-made state sets with known answers, the
states read off a trajectory, the nominals recovered from recorded expansions, and the figures telling a
clustered dataset from a spread one."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from services.expansion.drift_coverage import (
    CoverageConfig,
    arm_indices,
    contact_states,
    covered_boxes,
    covered_marginals,
    covered_near,
    drift_coverage,
    drive_coordinates,
    navigation_samples,
    summary,
)
from services.expansion.geometry import rotate_base_about
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.robots.model import Robot, load_robot

P_OBJ = np.array([0.6, 0.1])
YAW_OBJ = 0.3


@cache
def _robot() -> Robot:
    return load_robot("tiago_dual")


def _pose(x: float, y: float, yaw: float, z: float = 0.8) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, z]
    return T


def _traj(
    end: tuple[float, float, float] = (0.0, 0.0, 0.0),
    obj: tuple[float, float, float] = (*P_OBJ, YAW_OBJ),
    arm_offset: np.ndarray | None = None,
    events: list[dict] | None = None,
) -> Trajectory:
    """Drive 1 m straight into ``end`` (30 frames), move the right arm for 10 frames, grasp for 10."""
    robot = _robot()
    n_nav, n_app, n_con = 30, 10, 10
    n = n_nav + n_app + n_con
    e = np.asarray(end)
    d = np.array([math.cos(e[2]), math.sin(e[2])])
    base = np.tile(e, (n, 1))
    base[:n_nav, :2] = e[:2] - np.linspace(1.0, 0.0, n_nav)[:, None] * d[None]
    q_nav = robot.navigation_joints()
    joints = np.tile(q_nav, (n, 1))
    if arm_offset is not None:
        joints[:n_nav, arm_indices(robot)] += arm_offset
    right = robot.arm_joint_indices("right")
    ramp = np.linspace(0.0, 0.3, n_app + 1)
    joints[n_nav : n_nav + n_app + 1, right[1]] += ramp
    joints[n_nav + n_app + 1 :, right[1]] += 0.3
    segs = [
        TrajectorySegment("navigation", 0, n_nav, "nav"),
        TrajectorySegment(
            "approach", n_nav, n_nav + n_app, "approach", arms=["right"], object="can", contact=0
        ),
        TrajectorySegment("contact", n_nav + n_app, n, "grasp", arms=["right"], object="can", contact=0),
    ]
    return Trajectory(
        robot_id=robot.id,
        world="w",
        fps=30.0,
        seed=0,
        joint_names=list(robot.joint_names),
        base=base,
        joints=joints,
        grippers={"right": np.zeros(n)},
        objects={"can": np.tile(_pose(*obj), (n, 1, 1))},
        object_contact={"can": np.zeros(n, dtype=bool)},
        cameras={},
        segments=segs,
        feasibility={"cse": {"events": events or []}},
    )


def test_covered_boxes_is_exactly_the_tolerance_box_yaw_wrapped() -> None:
    g = np.linspace(-0.06, 0.06, 13)
    samples = np.array([[x, y, a] for x in g for y in g for a in np.radians([-8.0, -4.0, 0.0, 4.0, 8.0])])
    state = np.array([[0.0, 0.0, 0.0]])
    got = covered_boxes(samples, state, (0.03, 0.03, math.radians(5.0)))
    inside = (np.abs(samples[:, 0]) <= 0.03 + 1e-12) & (np.abs(samples[:, 1]) <= 0.03 + 1e-12)
    inside &= np.abs(samples[:, 2]) <= math.radians(5.0)
    np.testing.assert_array_equal(got, inside)
    assert got.sum() == 7 * 7 * 3
    # yaw wraps: a state at +179 deg covers a sample at -179 deg
    wrapped = covered_boxes(
        np.array([[0.0, 0.0, math.radians(-179.0)]]), np.array([[0, 0, math.radians(179.0)]]), (1, 1, 0.1)
    )
    assert wrapped.all()
    assert not covered_boxes(samples, np.zeros((0, 3)), (1.0, 1.0, 1.0)).any()


def test_evenly_spread_states_reach_the_expected_fraction() -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(-1.0, 1.0, (20000, 1))
    # 1-D: states every 0.1 rad cover everything within 0.05; every 0.2 rad half of it
    assert covered_marginals(u, np.arange(-1.0, 1.01, 0.1)[:, None], 0.05).mean() == pytest.approx(1.0)
    assert covered_marginals(u, np.arange(-0.9, 1.0, 0.2)[:, None], 0.05).mean() == pytest.approx(
        0.5, abs=0.02
    )
    # 2-D: a square grid of spacing 2r covers pi/4 of the plane within r
    xy = rng.uniform(-1.0, 1.0, (20000, 2))
    g = np.arange(-1.0, 1.01, 0.1)
    grid = np.array([[a, b] for a in g for b in g])
    assert covered_near(xy, grid, 0.05).mean() == pytest.approx(math.pi / 4, abs=0.02)
    # one state covers exactly the samples within the radius
    np.testing.assert_array_equal(covered_near(xy, np.zeros((1, 2)), 0.3), np.linalg.norm(xy, axis=1) <= 0.3)


def test_navigation_samples_lie_on_the_drive_within_the_distances() -> None:
    cfg = CoverageConfig(nav_lateral_sigma_m=0.0, n_samples=500)
    end, direction = np.array([-0.6, -0.1]), np.array([1.0, 0.0])
    smp, track = navigation_samples(end[None], direction[None], cfg, np.random.default_rng(1))
    r = np.linalg.norm(smp, axis=1)
    assert r.min() >= 0.3 - 2e-3 and r.max() <= 1.5 + 2e-3
    np.testing.assert_allclose(smp[:, 1], -0.1, atol=1e-9)  # on the line, behind the end
    assert (smp[:, 0] <= end[0] + 1e-3).all()
    assert r.max() > 1.45  # the whole distance range, the line extended behind the drive's start
    # the samples in the drive's own coordinates: behind its end, on it
    np.testing.assert_allclose(drive_coordinates(smp, end, direction), track, atol=1e-9)
    np.testing.assert_allclose(track[:, 1], 0.0, atol=1e-12)
    side = CoverageConfig(n_samples=500)
    smp, track = navigation_samples(end[None], direction[None], side, np.random.default_rng(2))
    np.testing.assert_allclose(smp[:, 1] - end[1], track[:, 1], atol=1e-9)  # +y is left of a +x drive
    # a drive whose line never comes within range gives no samples
    far, _ = navigation_samples(np.array([[0.0, 5.0]]), direction[None], cfg, np.random.default_rng(1))
    assert len(far) == 0


def test_contact_states_read_the_trajectory() -> None:
    st = contact_states(_traj(), _robot())[0]
    np.testing.assert_allclose(st.manip, [*P_OBJ, YAW_OBJ], atol=1e-12)  # base at the origin, yaw 0
    np.testing.assert_allclose(st.drive_end, -P_OBJ, atol=1e-12)
    np.testing.assert_allclose(st.drive_dir, [1.0, 0.0], atol=1e-12)
    assert st.nav_xy.shape == (30, 2) and st.nav_joints.shape == (30, len(arm_indices(_robot())))
    # the approach ends at the pre-grasp pose (its own frame's origin) and starts away from it
    ee = st.approach_ee["right"]
    np.testing.assert_allclose(ee[-1], 0.0, atol=1e-9)
    assert np.linalg.norm(ee[0]) > 0.05


def test_a_target_carried_in_is_left_out() -> None:
    # the box brought to its place in both hands: no expansion applies to that contact
    traj = _traj()
    traj.objects["can"][:30, 0, 3] += np.linspace(-0.5, 0.0, 30)  # carried during the navigation
    assert contact_states(traj, _robot()) == {}
    still = _traj()
    still.objects["can"][:30, 0, 3] += 0.004  # within STATIC_M: still standing there
    assert set(contact_states(still, _robot())) == {0}


def test_nominals_remove_the_recorded_cone_co_rotation_and_object_perturbation() -> None:
    nominal = contact_states(_traj(), _robot())[0]
    # the cone co-rotated the object and the endpoint by dpsi about the object; then OSE moved the object
    dpsi, t, dyaw = 0.4, np.array([0.05, -0.03]), 0.1
    end = rotate_base_about(np.zeros(3), P_OBJ, dpsi)
    Delta = np.eye(4)
    Delta[:2, :2] = [[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]]
    Delta[:2, 3] = P_OBJ + t - Delta[:2, :2] @ P_OBJ  # yaw about the object, then the translation
    T_rot = _pose(*P_OBJ, YAW_OBJ + dpsi)
    T_moved = Delta @ T_rot
    T_base = _pose(end[0], end[1], end[2], 0.0)
    p_nom = (np.linalg.inv(T_base) @ T_rot)[:3, 3]
    events = [
        {"kind": "nav_start_cone", "contact": 0, "co_rotation_yaw": dpsi, "b_world_end": end.tolist()},
        {
            "kind": "object_state",
            "contact": 0,
            "object_yaw": dyaw,
            "Delta": Delta.tolist(),
            "p_base_obj_nominal": p_nom.tolist(),
        },
    ]
    moved_obj = (T_moved[0, 3], T_moved[1, 3], YAW_OBJ + dpsi + dyaw)
    expanded = _traj(end=tuple(end), obj=moved_obj, events=events)
    as_is = contact_states(expanded, _robot())[0]
    undone = contact_states(expanded, _robot(), nominal=True)[0]
    np.testing.assert_allclose(undone.manip, nominal.manip, atol=1e-9)
    np.testing.assert_allclose(undone.drive_end, nominal.drive_end, atol=1e-9)
    np.testing.assert_allclose(undone.drive_dir, nominal.drive_dir, atol=1e-9)
    # the case that must fail: read as is, the expanded trajectory is not the nominal
    assert np.abs(as_is.manip - nominal.manip).max() > 0.03
    assert np.abs(as_is.drive_end - nominal.drive_end).max() > 0.1


def test_a_spread_dataset_covers_what_a_clustered_one_does_not() -> None:
    nominals = [_traj()]
    rng = np.random.default_rng(3)
    n_arm = len(arm_indices(_robot()))
    spread = []
    for dx in np.linspace(-0.15, 0.15, 6):
        for dy in np.linspace(-0.15, 0.15, 6):
            for dyaw in np.radians([-12.0, -4.0, 4.0, 12.0]):
                spread.append(
                    _traj(
                        obj=(P_OBJ[0] + dx, P_OBJ[1] + dy, YAW_OBJ + dyaw),
                        arm_offset=rng.normal(0.0, 0.1, n_arm),
                    )
                )
    cfg = CoverageConfig(n_samples=1500)
    res = summary(drift_coverage(nominals, {"off": nominals, "on": spread}, _robot(), cfg))
    manip = res["manipulation_start"]["coverage"]
    # clustered at the nominal: P(|N(0, 5 cm)| <= 3 cm)^2 P(|N(0, 5 deg)| <= 5 deg)
    p = math.erf(0.6 / math.sqrt(2)) ** 2 * math.erf(1 / math.sqrt(2))
    assert manip["off"] == pytest.approx(p, abs=0.03)
    assert manip["on"] > 0.9
    arm = res["arm_drift"]["coverage"]
    assert arm["on"] > arm["off"] + 0.2
    nav = res["navigation"]["coverage"]
    assert nav["off"] == pytest.approx(math.erf(0.05 / 0.15 / math.sqrt(2)), abs=0.04)  # the line alone
    assert set(res) >= {"manipulation_start", "navigation", "arm_drift", "approach"}
    assert 0.0 < res["approach"]["coverage"]["off"] < 1.0


def test_relative_coverage_measures_each_trajectorys_drift_from_its_own_nominal() -> None:
    # trajectories parked at spread nominals, each with its own recorded object perturbation: against a
    # shared nominal set their absolute coverage is low, against their own nominals the offsets cover
    robot = _robot()
    rng = np.random.default_rng(5)
    plain, expanded = [], []
    for i in range(40):
        x, y = P_OBJ[0] + 0.4 * (i % 8) / 7, P_OBJ[1] + 0.3 * (i // 8) / 4  # 40 distinct nominals
        T_base = _pose(0.0, 0.0, 0.0, 0.0)
        dp, dyaw = rng.uniform(-0.08, 0.08, 2), rng.uniform(-0.15, 0.15)
        Delta = np.eye(4)
        Delta[:2, :2] = [[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]]
        Delta[:2, 3] = np.array([x, y]) + dp - Delta[:2, :2] @ np.array([x, y])
        T_nom = _pose(x, y, YAW_OBJ)
        event = {
            "kind": "object_state",
            "contact": 0,
            "object_yaw": dyaw,
            "Delta": Delta.tolist(),
            "p_base_obj_nominal": (np.linalg.inv(T_base) @ T_nom)[:3, 3].tolist(),
        }
        T_moved = Delta @ T_nom
        plain.append(_traj(obj=(x, y, YAW_OBJ)))
        expanded.append(_traj(obj=(T_moved[0, 3], T_moved[1, 3], YAW_OBJ + dyaw), events=[event]))
    res = summary(
        drift_coverage(plain, {"off": plain, "on": expanded}, robot, CoverageConfig(n_samples=1500))
    )
    rel = res["manipulation_start_relative"]["coverage"]
    p = math.erf(0.6 / math.sqrt(2)) ** 2 * math.erf(1 / math.sqrt(2))
    assert rel["off"] == pytest.approx(p, abs=0.03)  # every offset is zero
    assert rel["on"] > rel["off"] + 0.2
    # the absolute figure can hardly tell: one state per distinct nominal covers little on either side
    absolute = res["manipulation_start"]["coverage"]
    assert abs(absolute["on"] - absolute["off"]) < rel["on"] - rel["off"]
    nav = res["navigation_relative"]["coverage"]
    assert nav["off"] == pytest.approx(nav["on"], abs=0.05)  # the same drives; the object moved a few cm


def test_coverage_config_is_the_expansions() -> None:
    cfg = CoverageConfig()
    assert cfg.arm_drift.sigma_rad == (0.02, 0.04, 0.08) and cfg.approach_cone.start_distance_m == (
        0.05,
        0.15,
    )
    assert replace(cfg, n_samples=10).n_samples == 10
