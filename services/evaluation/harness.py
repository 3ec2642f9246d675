"""Run a policy closed loop over seeded test configurations of a simulated house and summarise it.

Test configurations come from the engine's own ``configure``
(:func:`services.planning.configure.configure_world`) on the exported layout (the house's true collider, as
``bench/plan.py`` plans in it): object placements in the source task's canonical frames and a robot start,
seeded. Every episode runs in one :class:`~services.evaluation.env.ClosedLoopEnv` (reset per episode), the
policy stepped at the env's rate until the episode ends. The summary is JSON: success rate, mean progress,
per-stage rates, failures by cause and per-episode records; a failure's video (a third-person view,
:meth:`ClosedLoopEnv.render_trace`) goes to ``videos/`` when asked.

Frames: the layout's world frame (z up, metres).
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from services.evaluation.env import (
    PROGRESS_STAGES,
    ClosedLoopEnv,
    DriftConfig,
    EpisodeStatus,
    Observation,
)
from services.geometry.transforms import base_matrix, base_of_matrix
from services.packaging.episodes import episode_from_trajectory
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory, resample
from services.robots.model import Robot

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class Policy(Protocol):
    """What the harness steps: ``reset`` at an episode's start, then one action per observation."""

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> FloatArray: ...


@dataclass(frozen=True)
class EvalConfiguration:
    """One test: task objects' poses (name -> ``T_world_canon``), the robot's start base, and the seed."""

    index: int
    placement: dict[str, FloatArray]
    start_base: FloatArray
    seed: int

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "seed": self.seed,
            "start_base": np.round(self.start_base, 4).tolist(),
            "placement": {k: np.round(T[:3, 3], 4).tolist() for k, T in self.placement.items()},
        }


def eval_configurations(
    source: SourceTask, robot: Robot, layout_id: int, n: int, seed: int
) -> list[EvalConfiguration]:
    """``n`` seeded test configurations of house layout ``layout_id`` for ``source``'s task, made by
    ``configure`` on the exported layout (module docstring); fewer when configure finds fewer."""
    from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
    from services.planning.configure import configure_world, source_approaches, torso_height_windows
    from services.planning.planner import PlannerConfig, base_radius, build_planning_world, swept_radius
    from services.reconstruction.importers import import_splat_world
    from services.robots.model import load_robot
    from services.spec import PlanningSpec

    with tempfile.TemporaryDirectory(prefix="wanda-eval-world-") as tmp:
        export_world(layout_id, Path(tmp))
        mesh = import_splat_world(Path(tmp) / SPLATS, Path(tmp) / COLLIDER, metres_per_unit=1.0).mesh
    world = build_planning_world(
        f"sim_layout/{layout_id}", mesh, robot, PlannerConfig.from_spec(PlanningSpec())
    )
    confs = configure_world(
        source,
        mesh,
        world.grid,
        swept_radius(robot, robot.new_data(), robot.navigation_joints()),
        n,
        np.random.default_rng([9127, layout_id, seed]),
        robot_radius_floor_m=base_radius(robot),
        height_windows=torso_height_windows(robot, source),
        approach=source_approaches(source, load_robot(source.robot_id)),
    ).configurations
    out = []
    for i, conf in enumerate(confs[:n]):
        placement = {
            source.contacts[k].object: np.asarray(T, dtype=np.float64) for k, T in conf["placement"].items()
        }
        out.append(
            EvalConfiguration(
                i, placement, np.asarray(conf["start_base"], dtype=np.float64), seed * 100003 + i
            )
        )
    return out


class ActionReplay:
    """A "policy" that plays recorded actions (N, A) open loop, then holds: the last joint targets and
    closures, the base at rest."""

    def __init__(self, actions: FloatArray, n_joints: int):
        self.actions = np.asarray(actions, dtype=np.float64)
        self.n_joints = n_joints
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def act(self, obs: Observation) -> FloatArray:
        a = self.actions[min(self.k, len(self.actions) - 1)].copy()
        if self.k >= len(self.actions) - 1:
            a[self.n_joints : self.n_joints + 3] = 0.0
        self.k += 1
        return a


def replay_trajectory(
    env: ClosedLoopEnv, traj: Trajectory, source: SourceTask, T_world_frame: FloatArray | None = None
) -> EpisodeStatus:
    """Execute a planned trajectory's actions open loop in the simulated house, from its own first frame
    (objects where the trajectory has them then: Corrective State Expansion may have moved an object off the
    configured placement) and start: does what WANDA generated work in the true world? ``T_world_frame`` maps
    the trajectory's world frame into the layout's (a source world's is the demo's odometry frame,
    ``T_world_odom``)."""
    T = np.eye(4) if T_world_frame is None else np.asarray(T_world_frame, dtype=np.float64)
    t = resample(traj, env.cfg.fps)
    ep = episode_from_trajectory(t, {}, source.instruction)
    task_objects = {c.object for c in source.contacts}
    placement = {name: T @ poses[0] for name, poses in t.objects.items() if name in task_objects}
    conf = EvalConfiguration(0, placement, base_of_matrix(T @ base_matrix(t.base[0])), 0)
    actions = np.asarray(ep.action, dtype=np.float64)
    return run_episode(env, ActionReplay(actions, env.robot.n_joints), conf, None, t.joints[0])


@dataclass
class EpisodeResult:
    """One episode's outcome."""

    index: int
    success: bool
    progress: float
    stages: dict[str, bool]
    failure: str | None
    detail: str
    steps: int
    duration_s: float
    video: str | None = None


def run_episode(
    env: ClosedLoopEnv,
    policy: Policy,
    conf: EvalConfiguration,
    drift: DriftConfig | None = None,
    start_joints: FloatArray | None = None,
) -> EpisodeStatus:
    """One closed-loop episode of ``policy`` from ``conf`` (the env's status when it ended)."""
    obs = env.reset(conf.placement, conf.start_base, start_joints, conf.seed, drift)
    policy.reset()
    while not env.status.done:
        obs = env.step(policy.act(obs))
    return env.status


def evaluate(
    env: ClosedLoopEnv,
    policy: Policy,
    confs: list[EvalConfiguration],
    drift: DriftConfig | None = None,
    video_dir: Path | None = None,
    max_videos: int = 4,
    start_joints: FloatArray | None = None,
    progress: Callable[[int, EpisodeResult], None] | None = None,
) -> dict[str, Any]:
    """Every configuration once (module docstring); the summary as a JSON-ready dict. Up to ``max_videos``
    failures get a video in ``video_dir``."""
    results: list[EpisodeResult] = []
    t0 = time.process_time()
    videos = 0
    for conf in confs:
        st = run_episode(env, policy, conf, drift, start_joints)
        res = EpisodeResult(
            conf.index, st.success, st.progress, dict(st.stages), st.failure, st.detail, env.steps, env.t
        )
        if not st.success and video_dir is not None and videos < max_videos:
            res.video = str(
                write_episode_video(env, Path(video_dir) / f"episode_{conf.index:03d}_{st.failure}.mp4")
            )
            videos += 1
        results.append(res)
        if progress is not None:
            progress(len(results), res)
    return summarise(results, confs, drift, time.process_time() - t0)


def summarise(
    results: list[EpisodeResult], confs: list[EvalConfiguration], drift: DriftConfig | None, cpu_s: float
) -> dict[str, Any]:
    n = len(results)
    return {
        "episodes": n,
        "success_rate": round(sum(r.success for r in results) / n, 4) if n else None,
        "mean_progress": round(float(np.mean([r.progress for r in results])), 4) if n else None,
        "stages": {
            s: round(sum(r.stages[s] for r in results) / n, 4) if n else None for s in PROGRESS_STAGES
        },
        "failures": dict(Counter(r.failure for r in results if r.failure)),
        "drift": asdict(drift) if drift is not None else None,
        "cpu_s": round(cpu_s, 2),
        "per_episode": [
            {**asdict(r), "configuration": c.to_json()} for r, c in zip(results, confs, strict=True)
        ],
    }


def write_episode_video(
    env: ClosedLoopEnv, path: Path, width: int = 320, height: int = 240, max_frames: int = 200
) -> Path:
    """The episode just run, as an H.264 video from behind the robot: at most ``max_frames`` frames, evenly
    spaced (rendering is the cost: tens of ms a frame), played at the rate that keeps the episode's length."""
    from services.rendering.video import CameraVideoWriter, draw_label

    path.parent.mkdir(parents=True, exist_ok=True)
    every = max(1, -(-len(env.trace) // max_frames))
    frames = env.render_trace(width, height, every)
    with CameraVideoWriter(path, width, height, env.cfg.fps / every) as w:
        for k, frame in enumerate(frames):
            w.add(draw_label(frame, f"t {k * every / env.cfg.fps:5.1f} s  {env.status.failure or 'success'}"))
    return path


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(summary, indent=2))
