"""The state-based policy path: environment state in the datasets, read back through our LeRobot reader,
training windows, a short training run, and test configurations for the closed loop."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from services.demo.sim.layout import BIN, CAN, house_layout
from services.demo.sim.script_task import script_source_task
from services.demo.sim.tasks import TASK_SCRIPTS
from services.evaluation.env import DropGoal, EvaluationError
from services.evaluation.harness import eval_configurations
from services.geometry.transforms import yaw_pose
from services.packaging.dataset import write_state_dataset
from services.packaging.episodes import environment_names, environment_state
from services.policy.chunking import ChunkingPolicy, PolicyConfig, train_policy, training_arrays
from services.policy.data import EpisodeArrays, PolicyDataError, PolicyDataset, load_episodes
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
def demo_trajectory(robot, script):
    return script_trajectory(robot, script)


def test_environment_state_is_the_objects_in_the_base_frame():
    base = np.array([[2.0, 3.0, math.pi / 2]])
    # an object 1 m ahead of the base and 0.5 m to its left, 0.8 m up, turned 30 deg from the base's heading
    T = yaw_pose(2.0 - 0.5, 3.0 + 1.0, 0.8, math.pi / 2 + math.radians(30))
    env = environment_state(base, {"can": T[None]})
    assert environment_names(["can"]) == ["can_x", "can_y", "can_z", "can_cos_yaw", "can_sin_yaw"]
    np.testing.assert_allclose(env[0], [1.0, 0.5, 0.8, math.cos(math.radians(30)), 0.5], atol=1e-12)
    # must fail: the world-frame offset is not the base-frame one
    assert not np.allclose(env[0, :2], [-0.5, 1.0])
    # objects are laid out sorted by name
    two = environment_state(base, {"z_obj": T[None], "a_obj": np.eye(4)[None]})
    np.testing.assert_allclose(two[0, 5:], env[0])


def test_a_state_dataset_reads_back_through_our_lerobot_reader(robot, demo_trajectory, tmp_path):
    root = write_state_dataset(tmp_path / "ds", [demo_trajectory, demo_trajectory], FPS, "drop it", robot.id)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert "observation.environment_state" in info["features"]
    assert not [k for k in info["features"] if k.startswith("observation.images.")]
    data = load_episodes(root)
    assert len(data.episodes) == 2 and data.fps == FPS
    assert data.environment_names == environment_names([BIN, CAN])
    ep = data.episodes[1]
    expected = environment_state(demo_trajectory.base, demo_trajectory.objects)
    np.testing.assert_allclose(ep.environment_state, expected, atol=1e-5)  # float32 in the parquet
    np.testing.assert_allclose(ep.state[:, : robot.n_joints], demo_trajectory.joints, atol=1e-5)
    # must fail: a dataset without the environment state cannot train a state-based policy
    (root / "meta" / "info.json").write_text(
        json.dumps(
            {**info, "features": {k: v for k, v in info["features"].items() if "environment" not in k}}
        )
    )
    with pytest.raises(PolicyDataError, match="environment_state"):
        load_episodes(root)


def test_training_windows_pad_at_the_episode_ends():
    n = 4
    ep = EpisodeArrays(
        state=np.arange(n, dtype=float)[:, None] * [1.0, 10.0],
        action=np.arange(n, dtype=float)[:, None],
        environment_state=np.full((n, 1), 7.0),
    )
    data = PolicyDataset(FPS, ["j", "base_x"], ["a"], ["e"], [ep])
    X, Y = training_arrays(data, PolicyConfig(history=2, chunk=3))
    # the base pose is left out; features per frame are (j, e); history oldest first, the first repeated
    np.testing.assert_array_equal(X[0], [0, 7, 0, 7])
    np.testing.assert_array_equal(X[2], [1, 7, 2, 7])
    # chunks of the next 3 actions, the last repeated past the end
    np.testing.assert_array_equal(Y[0], [0, 1, 2])
    np.testing.assert_array_equal(Y[3], [3, 3, 3])
    # a joint target ("j" is a state and an action) is learnt relative to the joint's value at t
    joint = PolicyDataset(FPS, ["j", "base_x"], ["j"], ["e"], [ep])
    _, Yr = training_arrays(joint, PolicyConfig(history=2, chunk=3))
    np.testing.assert_array_equal(Yr[1], [0, 1, 2])  # targets 1, 2, 3 from j = 1
    _, Ya = training_arrays(joint, PolicyConfig(history=2, chunk=3, relative_joints=False))
    np.testing.assert_array_equal(Ya[1], [1, 2, 3])
    # an ignored environment dimension is left out of the observation
    Xi, _ = training_arrays(data, PolicyConfig(history=1, chunk=1, ignore=("e",)))
    np.testing.assert_array_equal(Xi[:, 0], [0, 1, 2, 3])
    assert Xi.shape == (4, 1)


def test_a_short_training_run_lowers_the_loss(robot, demo_trajectory, tmp_path):
    data = load_episodes(write_state_dataset(tmp_path / "ds", [demo_trajectory], FPS, "drop it", robot.id))
    cfg = PolicyConfig(steps=600, hidden=128, layers=2, batch=128)
    trained = train_policy(data, cfg)
    assert trained.losses[-1] < 0.6 * trained.losses[0], trained.losses
    # must fail: without a learning rate nothing is learnt, the loss stays where it started
    frozen = train_policy(data, dataclasses.replace(cfg, lr=0.0, steps=400))
    assert frozen.losses[-1] > 0.9 * frozen.losses[0], frozen.losses
    trained.save(tmp_path / "policy")
    again = type(trained).load(tmp_path / "policy")
    policy = ChunkingPolicy(again)
    ep = data.episodes[0]

    class Obs:
        state, environment_state, t = ep.state[50], ep.environment_state[50], 5.0

    a = policy.act(Obs)
    assert a.shape == (len(data.action_names),) and np.all(np.isfinite(a))
    # must fail: an environment laid out differently is refused
    with pytest.raises(PolicyDataError, match="environment state"):
        policy.check_names(data.state_names, data.action_names, data.environment_names[::-1])


def test_eval_configurations_place_the_task_with_configure(robot, layout, script):
    source = script_source_task(script, layout, robot, "drop_trash")
    goal = DropGoal.of(source)
    assert goal == DropGoal(CAN, ("right",), BIN)
    confs = eval_configurations(source, robot, 0, 3, seed=5)
    assert len(confs) == 3
    tables = [t for t in layout.tables.values()]
    for c in confs:
        p = c.placement[CAN][:3, 3]
        on = [t for t in tables if t.contains(p[:2]) and abs(p[2] - (t.z + 0.06)) < 0.03]
        assert on, f"the can at {p} stands on no table"
        assert abs(c.placement[BIN][2, 3] - layout.bin.rim_z / 2) < 0.03  # the bin stands on the floor
        assert np.linalg.norm(c.start_base[:2] - p[:2]) > 0.5
    again = eval_configurations(source, robot, 0, 3, seed=5)
    assert all(np.allclose(a.start_base, b.start_base) for a, b in zip(confs, again, strict=True))
    other = eval_configurations(source, robot, 0, 3, seed=6)
    assert not np.allclose(confs[0].start_base, other[0].start_base)


def test_a_task_without_a_drop_is_refused(robot):
    layout = house_layout(0, 0)
    script = TASK_SCRIPTS["bimanual_box"](layout, robot, FPS, np.random.default_rng([101, 0]))
    with pytest.raises(EvaluationError, match="pick-and-drop"):
        DropGoal.of(script_source_task(script, layout, robot, "bimanual_box"))


def test_chunk_execution_modes():
    import torch

    from services.policy.chunking import Normaliser, TrainedPolicy

    class Counting(torch.nn.Module):
        """Predicts the chunk (call, call + 1, ...): which prediction an action came from is readable."""

        def __init__(self) -> None:
            super().__init__()
            self.calls = 0

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            self.calls += 1
            return torch.arange(self.calls, self.calls + 4, dtype=torch.float32)[None]

    def policy(execution: str) -> tuple[ChunkingPolicy, Counting]:
        net = Counting()
        cfg = PolicyConfig(history=1, chunk=4, relative_joints=False, execution=execution)
        one = Normaliser(np.zeros(1), np.ones(1))
        obs = Normaliser(np.zeros(2), np.ones(2))
        trained = TrainedPolicy(cfg, net, ["j"], ["a"], ["e"], obs, one, "tiago_dual")  # type: ignore[arg-type]
        return ChunkingPolicy(trained), net

    class Obs:
        state, environment_state, t = np.zeros(1), np.zeros(1), 0.0

    # commit: one prediction per 4 steps, played open loop
    p, net = policy("commit")
    assert [float(p.act(Obs)[0]) for _ in range(6)] == [1, 2, 3, 4, 2, 3]
    assert net.calls == 2
    # newest: a prediction every step, its first action
    p, net = policy("newest")
    assert [float(p.act(Obs)[0]) for _ in range(3)] == [1, 2, 3] and net.calls == 3
    # ensemble: step 1 averages chunk 1's second action (2) and chunk 2's first (2), the oldest weighted most
    p, net = policy("ensemble")
    a = [float(p.act(Obs)[0]) for _ in range(2)]
    assert a[0] == 1.0 and a[1] == 2.0

    # ... and where the chunks disagree, the oldest counts most: chunk k predicts 10 k for every step
    class Constant(Counting):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            self.calls += 1
            return torch.full((1, 4), 10.0 * self.calls)

    p, _ = policy("ensemble")
    p.trained.net = Constant()  # type: ignore[assignment]
    for _ in range(3):
        last = float(p.act(Obs)[0])
    w = np.exp(-0.1 * np.array([0.0, 1.0, 2.0]))  # chunks 1 (oldest), 2, 3 for step 2
    assert last == pytest.approx(float(w @ [10.0, 20.0, 30.0] / w.sum()))
    assert last < 20.0  # must fail for a plain mean or the newest chunk


def test_hand_features_are_the_hands_and_the_objects_offsets_in_the_base_frame(robot, demo_trajectory):
    from services.policy.chunking import Features
    from services.robots.kinematics import ee_pose

    traj = demo_trajectory
    k = 210  # the can is held (lifted, before the carry): it sits at the right hand
    names = [*robot.joint_names, "base_x", "base_y", "base_yaw", "gripper_left", "gripper_right"]
    env_names = environment_names([BIN, CAN])
    state = np.concatenate([traj.joints[k], traj.base[k], [0.0, 1.0]])[None]
    env = environment_state(traj.base[k : k + 1], {n: T[k : k + 1] for n, T in traj.objects.items()})
    cfg = PolicyConfig(hand_features=True, ignore=("cola_can_cos_yaw", "cola_can_sin_yaw"))
    f = Features(cfg, names, env_names, robot.id)(state, env, np.array([0.0]))[0]
    right = ee_pose(robot, robot.new_data(), robot.q((0.0, 0.0, 0.0), traj.joints[k]), "right")[:3, 3]
    # layout: joints, grippers (base pose left out), 8 environment dims, hands (left, right), offsets
    n0 = robot.n_joints + 2 + 8
    np.testing.assert_allclose(f[n0 + 3 : n0 + 6], right, atol=1e-9)
    can = env[0, [env_names.index(f"{CAN}_{a}") for a in "xyz"]]
    offsets = f[n0 + 6 :].reshape(2, 2, 3)  # objects (bin, can) x hands (left, right)
    np.testing.assert_allclose(offsets[1, 1], can - right, atol=1e-9)
    assert np.linalg.norm(offsets[1, 1]) < 0.08  # held: the can is at the right hand
    # must fail: the hand in the world frame is not the base-frame one
    world = ee_pose(robot, robot.new_data(), robot.q(traj.base[k], traj.joints[k]), "right")[:3, 3]
    assert not np.allclose(f[n0 + 3 : n0 + 6], world, atol=0.05)
