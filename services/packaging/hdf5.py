"""robomimic-style HDF5 datasets (what robomimic's ``SequenceDataset`` reads, and the codebases that load
robomimic files): one file ``dataset.hdf5`` per dataset, every episode's frames decoded into it. (The
original ACT repository reads another layout, one ``episode_<i>.hdf5`` per episode; this is not it.)

::

    data/                      attrs: total (frames), env_args (JSON), fps, robot_type, state_names,
                               action_names, tasks, obs_keys (JSON), format, format_version
    data/demo_<i>/             attrs: num_samples, ep_meta (JSON {"lang": task}), metadata (JSON)
        actions                (N, A) float32: the episode's action vector (names: data.attrs["action_names"])
        rewards                (N,) float32 zeros (demonstrations carry no reward)
        dones                  (N,) int64, 1 on the last frame
        obs/state              (N, S) float32: the episode's state vector (data.attrs["state_names"])
        obs/environment_state  (N, E) float32: the task objects in the base frame, when the dataset has it
        obs/<camera>_image     (N, H, W, 3) uint8 RGB, decoded from the camera video
        obs/<camera>_depth     (N, H, W, 1) uint16 millimetres (0 = no reading), attr unit "mm"; depth only
    mask/train                 names of every demo (bytes), robomimic's filter key for training

Frame ``i`` of a demo is at ``t = i / fps`` s. State and action are :mod:`services.packaging.episodes`'s
vectors (base pose in the episode's world frame, base twist in the base frame). ``metadata`` is the
episode's record (source demo, world, trajectory, placement, expansion type, seeds, segments...) as one JSON
object, to filter demos on. Images are gzip-compressed, one chunk per frame, so reading a frame decompresses
only that frame. There is no ``next_obs`` (robomimic's BC configs set ``hdf5_load_next_obs=False``; its
offline-RL algorithms need it) and no simulator ``states``; ``env_args`` names no robomimic environment
type, so train with rollouts off.

The file is written in a hidden sibling folder of the dataset root (``.<name>.partial-<id>``) renamed to the
root on ``finalize``, as the LeRobot writers do: a crash never leaves a ``dataset.hdf5`` behind.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np
from numpy.typing import NDArray

from services.demo.media import MediaError, iter_video
from services.packaging.episodes import Episode, json_metadata
from services.packaging.features import (
    DEPTH_PREFIX,
    ENV_STATE_KEY,
    IMAGE_PREFIX,
    STATE_KEY,
    DatasetFeatures,
    PackagingError,
)
from services.packaging.videos import VideoFile
from services.packaging.writer import StagedWriter, check_episode
from services.rendering.video import iter_depth_video

HDF5_FILE = "dataset.hdf5"
FORMAT = "wanda-robomimic-hdf5"
FORMAT_VERSION = 1
DEFAULT_COMPRESSION_LEVEL = 4  # gzip 0-9: 4 is most of level 9's size at a fraction of its time


def obs_key(feature_key: str) -> str:
    """The ``obs/`` name of a feature: ``state``, ``<camera>_image``, ``<camera>_depth``."""
    if feature_key == STATE_KEY:
        return "state"
    if feature_key == ENV_STATE_KEY:
        return "environment_state"
    if feature_key.startswith(IMAGE_PREFIX):
        return feature_key[len(IMAGE_PREFIX) :] + "_image"
    if feature_key.startswith(DEPTH_PREFIX):
        return feature_key[len(DEPTH_PREFIX) :] + "_depth"
    raise PackagingError(f"{feature_key}: no HDF5 observation for this feature")


def demo_name(index: int) -> str:
    """robomimic's demo group name (its loader sorts demos by the number after ``demo_``)."""
    return f"demo_{index}"


def _json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, ensure_ascii=False)


class Hdf5Writer(StagedWriter):
    """Writes a robomimic-style HDF5 dataset (module docstring): ``create`` / ``add_episode`` / ``finalize``
    (or ``with``: finalized on a clean exit, aborted on an exception), like the LeRobot writers."""

    version = "hdf5"

    def __init__(
        self,
        root: Path,
        features: DatasetFeatures,
        robot_type: str,
        overwrite: bool = False,
        compression_level: int = DEFAULT_COMPRESSION_LEVEL,
    ):
        if not 0 <= compression_level <= 9:
            raise PackagingError(f"compression_level must be a gzip level 0-9, got {compression_level}")
        super().__init__(root, overwrite)
        self.features = features
        self.robot_type = robot_type
        self.fps = features.fps
        self.compression_level = compression_level
        # distinct by construction: "state", "<camera>_image", "<camera>_depth"
        self.obs_keys = {STATE_KEY: obs_key(STATE_KEY), **{k: obs_key(k) for k in features.video_keys}}
        if ENV_STATE_KEY in features:
            self.obs_keys[ENV_STATE_KEY] = obs_key(ENV_STATE_KEY)
        self._file = h5py.File(self.staging / HDF5_FILE, "w")
        self._data = self._file.create_group("data")
        self.tasks: list[str] = []
        self.n_episodes = 0
        self.total_frames = 0

    @classmethod
    def create(cls, root: Path, features: DatasetFeatures, robot_type: str, **options: Any) -> Self:
        """A writer for a new dataset folder ``root`` (which must not exist unless ``overwrite=True``); the
        file is ``root / "dataset.hdf5"``."""
        return cls(Path(root), features, robot_type, **options)

    @property
    def path(self) -> Path:
        """Where the file is once finalized."""
        return self.root / HDF5_FILE

    # ---- episodes -------------------------------------------------------------------------------------
    def add_episode(self, episode: Episode) -> int:
        """Check ``episode`` against the declaration, write its arrays and decoded frames as the next
        ``demo_<i>``; returns ``i``.

        A :class:`PackagingError` raised by the checks leaves the writer usable (nothing was written);
        an error while writing leaves it unusable (``finalize`` refuses; ``abort`` cleans up).
        """
        self._check_open()
        videos = check_episode(self.features, episode)
        metadata = json_metadata(dict(episode.metadata))
        index = self.n_episodes
        with self._writing():
            self._write_demo(index, episode, metadata, videos)
        if episode.task not in self.tasks:
            self.tasks.append(episode.task)
        self.n_episodes += 1
        self.total_frames += episode.n_frames
        return index

    def _write_demo(
        self, index: int, episode: Episode, metadata: dict[str, Any], videos: dict[str, VideoFile]
    ) -> None:
        n = episode.n_frames
        demo = self._data.create_group(demo_name(index))
        demo.attrs["num_samples"] = n
        demo.attrs["ep_meta"] = _json({"lang": episode.task})
        demo.attrs["metadata"] = _json(metadata)
        demo.create_dataset("actions", data=np.asarray(episode.action, dtype=np.float32))
        demo.create_dataset("rewards", data=np.zeros(n, dtype=np.float32))
        dones = np.zeros(n, dtype=np.int64)
        dones[-1] = 1
        demo.create_dataset("dones", data=dones)
        obs = demo.create_group("obs")
        obs.create_dataset(self.obs_keys[STATE_KEY], data=np.asarray(episode.state, dtype=np.float32))
        if ENV_STATE_KEY in self.obs_keys and episode.environment_state is not None:
            obs.create_dataset(
                self.obs_keys[ENV_STATE_KEY], data=np.asarray(episode.environment_state, dtype=np.float32)
            )
        for key, video in videos.items():
            depth = key in self.features.depth_keys
            shape = (n, video.height, video.width, 1 if depth else 3)
            dataset = obs.create_dataset(
                self.obs_keys[key],
                shape=shape,
                dtype=np.uint16 if depth else np.uint8,
                chunks=(1, *shape[1:]),
                compression="gzip",
                compression_opts=self.compression_level,
            )
            if depth:
                dataset.attrs["unit"] = "mm"
            frames: Iterator[NDArray[Any]] = iter_depth_video(video.path) if depth else iter_video(video.path)
            decoded = 0
            try:
                for i, frame in enumerate(frames):
                    if i >= n:
                        raise PackagingError(f"{key} ({video.path}): more than {n} frames decoded")
                    dataset[i] = frame[..., None] if depth else frame
                    decoded += 1
            except MediaError as exc:
                raise PackagingError(f"{key}: {exc}") from exc
            if decoded != n:
                raise PackagingError(f"{key} ({video.path}): decoded {decoded} of {n} frames")

    # ---- finishing ------------------------------------------------------------------------------------
    def env_args(self) -> dict[str, Any]:
        """robomimic's ``env_args``: no robomimic environment (``type`` null); ``env_kwargs`` describe the
        data (robot, rate, observation keys and shapes, state and action names)."""
        return {
            "env_name": f"wanda/{self.robot_type}",
            "type": None,
            "env_kwargs": {
                "robot_type": self.robot_type,
                "fps": self.fps,
                "obs_shapes": {
                    self.obs_keys[STATE_KEY]: [len(self.features.state_names)],
                    **{
                        self.obs_keys[k]: list(self.features[k].shape)
                        for k in (ENV_STATE_KEY,)
                        if k in self.obs_keys
                    },
                    **{self.obs_keys[k]: list(self.features[k].shape) for k in self.features.video_keys},
                },
                "state_names": self.features.state_names,
                "action_names": self.features.action_names,
                "environment_names": self.features.environment_names,
            },
        }

    def _n_episodes(self) -> int:
        return self.n_episodes

    def _write_final(self) -> None:
        """The dataset attributes and the ``mask/train`` filter key (robomimic's)."""
        attrs = self._data.attrs
        attrs["total"] = self.total_frames
        attrs["env_args"] = _json(self.env_args())
        attrs["format"] = FORMAT
        attrs["format_version"] = FORMAT_VERSION
        attrs["robot_type"] = self.robot_type
        attrs["fps"] = self.fps
        attrs["state_names"] = _json(self.features.state_names)
        attrs["action_names"] = _json(self.features.action_names)
        attrs["tasks"] = _json(self.tasks)
        attrs["obs_keys"] = _json(self.obs_keys)
        names = [demo_name(i) for i in range(self.n_episodes)]
        self._file.create_group("mask").create_dataset("train", data=np.array(names, dtype="S"))

    def _release(self) -> None:
        if self._file:  # h5py: falsy once closed
            self._file.close()
