"""What both LeRobot writers share: one writer object per dataset (``create`` / ``add_episode`` /
``finalize``), episode checks, per-episode and dataset stats, tasks, the WANDA side table, and atomicity.

Everything is written into a hidden sibling folder of the dataset root (``.<name>.partial-<id>``) that
``finalize`` renames to the root; ``abort`` (or an exception inside ``with``) deletes it, so a crash never
leaves a half-written dataset where a reader would take it for a whole one.

Side table ``meta/wanda_episodes.parquet`` (not read by LeRobot, which ignores unknown files): one row per
episode with ``episode_index``, ``task``, ``length``, ``dataset_from_index``, ``dataset_to_index`` and one
column per key of the episodes' ``metadata`` (source demo, world, placement, expansion type, seeds...):
booleans, integers, floats and strings keep their type (integers mixed with floats become floats), anything
else (lists, dicts, mixed types) is stored as JSON text; episodes without a key hold null.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from services.packaging.episodes import Episode, json_metadata
from services.packaging.features import ACTION_KEY, ENV_STATE_KEY, STATE_KEY, DatasetFeatures, PackagingError
from services.packaging.stats import PixelHistogram, Stats, stats_to_json, vector_stats
from services.packaging.videos import VideoFile, check_video, probe, video_histogram

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
WANDA_EPISODES_PATH = "meta/wanda_episodes.parquet"
DEFAULT_CHUNK_SIZE = 1000  # LeRobot's files per chunk folder


@dataclass
class EpisodeRecord:
    """What the writer keeps of an added episode (its frames are already on disk)."""

    index: int
    length: int
    task: str
    task_index: int
    dataset_from_index: int
    stats: dict[str, Stats]
    metadata: dict[str, Any]
    layout: dict[str, Any] = field(default_factory=dict)  # the version's file locations (v3 columns)

    @property
    def dataset_to_index(self) -> int:
        return self.dataset_from_index + self.length


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows))


def _column_values(values: list[Any]) -> pa.Array:
    present = [v for v in values if v is not None]
    kinds = {type(v) for v in present}
    if kinds <= {bool}:
        return pa.array(values, type=pa.bool_())
    if kinds <= {int}:
        return pa.array(values, type=pa.int64())
    if kinds <= {int, float}:
        return pa.array([None if v is None else float(v) for v in values], type=pa.float64())
    if kinds <= {str}:
        return pa.array(values, type=pa.string())
    return pa.array([None if v is None else json.dumps(v, sort_keys=True) for v in values], type=pa.string())


def metadata_table(records: list[EpisodeRecord]) -> pa.Table:
    """The side table (see the module docstring)."""
    columns: dict[str, pa.Array] = {
        "episode_index": pa.array([r.index for r in records], type=pa.int64()),
        "task": pa.array([r.task for r in records], type=pa.string()),
        "length": pa.array([r.length for r in records], type=pa.int64()),
        "dataset_from_index": pa.array([r.dataset_from_index for r in records], type=pa.int64()),
        "dataset_to_index": pa.array([r.dataset_to_index for r in records], type=pa.int64()),
    }
    keys = sorted({k for r in records for k in r.metadata})
    for key in keys:
        name = key if key not in columns else f"metadata.{key}"
        columns[name] = _column_values([r.metadata.get(key) for r in records])
    return pa.table(columns)


def _vector_array(values: np.ndarray) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).ravel(), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def move_into_place(staging: Path, root: Path) -> None:
    """Rename the finished folder ``staging`` to ``root``, replacing an existing ``root`` whole (the old one
    is moved aside first and put back if the rename fails)."""
    old = None
    if root.exists():
        old = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:12]}"
        os.replace(root, old)
    try:
        os.replace(staging, root)
    except BaseException:
        if old is not None:
            os.replace(old, root)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def check_episode(features: DatasetFeatures, episode: Episode) -> dict[str, VideoFile]:
    """``episode`` against the declaration (shapes, names, timestamps, the video keys and each video's
    codec, size, rate and frame count): its probed videos by key, :class:`PackagingError` otherwise."""
    episode.check(features.fps)
    for key, names, given in [
        (STATE_KEY, features.state_names, episode.state_names),
        (ACTION_KEY, features.action_names, episode.action_names),
    ]:
        values = episode.state if key == STATE_KEY else episode.action
        if values.shape[1] != len(names):
            raise PackagingError(f"{key}: {values.shape[1]} columns, the dataset declares {len(names)}")
        if given is not None and list(given) != names:
            raise PackagingError(f"{key}: episode names {list(given)} differ from the dataset's {names}")
    env_names = features.environment_names
    if env_names is not None:
        env = episode.environment_state
        if env is None or env.shape[1] != len(env_names):
            got = "none" if env is None else f"{env.shape[1]} columns"
            raise PackagingError(
                f"{ENV_STATE_KEY}: the episode has {got}, the dataset declares {len(env_names)}"
            )
        if episode.environment_names is not None and list(episode.environment_names) != env_names:
            raise PackagingError(
                f"{ENV_STATE_KEY}: episode names {episode.environment_names} differ from the dataset's "
                f"{env_names}"
            )
    given_videos = {**episode.videos, **episode.depth_videos}
    if set(episode.videos) & set(episode.depth_videos):
        raise PackagingError("a key is both a camera and a depth video")
    missing = [k for k in features.video_keys if k not in given_videos]
    extra = [k for k in given_videos if k not in features.video_keys]
    if missing or extra:
        raise PackagingError(
            f"episode videos {sorted(given_videos)} do not match the declared video features "
            f"{features.video_keys} (missing {missing}, undeclared {extra})"
        )
    wrong_kind = [k for k in episode.videos if k in features.depth_keys] + [
        k for k in episode.depth_videos if k in features.camera_keys
    ]
    if wrong_kind:
        raise PackagingError(f"{wrong_kind}: pass camera videos in 'videos', depth in 'depth_videos'")
    out = {}
    for key in features.video_keys:
        video = probe(given_videos[key])
        check_video(video, features[key], episode.n_frames, features.fps)
        out[key] = video
    return out


class StagedWriter:
    """A dataset written into a hidden staging folder beside :attr:`root` and moved into place whole by
    :meth:`finalize`, so a crash or an :meth:`abort` never leaves a half-written dataset at ``root``. Use
    it as a context manager: finalized on a clean exit, aborted on an exception.

    States: ``open`` -> ``finalized`` | ``aborted``; ``broken`` after a write failed part-way (see
    :meth:`_writing`). Subclasses count their episodes (:meth:`_n_episodes`), write what ends the
    dataset in :meth:`_write_final` and release open files in :meth:`_release`."""

    def __init__(self, root: Path, overwrite: bool = False):
        self.root = Path(root)
        self.overwrite = overwrite
        if self.root.exists() and not overwrite:
            raise PackagingError(f"{self.root} exists; pick a new dataset folder or pass overwrite=True")
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self.staging = self.root.parent / f".{self.root.name}.partial-{uuid.uuid4().hex[:12]}"
        self.staging.mkdir()
        self._state = "open"

    def _check_open(self) -> None:
        if self._state != "open":
            raise PackagingError(f"the writer is {self._state}; create a new one")

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Around every write into :attr:`staging`: an error part-way leaves the writer ``broken``
        (``finalize`` refuses; ``abort`` cleans up)."""
        try:
            yield
        except BaseException:
            self._state = "broken"
            raise

    def _n_episodes(self) -> int:
        raise NotImplementedError

    def _write_final(self) -> None:
        """Write what ends the dataset (metadata, indexes) into :attr:`staging`."""

    def _release(self) -> None:
        """Close what the writer holds open in :attr:`staging` (before it is moved or deleted)."""

    def finalize(self) -> Path:
        """Write what ends the dataset, then move it into place at :attr:`root` (replacing an old one if
        ``overwrite``); returns the root."""
        if self._state != "open":
            raise PackagingError(f"the writer is {self._state}; nothing to finalize")
        if not self._n_episodes():
            raise PackagingError("the dataset has no episodes; add at least one before finalize")
        with self._writing():
            self._write_final()
            self._release()
            move_into_place(self.staging, self.root)
        self._state = "finalized"
        return self.root

    def abort(self) -> None:
        """Delete everything written so far; the dataset root is left as it was."""
        if self._state != "finalized":
            self._release()
            shutil.rmtree(self.staging, ignore_errors=True)
            self._state = "aborted"

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            if self._state == "open":
                self.finalize()
        else:
            self.abort()


class DatasetWriter(StagedWriter, ABC):
    """Base of the LeRobot writers; use a subclass's :meth:`create`."""

    version: ClassVar[str]

    def __init__(
        self,
        root: Path,
        features: DatasetFeatures,
        robot_type: str,
        overwrite: bool = False,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
    ):
        if chunks_size < 1:
            raise PackagingError(f"chunks_size must be >= 1, got {chunks_size}")
        super().__init__(root, overwrite)
        self.features = features
        self.robot_type = robot_type
        self.fps = features.fps
        self.chunks_size = chunks_size
        (self.staging / "meta").mkdir()
        self.tasks: dict[str, int] = {}
        self.episodes: list[EpisodeRecord] = []
        self.total_frames = 0
        self.video_histograms: dict[str, PixelHistogram] = {}

    @classmethod
    def create(cls, root: Path, features: DatasetFeatures, robot_type: str, **options: Any) -> Self:
        """A writer for a new dataset at ``root`` (which must not exist unless ``overwrite=True``)."""
        return cls(Path(root), features, robot_type, **options)

    # ---- episodes -------------------------------------------------------------------------------------
    def add_episode(self, episode: Episode) -> int:
        """Check ``episode`` against the declaration, write its frames and videos; returns its index.

        A :class:`PackagingError` raised by the checks leaves the writer usable (nothing was written);
        an error while writing leaves it unusable (``finalize`` refuses; ``abort`` cleans up).
        """
        self._check_open()
        videos = self._check_episode(episode)
        metadata = json_metadata(dict(episode.metadata))
        index = len(self.episodes)
        task_index = self.tasks.get(episode.task, len(self.tasks))
        table = self._frames_table(episode, index, task_index)
        stats = {f.key: vector_stats(self._column_numpy(table, f.key)) for f in self.features.data_features}
        hists = {}
        for key, video in videos.items():
            hists[key] = video_histogram(video, self.features[key])
            try:
                stats[key] = hists[key].stats()
            except ValueError as exc:
                raise PackagingError(f"{key} ({video.path}): no valid pixels in the sampled frames") from exc
        record = EpisodeRecord(
            index,
            episode.n_frames,
            episode.task,
            task_index,
            self.total_frames,
            stats,
            metadata,
        )
        with self._writing():
            self._write_episode(record, table, videos)
        self.tasks.setdefault(episode.task, task_index)
        for key, hist in hists.items():
            if key in self.video_histograms:
                self.video_histograms[key].merge(hist)
            else:
                self.video_histograms[key] = hist
        self.episodes.append(record)
        self.total_frames += episode.n_frames
        return index

    def _check_episode(self, episode: Episode) -> dict[str, VideoFile]:
        return check_episode(self.features, episode)

    def _frames_table(self, episode: Episode, index: int, task_index: int) -> pa.Table:
        n = episode.n_frames
        columns: dict[str, pa.Array] = {}
        for feature in self.features.data_features:
            key = feature.key
            if key == STATE_KEY:
                columns[key] = _vector_array(episode.state)
            elif key == ACTION_KEY:
                columns[key] = _vector_array(episode.action)
            elif key == ENV_STATE_KEY:
                assert episode.environment_state is not None  # check_episode made sure
                columns[key] = _vector_array(episode.environment_state)
            elif key == "timestamp":
                columns[key] = pa.array(episode.timestamps.astype(np.float32), type=pa.float32())
            elif key == "frame_index":
                columns[key] = pa.array(np.arange(n, dtype=np.int64))
            elif key == "episode_index":
                columns[key] = pa.array(np.full(n, index, dtype=np.int64))
            elif key == "index":
                columns[key] = pa.array(np.arange(self.total_frames, self.total_frames + n, dtype=np.int64))
            elif key == "task_index":
                columns[key] = pa.array(np.full(n, task_index, dtype=np.int64))
            else:
                raise PackagingError(f"{key}: the writers fill only the standard features")
        return pa.table(columns, schema=self.features.arrow_schema())

    @staticmethod
    def _column_numpy(table: pa.Table, key: str) -> np.ndarray:
        column = table.column(key).combine_chunks()
        if pa.types.is_fixed_size_list(column.type):
            width = column.type.list_size
            return np.asarray(column.flatten().to_numpy(zero_copy_only=False)).reshape(-1, width)
        return np.asarray(column.to_numpy(zero_copy_only=False))

    # ---- finishing ------------------------------------------------------------------------------------
    def dataset_stats(self) -> dict[str, Stats]:
        """Stats of every feature over the whole dataset: data columns read back from the written files
        (one feature at a time), videos from the merged per-episode histograms."""
        files = self._data_files()
        out: dict[str, Stats] = {}
        for feature in self.features:
            if feature.is_video:
                out[feature.key] = self.video_histograms[feature.key].stats()
            else:
                table = pa.concat_tables([pq.read_table(p, columns=[feature.key]) for p in files])
                out[feature.key] = vector_stats(self._column_numpy(table, feature.key))
        return out

    def _n_episodes(self) -> int:
        return len(self.episodes)

    def _write_final(self) -> None:
        self._finish_layout()
        write_json(self.staging / STATS_PATH, stats_to_json(self.dataset_stats()))
        pq.write_table(metadata_table(self.episodes), self.staging / WANDA_EPISODES_PATH)
        write_json(self.staging / INFO_PATH, self._info())

    def _base_info(self) -> dict[str, Any]:
        return {
            "codebase_version": self.version,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
        }

    def tasks_in_order(self) -> list[str]:
        return sorted(self.tasks, key=self.tasks.__getitem__)

    # ---- the version's layout -------------------------------------------------------------------------
    @abstractmethod
    def _write_episode(self, record: EpisodeRecord, table: pa.Table, videos: dict[str, VideoFile]) -> None:
        """Write one episode's frames and videos into :attr:`staging`, filling ``record.layout``."""

    @abstractmethod
    def _finish_layout(self) -> None:
        """Flush open files and write tasks and episode metadata."""

    @abstractmethod
    def _data_files(self) -> list[Path]:
        """The data parquet files written so far (after :meth:`_finish_layout`: all of them)."""

    @abstractmethod
    def _info(self) -> dict[str, Any]:
        """``meta/info.json``."""
