"""Read one episode of a LeRobot dataset (layouts v2.0/v2.1 and v3.0) without the lerobot package.

v2.x: ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet
and one MP4 per episode and camera (paths from ``info.json``'s ``data_path`` /
``video_path`` templates, ``episode_chunk = episode_index // chunks_size``).

v3.0: ``meta/episodes/chunk-*/file-*.parquet`` (one row per episode with
``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
``dataset_to_index`` and per video key ``videos/<key>/chunk_index``,
``/file_index``, ``/from_timestamp``, ``/to_timestamp``), ``meta/tasks.parquet``,
and data/video files holding many episodes each.

Problems are located relative to the dataset root (``meta/info.json``, ...).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from services.demo.media import RGBImage, iter_video_timed
from services.demo.problems import Problem

V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")


class LeRobotFormatError(Exception):
    """The dataset is not a readable LeRobot dataset (or lacks the episode); ``problems`` say where."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        super().__init__("; ".join(str(p) for p in problems))


def _fail(where: str, problem: str, hint: str) -> LeRobotFormatError:
    return LeRobotFormatError([Problem(where, problem, hint)])


@dataclass(frozen=True)
class EpisodeVideo:
    """Where one camera's frames of the episode are: ``path`` from ``from_s`` (inclusive) to ``to_s``."""

    key: str
    path: Path
    relative: str
    from_s: float = 0.0
    to_s: float | None = None


@dataclass
class LeRobotEpisode:
    root: Path
    version: str
    index: int
    fps: float
    info: dict[str, Any]
    data: pa.Table  # this episode's rows, ordered by frame_index
    data_relative: str
    tasks: list[str] = field(default_factory=list)
    videos: dict[str, EpisodeVideo] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.data.num_rows)

    @property
    def features(self) -> dict[str, Any]:
        return dict(self.info.get("features", {}))

    def feature_names(self, key: str) -> list[str]:
        """The ``names`` of a vector feature, flattened (list, nested list or ``{"motors": [...]}`` form)."""
        feature = self.features.get(key)
        if feature is None:
            raise _fail("meta/info.json", f"no feature {key!r}", f"use one of {sorted(self.features)}")
        names = feature.get("names")
        if isinstance(names, dict):
            names = [n for v in names.values() for n in (v if isinstance(v, list) else [v])]
        flat: list[str] = []
        stack = list(names or [])[::-1]
        while stack:
            item = stack.pop()
            if isinstance(item, list):
                stack.extend(item[::-1])
            else:
                flat.append(str(item))
        if not flat:
            raise _fail(
                f"meta/info.json:features.{key}.names", "no names", "the feature needs per-dimension names"
            )
        return flat

    def feature_values(self, key: str) -> NDArray[np.float64]:
        """Feature ``key`` of every frame as an ``(N, D)`` float64 array."""
        if key not in self.data.column_names:
            raise _fail(self.data_relative, f"no column {key!r}", f"columns are {self.data.column_names}")
        column = self.data.column(key).combine_chunks()
        n = self.data.num_rows
        if (
            pa.types.is_list(column.type)
            or pa.types.is_fixed_size_list(column.type)
            or pa.types.is_large_list(column.type)
        ):
            values = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
            if n and values.size % n:
                raise _fail(self.data_relative, f"column {key!r} has rows of different lengths", "")
            return values.reshape(n, -1 if n else 0)
        return np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(n, 1)

    def timestamps(self) -> NDArray[np.float64]:
        if "timestamp" in self.data.column_names:
            return np.asarray(self.data.column("timestamp").to_numpy(zero_copy_only=False), dtype=np.float64)
        return np.arange(self.length) / self.fps

    def video_frames(self, key: str) -> Iterator[RGBImage]:
        """The episode's frames of video ``key`` in order (at most :attr:`length`), RGB uint8."""
        video = self.videos[key]
        half = 0.5 / self.fps
        count = 0
        for t, rgb in iter_video_timed(video.path, start_s=max(0.0, video.from_s - 1.0)):
            if t < video.from_s - half:
                continue
            if (video.to_s is not None and t >= video.to_s - half) or count >= self.length:
                break
            count += 1
            yield rgb


def _read_json(root: Path, rel: str) -> Any:
    try:
        return json.loads((root / rel).read_text())
    except FileNotFoundError as exc:
        raise _fail(rel, "missing", "is this the root folder of a LeRobot dataset?") from exc
    except (OSError, ValueError) as exc:
        raise _fail(rel, f"unreadable JSON ({exc})", "repair the file") from exc


def _read_jsonl(root: Path, rel: str) -> list[dict[str, Any]]:
    path = root / rel
    if not path.is_file():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                row = json.loads(line)
            except ValueError as exc:
                raise _fail(f"{rel}:line {i + 1}", f"not JSON ({exc})", "repair the line") from exc
            if isinstance(row, dict):
                rows.append(row)
    return rows


def _read_parquet(root: Path, rel: str) -> pa.Table:
    try:
        return pq.read_table(root / rel)
    except FileNotFoundError as exc:
        raise _fail(rel, "missing", "the dataset is incomplete") from exc
    except Exception as exc:  # pyarrow raises several unrelated types for damaged files
        raise _fail(rel, f"unreadable parquet ({type(exc).__name__}: {exc})", "re-download the file") from exc


def _video_keys(info: dict[str, Any]) -> list[str]:
    return [
        k for k, f in info.get("features", {}).items() if isinstance(f, dict) and f.get("dtype") == "video"
    ]


def _episode_rows(table: pa.Table, episode: int, rel: str) -> pa.Table:
    if "episode_index" not in table.column_names:
        raise _fail(rel, "no episode_index column", "the file is not LeRobot episode data")
    rows = table.filter(pc.equal(table.column("episode_index"), episode))
    if "frame_index" in rows.column_names:
        rows = rows.sort_by("frame_index")
    return rows


def _tasks_from_index(root: Path, version: str, data: pa.Table) -> list[str]:
    if "task_index" not in data.column_names or data.num_rows == 0:
        return []
    wanted = sorted({int(v) for v in data.column("task_index").to_pylist() if v is not None})
    names: dict[int, str] = {}
    if version == "v3.0" and (root / "meta/tasks.parquet").is_file():
        tasks = _read_parquet(root, "meta/tasks.parquet")
        text_cols = [c for c in ("task", "__index_level_0__") if c in tasks.column_names]
        if "task_index" in tasks.column_names and text_cols:
            for idx, text in zip(
                tasks.column("task_index").to_pylist(), tasks.column(text_cols[0]).to_pylist(), strict=True
            ):
                names[int(idx)] = str(text)
    else:
        for row in _read_jsonl(root, "meta/tasks.jsonl"):
            if "task_index" in row and "task" in row:
                names[int(row["task_index"])] = str(row["task"])
    return [names[i] for i in wanted if i in names]


def _open_v2(root: Path, info: dict[str, Any], episode: int) -> LeRobotEpisode:
    chunk = episode // int(info.get("chunks_size", 1000) or 1000)
    fields = {"episode_chunk": chunk, "episode_index": episode, "chunk_index": chunk, "file_index": episode}
    rel = str(info.get("data_path") or V2_DATA_PATH).format(**fields)
    data = _episode_rows(_read_parquet(root, rel), episode, rel)
    meta = next(
        (r for r in _read_jsonl(root, "meta/episodes.jsonl") if r.get("episode_index") == episode), None
    )
    tasks = [str(t) for t in (meta or {}).get("tasks", [])] or _tasks_from_index(root, "v2.1", data)
    videos = {}
    for key in _video_keys(info):
        vrel = str(info.get("video_path") or V2_VIDEO_PATH).format(video_key=key, **fields)
        videos[key] = EpisodeVideo(key, root / vrel, vrel)
    return LeRobotEpisode(
        root, str(info["codebase_version"]), episode, float(info["fps"]), info, data, rel, tasks, videos
    )


def _v3_episode_meta(root: Path, episode: int) -> dict[str, Any]:
    files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise _fail(
            "meta/episodes/", "no episode metadata (chunk-*/file-*.parquet)", "the dataset is incomplete"
        )
    for path in files:
        rel = str(path.relative_to(root))
        table = _read_parquet(root, rel)
        if "episode_index" not in table.column_names:
            raise _fail(rel, "no episode_index column", "the file is not LeRobot episode metadata")
        rows = table.filter(pc.equal(table.column("episode_index"), episode))
        if rows.num_rows:
            return {k: v[0] for k, v in rows.to_pydict().items()}
    raise _fail("meta/episodes/", f"no episode {episode}", "pick an existing episode index")


def _open_v3(root: Path, info: dict[str, Any], episode: int) -> LeRobotEpisode:
    meta = _v3_episode_meta(root, episode)
    fields = {
        "chunk_index": int(meta.get("data/chunk_index", 0) or 0),
        "file_index": int(meta.get("data/file_index", 0) or 0),
        "episode_index": episode,
    }
    rel = str(info.get("data_path") or V3_DATA_PATH).format(**fields)
    data = _episode_rows(_read_parquet(root, rel), episode, rel)
    lo, hi = meta.get("dataset_from_index"), meta.get("dataset_to_index")
    if lo is not None and hi is not None and int(hi) - int(lo) != data.num_rows:
        raise _fail(
            rel,
            f"episode {episode} has {data.num_rows} rows, its metadata says {int(hi) - int(lo)}",
            "the dataset is inconsistent; re-download it",
        )
    tasks = [str(t) for t in (meta.get("tasks") or [])] or _tasks_from_index(root, "v3.0", data)
    videos = {}
    for key in _video_keys(info):
        prefix = f"videos/{key}/"
        vfields = {
            "video_key": key,
            "chunk_index": int(meta.get(prefix + "chunk_index", 0) or 0),
            "file_index": int(meta.get(prefix + "file_index", 0) or 0),
            "episode_index": episode,
        }
        vrel = str(info.get("video_path") or V3_VIDEO_PATH).format(**vfields)
        to_s = meta.get(prefix + "to_timestamp")
        videos[key] = EpisodeVideo(
            key,
            root / vrel,
            vrel,
            float(meta.get(prefix + "from_timestamp", 0.0) or 0.0),
            None if to_s is None else float(to_s),
        )
    return LeRobotEpisode(root, "v3.0", episode, float(info["fps"]), info, data, rel, tasks, videos)


def open_episode(root: Path, episode: int) -> LeRobotEpisode:
    """Episode ``episode`` of the LeRobot dataset at ``root``; :class:`LeRobotFormatError` if unreadable."""
    root = Path(root)
    info = _read_json(root, "meta/info.json")
    if not isinstance(info, dict):
        raise _fail("meta/info.json", "must be a JSON object", "repair the file")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise _fail(
            "meta/info.json:codebase_version",
            f"unsupported version {version!r}",
            f"convert the dataset to one of {', '.join(SUPPORTED_VERSIONS)}",
        )
    fps = info.get("fps")
    if not isinstance(fps, int | float) or not 0 < fps <= 1000:
        raise _fail("meta/info.json:fps", f"invalid fps {fps!r}", "fps must be a positive number")
    try:
        ep = _open_v3(root, info, episode) if version == "v3.0" else _open_v2(root, info, episode)
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise _fail(
            "meta/", f"inconsistent metadata ({type(exc).__name__}: {exc})", "repair the dataset"
        ) from exc
    if ep.length == 0:
        raise _fail(ep.data_relative, f"no rows of episode {episode}", "pick an existing episode index")
    return ep
