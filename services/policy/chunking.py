"""A state-based action-chunking policy: a small MLP over a short observation history that predicts the next
``chunk`` actions, trained by behaviour cloning and executed with temporal ensembling (ACT's scheme).

This is a compact torch stand-in for LeRobot's ACT (``lerobot`` pins an older torch than ours): the same
idea (predict a chunk of future actions, average the overlapping chunks at execution) without the
transformer and the CVAE. It exists to judge datasets, not to be a strong policy.

Observation: the joint positions and gripper closures of ``observation.state`` (the base pose is left out by
default: it is in each world's own frame, so it does not carry across worlds) and the whole
``observation.environment_state`` (the task objects in the base frame), over the last ``history`` steps
(the first frame repeated before an episode's start). Target: ``action`` at steps ``t .. t + chunk - 1``
(the last action repeated past an episode's end), its joint targets relative to the joints at ``t``
(``relative_joints``: a target a few centimetres away normalises to a fine step, where an absolute target
would spend the network's precision on the posture itself). Both are normalised by the training set's
mean and standard deviation; the loss is L1, as ACT's.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from services.packaging.episodes import BASE_POSE_NAMES
from services.policy.data import PolicyDataError, PolicyDataset

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PolicyConfig:
    """Model, training and execution settings (one set for every dataset compared)."""

    history: int = 2
    chunk: int = 10
    hidden: int = 512
    layers: int = 3
    steps: int = 6000
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    use_base_pose: bool = False
    ignore: tuple[str, ...] = ()  # environment-state names left out (the yaw of a rotationally symmetric can)
    use_time: bool = False  # observe the time since the episode's start (breaks ties between waits and moves)
    # observe each hand's position in the base frame and each object's offset from it (forward kinematics of
    # the observed joints: the quantity a grasp depends on, which an MLP finds hard to derive from joints)
    hand_features: bool = False
    relative_joints: bool = True  # joint targets predicted as offsets from the current joints
    ensemble_decay: float = 0.1  # temporal ensembling weight exp(-decay * age in steps) of overlapping chunks
    # how chunks are executed: "ensemble" (a chunk every step, the overlapping predictions averaged: ACT's
    # temporal ensembling), "newest" (a chunk every step, its first action) or "commit" (a chunk every
    # ``chunk`` steps, played open loop: ACT without ensembling; a policy stopped at a waypoint re-predicts
    # "wait, then go" from the same state every step under the other two and may never go)
    execution: str = "ensemble"
    threads: int = 1


def observation_columns(state_names: list[str], use_base_pose: bool) -> list[int]:
    """Indices of the state dimensions the policy observes."""
    return [i for i, n in enumerate(state_names) if use_base_pose or n not in BASE_POSE_NAMES]


def joint_columns(state_names: list[str], action_names: list[str]) -> tuple[list[int], list[int]]:
    """``(action columns, state columns)`` of the joints that are both a state and an action dimension (the
    joint targets; base twist and grippers are not joint positions)."""
    state = {n: i for i, n in enumerate(state_names)}
    pairs = [(i, state[n]) for i, n in enumerate(action_names) if n in state and n not in BASE_POSE_NAMES]
    pairs = [(a, s) for a, s in pairs if not action_names[a].startswith("gripper_")]
    return [a for a, _ in pairs], [s for _, s in pairs]


class ChunkMLP(nn.Module):
    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int):
        super().__init__()
        mods: list[nn.Module] = []
        width = n_in
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        mods.append(nn.Linear(width, n_out))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@dataclass
class Normaliser:
    mean: FloatArray
    std: FloatArray

    @staticmethod
    def fit(x: FloatArray) -> Normaliser:
        return Normaliser(x.mean(axis=0), np.maximum(x.std(axis=0), 1e-3))

    def to_json(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @staticmethod
    def from_json(d: dict[str, list[float]]) -> Normaliser:
        return Normaliser(np.asarray(d["mean"]), np.asarray(d["std"]))


@dataclass
class TrainedPolicy:
    """A trained network with the names and normalisers it was trained with."""

    cfg: PolicyConfig
    net: ChunkMLP
    state_names: list[str]
    action_names: list[str]
    environment_names: list[str]
    obs_norm: Normaliser
    act_norm: Normaliser
    robot_id: str
    losses: list[float] = field(default_factory=list)  # mean training loss per logged block
    train_cpu_s: float = 0.0

    def save(self, path: Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.net.state_dict(), path / "model.pt")
        meta = {
            "cfg": asdict(self.cfg),
            "state_names": self.state_names,
            "action_names": self.action_names,
            "environment_names": self.environment_names,
            "obs_norm": self.obs_norm.to_json(),
            "act_norm": self.act_norm.to_json(),
            "robot_id": self.robot_id,
            "losses": self.losses,
            "train_cpu_s": self.train_cpu_s,
        }
        (path / "policy.json").write_text(json.dumps(meta, indent=1))

    @staticmethod
    def load(path: Path) -> TrainedPolicy:
        meta = json.loads((Path(path) / "policy.json").read_text())
        # a setting an older version saved and later dropped is left out
        known = {f.name for f in fields(PolicyConfig)}
        saved = {k: v for k, v in meta["cfg"].items() if k in known}
        cfg = PolicyConfig(**{**saved, "ignore": tuple(saved.get("ignore", ()))})
        obs_norm, act_norm = Normaliser.from_json(meta["obs_norm"]), Normaliser.from_json(meta["act_norm"])
        net = ChunkMLP(len(obs_norm.mean), len(act_norm.mean) * cfg.chunk, cfg.hidden, cfg.layers)
        net.load_state_dict(torch.load(Path(path) / "model.pt", weights_only=True))
        return TrainedPolicy(
            cfg,
            net,
            meta["state_names"],
            meta["action_names"],
            meta["environment_names"],
            obs_norm,
            act_norm,
            meta["robot_id"],
            meta["losses"],
            meta["train_cpu_s"],
        )


TIME_SCALE_S = 60.0  # the time feature is t / TIME_SCALE_S


class Features:
    """The per-frame observation features of a policy (module docstring), from the dataset's vectors."""

    def __init__(
        self, cfg: PolicyConfig, state_names: list[str], environment_names: list[str], robot_id: str
    ):
        self.cfg = cfg
        self.cols = observation_columns(state_names, cfg.use_base_pose)
        self.env_cols = environment_columns(environment_names, cfg.ignore)
        if cfg.hand_features:
            from services.robots.model import load_robot

            self.robot = load_robot(robot_id)
            self.data = self.robot.new_data()
            missing = [j for j in self.robot.joint_names if j not in state_names]
            if missing:
                raise PolicyDataError(f"hand features need the joints {missing} in the state")
            self.joint_cols = [state_names.index(j) for j in self.robot.joint_names]
            self.obj_cols = [
                [environment_names.index(f"{n[:-2]}_{a}") for a in "xyz"]
                for n in environment_names
                if n.endswith("_x")
            ]

    def __call__(self, state: FloatArray, env: FloatArray, t: FloatArray | None = None) -> FloatArray:
        parts = [state[:, self.cols], env[:, self.env_cols]]
        if self.cfg.use_time:
            assert t is not None
            parts.append(np.asarray(t, dtype=np.float64).reshape(-1, 1) / TIME_SCALE_S)
        if self.cfg.hand_features:
            from services.robots.kinematics import ee_pose

            r = self.robot
            hands = np.stack(
                [
                    [
                        ee_pose(r, self.data, r.q((0.0, 0.0, 0.0), q[self.joint_cols]), arm)[:3, 3]
                        for arm in sorted(r.spec.arms)
                    ]
                    for q in state
                ]
            )  # (N, arms, 3) in the base frame
            parts.append(hands.reshape(len(state), -1))
            for cols in self.obj_cols:
                parts.append((env[:, None, cols] - hands).reshape(len(state), -1))
        return np.concatenate(parts, axis=1)


def environment_columns(environment_names: list[str], ignore: tuple[str, ...]) -> list[int]:
    """Indices of the environment-state dimensions the policy observes."""
    return [i for i, n in enumerate(environment_names) if n not in ignore]


def training_arrays(
    data: PolicyDataset, cfg: PolicyConfig, robot_id: str = "tiago_dual"
) -> tuple[FloatArray, FloatArray]:
    """``(X, Y)``: per frame of every episode the observation history (flattened) and the action chunk
    (flattened), as the module docstring says."""
    features = Features(cfg, data.state_names, data.environment_names, robot_id)
    a_cols, s_cols = joint_columns(data.state_names, data.action_names)
    xs, ys = [], []
    for ep in data.episodes:
        n = len(ep.state)
        t = np.arange(n)
        f = features(ep.state, ep.environment_state, t / data.fps)
        hist = np.stack([f[np.clip(t - h, 0, n - 1)] for h in range(cfg.history - 1, -1, -1)], axis=1)
        chunk = np.stack([ep.action[np.clip(t + k, 0, n - 1)] for k in range(cfg.chunk)], axis=1)
        if cfg.relative_joints:
            chunk[:, :, a_cols] -= ep.state[:, None, s_cols]
        xs.append(hist.reshape(n, -1))
        ys.append(chunk.reshape(n, -1))
    return np.concatenate(xs), np.concatenate(ys)


def train_policy(
    data: PolicyDataset,
    cfg: PolicyConfig | None = None,
    log: Callable[[str], None] | None = None,
    robot_id: str = "tiago_dual",
) -> TrainedPolicy:
    """Behaviour cloning of ``data`` (recorded by ``robot_id``; module docstring), deterministic per
    ``cfg.seed`` on the CPU."""
    cfg = cfg or PolicyConfig()
    if not data.episodes:
        raise PolicyDataError("no episodes to train on")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    X, Y = training_arrays(data, cfg, robot_id)
    # the observation normaliser is per frame feature (repeated over the history), the action's per dimension
    n_feat = X.shape[1] // cfg.history
    frame_norm = Normaliser.fit(X[:, -n_feat:])
    obs_norm = Normaliser(np.tile(frame_norm.mean, cfg.history), np.tile(frame_norm.std, cfg.history))
    chunks = Y.reshape(len(Y), cfg.chunk, -1)
    act_norm = Normaliser.fit(chunks[:, 0])
    Xn = torch.as_tensor((X - obs_norm.mean) / obs_norm.std, dtype=torch.float32)
    Yn = torch.as_tensor(((chunks - act_norm.mean) / act_norm.std).reshape(len(Y), -1), dtype=torch.float32)
    net = ChunkMLP(X.shape[1], Y.shape[1], cfg.hidden, cfg.layers)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps))
    )
    losses: list[float] = []
    block: list[float] = []
    t0 = time.process_time()
    for step in range(cfg.steps):
        idx = torch.as_tensor(rng.integers(0, len(Xn), cfg.batch))
        loss = torch.nn.functional.l1_loss(net(Xn[idx]), Yn[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        block.append(loss.item())
        if len(block) == 200 or step == cfg.steps - 1:
            losses.append(float(np.mean(block)))
            block = []
            if log is not None:
                log(f"step {step + 1}/{cfg.steps}: loss {losses[-1]:.4f}")
    return TrainedPolicy(
        cfg,
        net.eval(),
        data.state_names,
        data.action_names,
        data.environment_names,
        obs_norm,
        act_norm,
        robot_id,
        losses,
        time.process_time() - t0,
    )


class ChunkingPolicy:
    """A :class:`TrainedPolicy` stepped closed loop (the harness's ``Policy``): it predicts a chunk every
    step and executes the exponentially weighted average of every chunk's prediction for the step."""

    def __init__(self, trained: TrainedPolicy):
        self.trained = trained
        self.features = Features(
            trained.cfg, trained.state_names, trained.environment_names, trained.robot_id
        )
        self.a_cols, self.s_cols = joint_columns(trained.state_names, trained.action_names)
        self.reset()

    def check_names(self, state: list[str], action: list[str], environment: list[str]) -> None:
        """Refuse an environment whose vectors are laid out unlike the training data's."""
        t = self.trained
        for what, mine, theirs in (
            ("state", t.state_names, state),
            ("action", t.action_names, action),
            ("environment state", t.environment_names, environment),
        ):
            if list(mine) != list(theirs):
                raise PolicyDataError(
                    f"the policy was trained on {what} {mine}, the environment gives {theirs}"
                )

    def reset(self) -> None:
        self.history: list[FloatArray] = []
        self.pending: list[tuple[int, FloatArray]] = []  # (step predicted at, (chunk, A) actions)
        self.step = 0

    def act(self, obs: Any) -> FloatArray:
        t = self.trained
        f = self.features(obs.state[None], obs.environment_state[None], np.array([obs.t]))[0]
        if not self.history:
            self.history = [f] * t.cfg.history
        self.history = [*self.history[1:], f]
        if t.cfg.execution == "commit" and self.pending and self.step - self.pending[-1][0] < t.cfg.chunk:
            s, chunk = self.pending[-1]
            self.step += 1
            return chunk[self.step - 1 - s]
        chunk = self._predict(obs)
        if t.cfg.execution in ("newest", "commit"):
            self.pending = [(self.step, chunk)]
            self.step += 1
            return chunk[0]
        self.pending = [(s, c) for s, c in self.pending if self.step - s < t.cfg.chunk] + [(self.step, chunk)]
        ages = np.array([self.step - s for s, _ in self.pending], dtype=np.float64)
        preds = np.stack([c[self.step - s] for s, c in self.pending])
        # ACT weights the oldest prediction most (w_i = exp(-m i), i = 0 the oldest)
        w = np.exp(-t.cfg.ensemble_decay * (ages.max() - ages))
        self.step += 1
        return (w[:, None] * preds).sum(axis=0) / w.sum()

    def _predict(self, obs: Any) -> FloatArray:
        """The (chunk, A) actions predicted from the current history."""
        t = self.trained
        x = (np.concatenate(self.history) - t.obs_norm.mean) / t.obs_norm.std
        with torch.no_grad():
            y = t.net(torch.as_tensor(x[None], dtype=torch.float32)).numpy()[0].astype(np.float64)
        chunk = y.reshape(t.cfg.chunk, -1) * t.act_norm.std + t.act_norm.mean
        if t.cfg.relative_joints:  # offsets from the joints the chunk was predicted at
            chunk[:, self.a_cols] += obs.state[self.s_cols]
        return chunk
