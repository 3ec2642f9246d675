"""The Corrective State Expansion samplers on their own (services/expansion: object_state, robot_state,
config, and the smooth drift and cycloid time-law helpers), against independent references: finite
differences, forward kinematics, the cone's definition, hand-built scenes."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import trimesh

from services.expansion.config import (
    ApproachCycloidConfig,
    ArmDriftConfig,
    CSEConfig,
    CSERun,
    NavStartConeConfig,
    ObjectStateConfig,
    expansion_type,
)
from services.expansion.cycloid import cone_cycloid_at, cone_cycloid_path, sample_cone_cycloid_start
from services.expansion.drift import drift_envelope, drift_frames, smooth_ease_out
from services.expansion.geometry import ExpansionError
from services.expansion.object_state import ObjectPoseCheck, expand_object_state, replay_check_indices
from services.expansion.robot_state import (
    HeadModel,
    arm_drift_offsets,
    expand_nav_start,
    graduated_arm_sigmas,
    start_yaw_candidates,
)
from services.geometry.motion import min_jerk
from services.geometry.transforms import pose_error, yaw_pose
from services.robots.ik import IKConfig
from services.robots.kinematics import ee_pose
from services.robots.model import load_robot


def _box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


# ---------------------------------------------------------------- drift time law


def test_smooth_ease_out_starts_and_ends_at_rest() -> None:
    s = np.linspace(0.0, 1.0, 100_001)
    w = smooth_ease_out(s)
    v = np.gradient(w, s)
    assert w[0] == 0.0 and w[-1] == 1.0 and np.all(np.diff(w) >= 0)
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3
    assert s[np.argmax(v)] == pytest.approx(1.0 / 3.0, abs=1e-3)  # fast early, long deceleration
    assert np.max(v) == pytest.approx(16.0 / 9.0, rel=1e-4)
    assert np.max(np.abs(np.gradient(v, s))) == pytest.approx(12.0, rel=1e-3)
    assert np.max(np.abs(np.gradient(np.gradient(min_jerk(s), s), s))) == pytest.approx(
        10 / math.sqrt(3), rel=1e-3
    )


@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_drift_envelope_stays_within_the_limits_it_was_timed_for(fps: float) -> None:
    delta = np.array([0.02, -0.05, 0.1, -0.25, 0.0])
    v_max, a_max = np.full(5, 0.6), np.full(5, 1.5)
    n_on, n_rec = drift_frames(delta, v_max, a_max, fps, recovery_s=1.5)
    assert n_rec >= math.ceil(1.5 * fps - 1e-9)
    n = 20 + n_on + n_rec + 10
    w = drift_envelope(n, 20, n_on, n_rec)
    assert np.all(w[:21] == 0.0) and w[20 + n_on] == 1.0 and np.all(w[20 + n_on + n_rec :] == 0.0)
    assert np.all((w >= 0.0) & (w <= 1.0))
    q = w[:, None] * delta
    v = np.abs(np.diff(q, axis=0)) * fps
    a = np.abs(np.diff(q, 2, axis=0)) * fps * fps
    assert np.all(v <= v_max * 1.02) and np.all(a <= a_max * 1.05)
    with pytest.raises(ExpansionError):
        drift_envelope(n, n - n_rec, n_on, n_rec)


def test_graduated_arm_sigmas_run_shoulder_to_wrist() -> None:
    s = graduated_arm_sigmas((0.02, 0.04, 0.08), 7)
    assert len(s) == 7 and s[0] == 0.02 and s[-1] == 0.08 and s[3] == pytest.approx(0.04)
    assert np.all(np.diff(s) >= 0)
    np.testing.assert_array_equal(graduated_arm_sigmas((0.05,), 4), np.full(4, 0.05))


def test_arm_drift_offsets_are_bounded_and_recover() -> None:
    robot = load_robot("tiago_dual")
    cfg = ArmDriftConfig(max_rad=0.05)
    q = robot.carried_joints()
    v_max, a_max = robot.velocity_limits * 0.5, np.full(robot.n_joints, 2.0)
    drift = arm_drift_offsets(cfg, np.random.default_rng(3), robot, q, 120, 30.0, v_max, a_max)
    assert drift is not None
    arms = [i for a in robot.spec.arms for i in robot.arm_joint_indices(a)]
    others = np.setdiff1d(np.arange(robot.n_joints), arms)
    assert np.all(drift.offsets[:, others] == 0.0)
    assert np.all(np.abs(drift.offsets) <= 0.05 + 1e-15) and np.abs(drift.offsets).max() > 1e-3
    assert np.all(drift.offsets[drift.recovered_frame :] == 0.0) and np.all(
        drift.offsets[: drift.inject_frame + 1] == 0.0
    )
    np.testing.assert_allclose(drift.offsets[drift.peak_frame], drift.delta)
    assert np.all(robot.lower_limits <= q + drift.offsets) and np.all(q + drift.offsets <= robot.upper_limits)
    assert arm_drift_offsets(cfg, np.random.default_rng(3), robot, q, 10, 30.0, v_max, a_max) is None


def test_cycloid_at_uniform_progress_is_the_path() -> None:
    rng = np.random.default_rng(0)
    T_t = yaw_pose(0.5, 0.1, 0.9, 0.3)
    T_s = sample_cone_cycloid_start(rng, T_t, 0.05, 0.15, 0.5, (1.0, 0.0, 0.0), max_rotation=0.2)
    n = 25
    path = cone_cycloid_path(T_s, T_t, n, (1.0, 0.0, 0.0))
    np.testing.assert_array_equal(cone_cycloid_at(T_s, T_t, np.arange(n) / (n - 1), (1.0, 0.0, 0.0)), path)
    u = min_jerk(np.linspace(0.0, 1.0, 40))
    timed = cone_cycloid_at(T_s, T_t, u, (1.0, 0.0, 0.0))
    np.testing.assert_array_equal(timed[0], T_s)
    np.testing.assert_array_equal(timed[-1], T_t)
    with pytest.raises(ExpansionError):
        cone_cycloid_at(T_s, T_t, np.linspace(0.1, 1.0, 5))


# ---------------------------------------------------------------- navigation start cone


def test_nav_start_is_in_the_cone_and_the_endpoint_on_its_straight_drive() -> None:
    cfg = NavStartConeConfig(radius_m=1.2, half_angle_rad=math.radians(40.0), attempts=5)
    b_end = np.array([1.0, 0.5, 0.7])
    p_obj = np.array([1.5, 1.0, 0.8])
    head = HeadModel(np.array([0.0, 0.0, 1.2]), np.array([1.0, 0.0, 0.0]), math.radians(40.0))
    seen: list[np.ndarray] = []

    def retime(wp: np.ndarray, yaw0: float, yaw1: float) -> np.ndarray:
        s = np.linspace(0.0, 1.0, 20)[:, None]
        xy = wp[0] + s * (wp[-1] - wp[0])
        return np.column_stack([xy, np.full(20, yaw1)])

    for seed in range(20):
        start, rejected = expand_nav_start(
            cfg,
            np.random.default_rng(seed),
            b_world_end=b_end,
            p_world_obj=p_obj,
            head=head,
            route=None,
            retime=retime,
            drive_free=lambda a, b: True,
            path_free=lambda path, dpsi: True,
        )
        assert start is not None and not rejected
        v = start.p_world_start - b_end[:2]
        back = -np.array([math.cos(b_end[2]), math.sin(b_end[2])])
        assert np.linalg.norm(v) <= cfg.radius_m
        assert math.acos(float(np.clip(v @ back / np.linalg.norm(v), -1, 1))) <= cfg.half_angle_rad + 1e-12
        # the rotated endpoint is ahead of p_s along its own heading, at the object-relative distance
        e = start.b_world_end
        d = e[:2] - start.p_world_start
        assert abs(math.atan2(d[1], d[0]) - e[2]) % (2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert np.linalg.norm(e[:2] - p_obj[:2]) == pytest.approx(
            np.linalg.norm(b_end[:2] - p_obj[:2]), abs=1e-12
        )
        seen.append(start.p_world_start)
    assert np.ptp(np.asarray(seen), axis=0).min() > 0.1  # the starts spread over the cone

    none, rejected = expand_nav_start(
        cfg,
        np.random.default_rng(0),
        b_world_end=b_end,
        p_world_obj=p_obj,
        head=head,
        route=None,
        retime=retime,
        drive_free=lambda a, b: True,
        path_free=lambda path, dpsi: False,
    )
    assert none is None and sum(rejected.values()) == cfg.attempts


def test_start_yaw_candidates_lead_with_the_drive_heading() -> None:
    c = start_yaw_candidates(0.3, 3)
    np.testing.assert_allclose(
        c, [0.3, 0.3 + math.pi / 2, 0.3 + math.pi - 2 * math.pi, 0.3 - math.pi / 2], atol=1e-12
    )


# ---------------------------------------------------------------- object state


def test_object_pose_check_keeps_objects_on_their_support() -> None:
    scene = trimesh.util.concatenate(
        [
            _box((0.0, 0.0, -0.01), (6.0, 6.0, 0.02)),
            _box((1.0, 0.0, 0.73), (0.6, 0.6, 0.04)),
            _box((1.0, 0.45, 1.0), (1.0, 0.1, 2.0)),
        ]
    )
    assert isinstance(scene, trimesh.Trimesh)
    can = trimesh.creation.cylinder(radius=0.03, height=0.12)
    check = ObjectPoseCheck(scene, {"can": can})
    z = 0.75 + 0.06 + 0.002
    assert check.cause("can", yaw_pose(1.0, 0.0, z, 0.0)) is None
    assert check.cause("can", yaw_pose(1.5, 0.0, z, 0.0)) == "object_scene"  # off the table edge
    assert check.cause("can", yaw_pose(1.0, 0.39, z, 0.0)) == "object_scene"  # into the wall beside it
    assert check.cause("can", yaw_pose(2.5, 0.0, 0.062, 0.0)) is None  # on the floor


def test_object_state_sample_is_a_rigid_turn_about_the_pivot_and_meets_its_tolerances() -> None:
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    base = np.array([0.0, 0.0, 0.3])
    q0 = robot.q(base, robot.carried_joints())
    window = {"right": np.stack([ee_pose(robot, data, q0, "right")] * 4)}
    window["right"][1:, 2, 3] += np.array([0.01, 0.02, 0.03])
    pivot = window["right"][0, :3, 3] + np.array([0.05, 0.0, -0.05])
    cfg = ObjectStateConfig(
        x_range_m=(-0.04, 0.02), y_range_m=(0.01, 0.03), yaw_range_rad=(-0.2, 0.2), candidates=4
    )
    ik = IKConfig(max_iters=200, pos_tol_m=1e-3, rot_tol_rad=0.01, use_torso=True)
    sample, rejected = expand_object_state(
        robot,
        data,
        cfg,
        np.random.default_rng(1),
        T_world_base=yaw_pose(0.0, 0.0, 0.0, 0.3),
        p_world_pivot=pivot,
        q_seed=q0,
        T_world_ee_window=window,
        ik=ik,
        replay_ik=IKConfig(max_iters=100, use_torso=False),
        configuration_free=lambda q: True,
        object_ok=lambda D: None,
    )
    assert sample is not None, rejected
    D = sample.Delta_world
    assert D[2, 2] == pytest.approx(1.0) and abs(math.atan2(D[1, 0], D[0, 0]) - sample.dpsi) < 1e-12
    np.testing.assert_allclose(D[:3, :3] @ pivot + D[:3, 3], pivot + sample.dp, atol=1e-12)
    assert -0.04 <= sample.dp[0] <= 0.02 and 0.01 <= sample.dp[1] <= 0.03 and sample.dp[2] == 0.0
    dp, dr = pose_error(ee_pose(robot, data, sample.q, "right"), D @ window["right"][0])
    assert float(dp) <= cfg.eps_p_m and float(dr) <= cfg.eps_R_rad
    np.testing.assert_allclose(sample.q[:4], q0[:4])  # the base stays parked
    none, rejected = expand_object_state(
        robot,
        data,
        cfg,
        np.random.default_rng(1),
        T_world_base=yaw_pose(0.0, 0.0, 0.0, 0.3),
        p_world_pivot=pivot,
        q_seed=q0,
        T_world_ee_window=window,
        ik=ik,
        replay_ik=IKConfig(),
        configuration_free=lambda q: True,
        object_ok=lambda D: "object_scene",
    )
    assert none is None and rejected == Counter({"object_scene": cfg.candidates})
    assert replay_check_indices(10, 3) == [3, 6, 9] and replay_check_indices(1, 3) == []


# ---------------------------------------------------------------- config and record


def test_cse_run_draws_from_its_own_stream() -> None:
    run = CSERun(CSEConfig(nav_start_cone=NavStartConeConfig(probability=0.0)), seed=7)
    state = run.rng.bit_generator.state
    assert not run.draw("nav_start_cone") and run.draw("object_state")  # p = 0 and p = 1: no draw
    assert run.rng.bit_generator.state == state
    half = CSEConfig(arm_drift=ArmDriftConfig(probability=0.5), approach_cycloid=None)
    draws = [CSERun(half, seed=s).draw("arm_drift") for s in range(200)]
    assert draws == [CSERun(half, seed=s).draw("arm_drift") for s in range(200)]  # deterministic per seed
    assert 60 < sum(draws) < 140
    assert not CSERun(half, seed=0).draw("approach_cycloid")  # switched off
    run.reject("object_state", Counter({"ik": 2, "collision": 0}))
    run.applied([{"kind": "arm_drift"}, {"kind": "object_state"}])
    rec = run.record()
    assert rec["applied"] == ["object_state", "arm_drift"] and rec["rejected"] == {"object_state:ik": 2}
    assert run.expansion_type() == "object_state+robot_state"
    assert expansion_type([]) == "none" and expansion_type(["approach_cycloid"]) == "robot_state"
    with pytest.raises(ExpansionError):
        ApproachCycloidConfig(half_angle_rad=2.0)
