"""Pick the writer of a dataset layout: LeRobot v3.0 (LeRobot's own, the default), LeRobot v2.1 (openpi) or
robomimic-style HDF5."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

from services.packaging.episodes import episode_from_trajectory
from services.packaging.features import DatasetFeatures, PackagingError, dataset_features
from services.packaging.hdf5 import Hdf5Writer
from services.packaging.lerobot_v2 import LeRobotV2Writer
from services.packaging.lerobot_v3 import LeRobotV3Writer
from services.packaging.writer import DatasetWriter
from services.planning.trajectory import Trajectory, resample

LeRobotVersion = Literal["v3.0", "v2.1"]
DatasetLayout = Literal["v3.0", "v2.1", "hdf5"]
# every writer has create / add_episode / finalize / abort and is a context manager
Writer = DatasetWriter | Hdf5Writer
WRITERS: dict[str, type[DatasetWriter] | type[Hdf5Writer]] = {
    "v3.0": LeRobotV3Writer,
    "v2.1": LeRobotV2Writer,
    "hdf5": Hdf5Writer,
}


def create_writer(
    root: Path, features: DatasetFeatures, robot_type: str, version: DatasetLayout = "v3.0", **options: Any
) -> Writer:
    """A writer for a new dataset at ``root`` in layout ``version``; ``options`` go to its ``create``."""
    if version not in WRITERS:
        raise PackagingError(f"unknown dataset layout {version!r}; use one of {sorted(WRITERS)}")
    return WRITERS[version].create(Path(root), features, robot_type, **options)


def write_state_dataset(
    root: Path,
    trajectories: Iterable[Trajectory],
    fps: float,
    task: str,
    robot_type: str,
    version: DatasetLayout = "v3.0",
) -> Path:
    """A dataset of ``trajectories`` without videos, for state-based policies: state, action and the
    environment state (the task objects in the base frame) at ``fps``, one episode per trajectory, each
    resampled to ``fps``. Returns ``root``."""
    episodes = []
    for k, traj in enumerate(trajectories):
        episodes.append(episode_from_trajectory(resample(traj, fps), {}, task, {"trajectory": k}))
    if not episodes:
        raise PackagingError("no trajectories to write")
    first = episodes[0]
    assert first.state_names is not None and first.action_names is not None
    features = dataset_features(
        fps, first.state_names, first.action_names, {}, environment_names=first.environment_names
    )
    with create_writer(root, features, robot_type, version) as writer:
        for ep in episodes:
            writer.add_episode(ep)
        writer.finalize()
    return Path(root)
