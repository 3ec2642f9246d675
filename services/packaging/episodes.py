"""One dataset episode as the writers take it, and the conversion from a planned (resampled) trajectory.

State and action of a trajectory (per frame ``i``, at ``t = i / fps``):

* ``observation.state`` = joint positions (``joint_names``, rad or m) + base pose ``(base_x, base_y,
  base_yaw)`` in the trajectory's world frame (m, rad, yaw wrapped to ``[-pi, pi)``) + gripper closure
  ``gripper_<arm>`` per arm (sorted by arm name).
* ``action`` = next joint targets (``joints[i + 1]``, the last repeated) + base-frame twist ``(base_vx,
  base_vy, base_wz)`` from ``base[i]`` to ``base[i + 1]`` (m/s, rad/s; zero on the last frame) + next gripper
  closure ``gripper_<arm>``: :meth:`Trajectory.action_joints`, :meth:`~Trajectory.action_base`,
  :meth:`~Trajectory.action_gripper`.
* ``observation.environment_state`` = per task object (sorted by name) its pose in the robot's base frame
  ``T_base_obj = inv(T_world_base) @ T_world_obj`` as ``(<obj>_x, <obj>_y, <obj>_z, <obj>_cos_yaw,
  <obj>_sin_yaw)`` (m; yaw of the object's x axis about the base's z): :func:`environment_state`, which the
  closed-loop evaluation (:mod:`services.evaluation`) computes the same way from the simulator.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.packaging.features import PackagingError
from services.planning.trajectory import Trajectory

BASE_POSE_NAMES = ("base_x", "base_y", "base_yaw")
BASE_TWIST_NAMES = ("base_vx", "base_vy", "base_wz")
OBJECT_POSE_FIELDS = ("x", "y", "z", "cos_yaw", "sin_yaw")
FloatArray = NDArray[np.float64]
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobot's default tolerance_s for frame timestamps


@dataclass
class Episode:
    """One episode: ``N`` frames of state, action and per-camera video, one task instruction.

    ``videos`` / ``depth_videos`` map feature keys (``observation.images.<camera>`` /
    ``observation.depth.<camera>``) to video files of exactly ``N`` frames (RGB: H.264 or AV1 yuv420p MP4;
    depth: FFV1 uint16 mm, :class:`services.rendering.video.DepthVideoWriter`). ``timestamps`` are seconds
    from the episode start, frame ``i`` at ``i / fps``. ``metadata`` (JSON-like values) goes to the
    dataset's per-episode side table for filtering (source demo, world, placement, expansion, seeds).
    ``state_names`` / ``action_names``, when given, must equal the dataset's declaration.
    """

    state: NDArray[np.float32]  # (N, S)
    action: NDArray[np.float32]  # (N, A)
    timestamps: NDArray[np.float64]  # (N,)
    task: str
    videos: dict[str, Path]
    depth_videos: dict[str, Path] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    state_names: list[str] | None = None
    action_names: list[str] | None = None
    environment_state: NDArray[np.float32] | None = None  # (N, E)
    environment_names: list[str] | None = None

    @property
    def n_frames(self) -> int:
        return int(len(self.state))

    def check(self, fps: int) -> None:
        """Shapes, finiteness, timestamps at ``i / fps`` and a task: :class:`PackagingError` otherwise."""
        n = self.n_frames
        problems = []
        if n < 1:
            problems.append("the episode has no frames")
        if self.state.ndim != 2 or self.action.ndim != 2:
            problems.append(f"state {self.state.shape} and action {self.action.shape} must be (N, D)")
        elif len(self.action) != n:
            problems.append(f"{len(self.action)} action rows for {n} state rows")
        if self.timestamps.shape != (n,):
            problems.append(f"timestamps {self.timestamps.shape} != ({n},)")
        elif n and np.max(np.abs(self.timestamps - np.arange(n) / fps)) > TIMESTAMP_TOLERANCE_S:
            problems.append(
                f"timestamps are not i / {fps} s (constant-rate video frames); resample to {fps} fps"
            )
        if not (np.all(np.isfinite(self.state)) and np.all(np.isfinite(self.action))):
            problems.append("state or action has non-finite values")
        env = self.environment_state
        if env is not None:
            if env.ndim != 2 or len(env) != n:
                problems.append(f"environment state {env.shape} must be ({n}, E)")
            elif self.environment_names is not None and len(self.environment_names) != env.shape[1]:
                problems.append(f"{len(self.environment_names)} environment names for {env.shape[1]} columns")
            elif not np.all(np.isfinite(env)):
                problems.append("environment state has non-finite values")
        if (
            self.state_names is not None
            and self.state.ndim == 2
            and len(self.state_names) != self.state.shape[1]
        ):
            problems.append(f"{len(self.state_names)} state names for {self.state.shape[1]} columns")
        if (
            self.action_names is not None
            and self.action.ndim == 2
            and len(self.action_names) != self.action.shape[1]
        ):
            problems.append(f"{len(self.action_names)} action names for {self.action.shape[1]} columns")
        if not isinstance(self.task, str) or not self.task.strip():
            problems.append("the task instruction is empty")
        if problems:
            raise PackagingError("episode: " + "; ".join(problems))


def state_names(traj: Trajectory) -> list[str]:
    """Names of :func:`episode_from_trajectory`'s state dimensions."""
    return [*traj.joint_names, *BASE_POSE_NAMES, *(f"gripper_{a}" for a in sorted(traj.grippers))]


def action_names(traj: Trajectory) -> list[str]:
    """Names of :func:`episode_from_trajectory`'s action dimensions."""
    return [*traj.joint_names, *BASE_TWIST_NAMES, *(f"gripper_{a}" for a in sorted(traj.grippers))]


def environment_names(objects: list[str]) -> list[str]:
    """Names of :func:`environment_state`'s dimensions for ``objects`` (sorted by name there)."""
    return [f"{o}_{f}" for o in sorted(objects) for f in OBJECT_POSE_FIELDS]


def environment_state(base: NDArray[np.float64], objects: Mapping[str, NDArray[np.float64]]) -> FloatArray:
    """(N, 5 * objects) poses of ``objects`` (name -> (N, 4, 4) ``T_world_obj``) in the base frame of the
    planar ``base`` poses (N, 3), laid out as the module docstring says. Pure."""
    b = np.atleast_2d(np.asarray(base, dtype=np.float64))
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    cols = []
    for name in sorted(objects):
        T = np.asarray(objects[name], dtype=np.float64).reshape(-1, 4, 4)
        dx, dy = T[:, 0, 3] - b[:, 0], T[:, 1, 3] - b[:, 1]
        # the object's x axis turned into the base frame: its yaw relative to the base's heading
        ax, ay = T[:, 0, 0], T[:, 1, 0]
        yaw = np.arctan2(ay, ax) - b[:, 2]
        cols += [c * dx + s * dy, -s * dx + c * dy, T[:, 2, 3], np.cos(yaw), np.sin(yaw)]
    return np.stack(cols, axis=1) if cols else np.zeros((len(b), 0))


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON-like")


def json_metadata(value: Any) -> Any:
    """``value`` as plain JSON values (numpy arrays and scalars to lists and numbers, paths to text, tuples
    to lists, keys to text); :class:`PackagingError` for anything else."""
    try:
        return json.loads(json.dumps(value, default=_json_default))
    except (TypeError, ValueError) as exc:
        raise PackagingError(f"episode metadata must be JSON-like values: {exc}") from exc


def episode_from_trajectory(
    traj: Trajectory,
    videos: Mapping[str, Path],
    task: str,
    metadata: Mapping[str, Any] | None = None,
    depth_videos: Mapping[str, Path] | None = None,
) -> Episode:
    """The episode of a trajectory already resampled to the dataset rate (``resample(traj, fps)``), whose
    videos have ``traj.n_frames`` frames each (keys as in :class:`Episode`).

    State and action are laid out as the module docstring says (base pose in the world frame of
    ``traj.world``, base twist in the base frame). ``metadata`` is the trajectory's own record (``robot_id``,
    ``world``, ``seed``, ``placement``, ``segments``, ``n_frames``) updated with the caller's entries (source
    demo, scene, expansion type, seeds), which win on equal keys. Pure: reads no file.
    """
    arms = sorted(traj.grippers)
    n = traj.n_frames
    grip = np.stack([traj.grippers[a] for a in arms], axis=1) if arms else np.zeros((n, 0))
    next_grip_by_arm = traj.action_gripper()
    next_grip = np.stack([next_grip_by_arm[a] for a in arms], axis=1) if arms else np.zeros((n, 0))
    base = np.array(traj.base, dtype=np.float64)
    base[:, 2] = (base[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    state = np.concatenate([traj.joints, base, grip], axis=1).astype(np.float32)
    action = np.concatenate([traj.action_joints(), traj.action_base(), next_grip], axis=1).astype(np.float32)
    own = {
        "robot_id": traj.robot_id,
        "world": traj.world,
        "seed": int(traj.seed),
        "n_frames": n,
        "fps": float(traj.fps),
        "placement": json_metadata(traj.placement),
        "segments": [
            {"kind": s.kind, "start": s.start, "end": s.end, "label": s.label, "arms": list(s.arms)}
            for s in traj.segments
        ],
    }
    if traj.feasibility:
        own["feasibility"] = json_metadata(traj.feasibility)
    env = environment_state(traj.base, traj.objects).astype(np.float32) if traj.objects else None
    return Episode(
        state=state,
        action=action,
        timestamps=np.arange(n, dtype=np.float64) / traj.fps,
        task=task,
        videos={k: Path(v) for k, v in videos.items()},
        depth_videos={k: Path(v) for k, v in (depth_videos or {}).items()},
        metadata={**own, **json_metadata(dict(metadata or {}))},
        state_names=state_names(traj),
        action_names=action_names(traj),
        environment_state=env,
        environment_names=environment_names(list(traj.objects)) if traj.objects else None,
    )
