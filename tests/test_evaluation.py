"""The closed-loop harness (services.evaluation) against scripted runs with known outcomes.

The recorder's own drop_trash script, replayed as actions, must succeed; the same replay with the drop moved
30 cm short of the bin must fail (the can lands outside), as must a gripper closed away from the can, a base
driven into the table, and an episode that runs out of time. Runs are deterministic per seed, drift included.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.demo.sim.layout import BIN, CAN, house_layout
from services.demo.sim.tasks import TASK_SCRIPTS
from services.evaluation.env import (
    DRIFT,
    ClosedLoopEnv,
    DropGoal,
    EnvConfig,
    EvaluationError,
    Observation,
)
from services.evaluation.harness import ActionReplay, EvalConfiguration, evaluate, run_episode
from services.geometry.transforms import base_velocities
from services.robots.model import load_robot
from tests.drop_trash_sim import script_trajectory

FPS = 10.0


@pytest.fixture(scope="module")
def robot():
    return load_robot("tiago_dual")


@pytest.fixture(scope="module")
def layout():
    return house_layout(0, 0)


@pytest.fixture(scope="module")
def script(robot, layout):
    return TASK_SCRIPTS["drop_trash"](layout, robot, FPS, np.random.default_rng([101, 0]))


@pytest.fixture(scope="module")
def env(robot, layout):
    # the script's objects are in the simulator's own frames: canonical = simulator
    with ClosedLoopEnv(
        robot, layout, {CAN: np.eye(4), BIN: np.eye(4)}, DropGoal(CAN, ("right",), BIN), EnvConfig(fps=FPS)
    ) as e:
        yield e


def script_replay(robot, base, joints, grippers) -> ActionReplay:
    """The script's actions open loop, laid out as a dataset's (next joints, base twist, next closures)."""
    nxt = np.minimum(np.arange(len(joints)) + 1, len(joints) - 1)
    arms = sorted(robot.spec.arms)
    actions = np.concatenate(
        [joints[nxt], base_velocities(base, FPS), np.stack([grippers[a][nxt] for a in arms], axis=1)], axis=1
    )
    return ActionReplay(actions, robot.n_joints)


def _shifted_base(script, shift_m: float, before_segment: int) -> np.ndarray:
    """The script's base moved ``shift_m`` along its heading over the 1.5 s before segment ``before_segment``
    starts (a drivable change for a differential base)."""
    base = script.base.copy()
    k0 = script.segments[before_segment].start
    yaw = base[k0, 2]
    ramp = np.clip((np.arange(len(base)) - (k0 - int(1.5 * FPS))) / (1.5 * FPS), 0.0, 1.0)
    base[:, 0] += np.cos(yaw) * shift_m * ramp
    base[:, 1] += np.sin(yaw) * shift_m * ramp
    return base


def _replay(env, robot, script, base):
    """The script's joints and grippers with ``base``'s drive, from the script's start."""
    return run_episode(
        env,
        script_replay(robot, base, script.joints, script.grippers),
        _start(script),
        None,
        script.joints[0],
    )


def _start(script) -> EvalConfiguration:
    return EvalConfiguration(0, {}, script.base[0], seed=0)


def test_the_recorded_demo_replayed_succeeds(robot, script, env):
    st = _replay(env, robot, script, script.base)
    assert st.success, st
    assert st.stages == {"reached": True, "grasped": True, "carried": True, "dropped_in": True}
    assert st.progress == 1.0
    assert env.inside_container(CAN)


def test_a_drop_30cm_short_of_the_bin_fails(robot, script, env):
    drop = len(script.segments) - 1  # the last contact: hand over the bin, open
    base = _shifted_base(script, -0.30, drop)
    st = _replay(env, robot, script, base)
    assert not st.success
    assert st.failure == "dropped_outside"
    assert st.stages["grasped"] and not st.stages["dropped_in"]
    assert 0.5 <= st.progress < 1.0
    assert not env.inside_container(CAN)


def test_a_gripper_closed_away_from_the_can_grasps_nothing(robot, script, env):
    # the whole approach 20 cm short: the hand closes 20 cm before the can
    grasp = next(i for i, s in enumerate(script.segments) if s.kind == "contact")
    base = _shifted_base(script, -0.20, grasp)
    st = _replay(env, robot, script, base)
    assert not st.success
    assert not st.stages["grasped"]
    assert st.failure in ("timeout", "collision")


def test_driving_into_the_table_is_a_collision(robot, script, env):
    grasp = next(i for i, s in enumerate(script.segments) if s.kind == "contact")
    base = _shifted_base(script, 0.45, grasp)  # 45 cm on: the base runs into the dining table
    st = _replay(env, robot, script, base)
    assert st.failure == "collision", st
    assert "in dining_table" in st.detail and "inside the scene" in st.detail


def test_an_idle_policy_times_out(robot, script, layout):
    class Idle:
        def reset(self) -> None: ...

        def act(self, obs: Observation) -> np.ndarray:
            return np.concatenate([obs.state[: robot.n_joints], np.zeros(3), obs.state[-2:]])

    cfg = EnvConfig(fps=FPS, max_duration_s=3.0)
    with ClosedLoopEnv(
        robot, layout, {CAN: np.eye(4), BIN: np.eye(4)}, DropGoal(CAN, ("right",), BIN), cfg
    ) as e:
        st = run_episode(e, Idle(), _start(script), None, script.joints[0])
        assert st.failure == "timeout" and st.progress == 0.0
        assert e.steps == 30


def test_runs_are_deterministic_per_seed_with_drift(robot, script, env):
    def trace(seed: int) -> np.ndarray:
        conf = EvalConfiguration(0, {}, script.base[0], seed)
        run_episode(
            env,
            script_replay(robot, script.base, script.joints, script.grippers),
            conf,
            DRIFT,
            script.joints[0],
        )
        return np.array([np.concatenate([t["base"], t["joints"]]) for t in env.trace])

    a, b, c = trace(3), trace(3), trace(4)
    assert a.shape == b.shape and np.array_equal(a, b)
    n = min(len(a), len(c))
    assert not np.allclose(a[:n], c[:n])  # must differ: another seed is another drift
    # the drift moved the base off the commanded path, and the odometry did not see it
    assert np.linalg.norm(env.base[:2] - env.odom[:2]) > 0.01


def test_evaluate_summarises_and_writes_failure_videos(robot, script, env, tmp_path):
    base = _shifted_base(script, -0.30, len(script.segments) - 1)
    confs = [_start(script)]
    summary = evaluate(
        env,
        script_replay(robot, base, script.joints, script.grippers),
        confs,
        None,
        tmp_path,
        1,
        script.joints[0],
    )
    assert summary["episodes"] == 1 and summary["success_rate"] == 0.0
    assert summary["failures"] == {"dropped_outside": 1}
    video = summary["per_episode"][0]["video"]
    assert video is not None and (tmp_path / video.split("/")[-1]).stat().st_size > 1000


def test_bad_actions_and_tasks_are_refused(robot, script, env, layout):
    env.reset({}, script.base[0])
    with pytest.raises(EvaluationError, match="finite"):
        env.step(np.full(len(env.action_names), np.nan))
    with pytest.raises(EvaluationError, match="bin"):
        ClosedLoopEnv(robot, layout, {CAN: np.eye(4), "box": np.eye(4)}, DropGoal(CAN, ("right",), "box"))


def test_odometry_is_reported_in_the_map_frame(robot, script, layout):
    from services.geometry.transforms import base_matrix, base_of_matrix, yaw_pose

    T_map_world = yaw_pose(0.5, -1.0, 0.0, 0.3)
    goal = DropGoal(CAN, ("right",), BIN)
    with ClosedLoopEnv(robot, layout, {CAN: np.eye(4), BIN: np.eye(4)}, goal, T_map_world=T_map_world) as e:
        obs = e.reset({}, script.base[0])
        nj = robot.n_joints
        expected = base_of_matrix(T_map_world @ base_matrix(script.base[0]))
        np.testing.assert_allclose(obs.state[nj : nj + 3], expected, atol=1e-9)
        assert not np.allclose(obs.state[nj : nj + 2], script.base[0][:2])  # must fail: the world frame
        # objects are seen from the base, whatever the map frame
        with ClosedLoopEnv(robot, layout, {CAN: np.eye(4), BIN: np.eye(4)}, goal) as plain:
            np.testing.assert_allclose(
                plain.reset({}, script.base[0]).environment_state, obs.environment_state
            )
        # the default start looks at the can: the head camera's axis points at it
        from services.robots.kinematics import camera_pose

        T_cam = camera_pose(
            robot, robot.new_data(), robot.q(script.base[0], e.joints), robot.spec.head_camera
        )
        to_can = layout.objects[CAN].T_world_obj[:3, 3] - T_cam[:3, 3]
        assert float(T_cam[:3, 2] @ to_can / np.linalg.norm(to_can)) > 0.99


def test_a_planned_trajectory_replays_from_its_own_placement(robot, layout, script, env):
    from services.demo.sim.script_task import script_source_task
    from services.evaluation.harness import replay_trajectory

    source = script_source_task(script, layout, robot, "drop_trash")
    traj = script_trajectory(robot, script, segments=True)
    traj.placement = {str(k): traj.objects[c.object][0].tolist() for k, c in enumerate(source.contacts)}
    assert replay_trajectory(env, traj, source).success
    # must fail: the same motion with the can 20 cm away closes the hand on air
    traj.objects[CAN] = traj.objects[CAN].copy()
    traj.objects[CAN][:, 0, 3] += 0.20
    st = replay_trajectory(env, traj, source)
    assert not st.success and not st.stages["grasped"]
