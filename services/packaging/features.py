"""The features of a WANDA dataset, declared once; the parquet schema, ``info.json``'s ``features``, the
stats and the video keys all derive from the declaration (as LeRobot's ``features`` dict does).

Keys (LeRobot's naming):

* ``observation.images.<camera>``: RGB camera video, ``shape [H, W, 3]``, H.264 or AV1 yuv420p.
* ``observation.depth.<camera>`` (optional): depth video, ``shape [H, W, 1]``, uint16 millimetres (0 = no
  reading) in lossless FFV1 ``gray16le``, stored like the RGB videos (same MP4 path templates, FFV1 in an
  MP4 container) and marked ``"video.is_depth_map": true``. Read exact values with
  :func:`services.rendering.video.read_depth_video`; a generic RGB decoder (LeRobot's torchcodec path)
  returns an 8-bit RGB rendition instead, so a policy that needs metric depth must not use LeRobot's frames.
* ``observation.state`` / ``action``: float32 vectors with per-dimension ``names``
  (see :mod:`services.packaging.episodes` for what each dimension is and its frame).
* ``observation.environment_state`` (optional): the task objects' poses in the robot's base frame, a float32
  vector with per-dimension ``names`` (LeRobot's key for privileged environment state, as in its
  ``pusht_keypoints``): what a state-based policy observes instead of images.
* ``timestamp`` (float32 s from the episode start), ``frame_index``, ``episode_index``, ``index``
  (frame index in the whole dataset), ``task_index``: int64, as LeRobot's ``DEFAULT_FEATURES``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import pyarrow as pa

IMAGE_PREFIX = "observation.images."
DEPTH_PREFIX = "observation.depth."
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
INDEX_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

FeatureDtype = Literal["float32", "int64", "video"]
CameraCodec = Literal["h264", "av1"]


class PackagingError(ValueError):
    """A dataset cannot be written as asked; the message says what to change."""


@dataclass(frozen=True)
class VideoFormat:
    """How a video feature is encoded: the ``info.json`` codec name, pixel format and the decoder names
    PyAV may report for such a stream."""

    codec: str
    pix_fmt: str
    channels: int
    decoders: tuple[str, ...]


VIDEO_FORMATS: dict[str, VideoFormat] = {
    "h264": VideoFormat("h264", "yuv420p", 3, ("h264",)),
    "av1": VideoFormat("av1", "yuv420p", 3, ("av1", "libdav1d", "libaom-av1")),
    "ffv1": VideoFormat("ffv1", "gray16le", 1, ("ffv1",)),
}
DEPTH_FORMAT = VIDEO_FORMATS["ffv1"]
DEPTH_UNIT = "mm"


@dataclass(frozen=True)
class VideoInfo:
    """The ``info`` block LeRobot keeps per video feature (the keys of ``lerobot...get_video_info``)."""

    format: VideoFormat
    fps: int
    width: int
    height: int
    is_depth_map: bool = False

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "video.height": self.height,
            "video.width": self.width,
            "video.codec": self.format.codec,
            "video.pix_fmt": self.format.pix_fmt,
            "video.is_depth_map": self.is_depth_map,
            "video.fps": self.fps,
            "video.channels": self.format.channels,
            "has_audio": False,
        }
        if self.is_depth_map:
            out["video.depth_unit"] = DEPTH_UNIT
        return out


@dataclass(frozen=True)
class Feature:
    """One feature: ``key``, ``dtype``, ``shape`` (per frame) and per-dimension ``names``."""

    key: str
    dtype: FeatureDtype
    shape: tuple[int, ...]
    names: tuple[str, ...] | None
    video: VideoInfo | None = None

    @property
    def is_video(self) -> bool:
        return self.dtype == "video"

    def arrow_type(self) -> pa.DataType:
        """The parquet column type: scalars (shape ``(1,)``) plain, vectors fixed-size lists (what
        Hugging Face ``datasets`` writes for ``Sequence(length=D)``)."""
        if self.is_video:
            raise PackagingError(f"{self.key}: video features have no parquet column")
        value = pa.float32() if self.dtype == "float32" else pa.int64()
        if self.shape == (1,):
            return value
        if len(self.shape) == 1:
            return pa.list_(value, self.shape[0])
        raise PackagingError(f"{self.key}: only scalar and vector features are supported, got {self.shape}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "names": None if self.names is None else list(self.names),
        }
        if self.video is not None:
            out["info"] = self.video.to_json()
        return out


@dataclass(frozen=True)
class DatasetFeatures:
    """The ordered feature declaration of one dataset at ``fps`` frames per second."""

    fps: int
    features: tuple[Feature, ...]

    def __post_init__(self) -> None:
        keys = [f.key for f in self.features]
        if len(set(keys)) != len(keys):
            raise PackagingError(f"feature keys must be unique, got {keys}")
        for key in keys:
            if "/" in key:  # LeRobot flattens stats and episode columns with '/'
                raise PackagingError(f"feature key {key!r} must not contain '/'")

    def __getitem__(self, key: str) -> Feature:
        for f in self.features:
            if f.key == key:
                return f
        raise KeyError(key)

    def __iter__(self) -> Iterator[Feature]:
        return iter(self.features)

    def __contains__(self, key: object) -> bool:
        return any(f.key == key for f in self.features)

    @property
    def keys(self) -> list[str]:
        return [f.key for f in self.features]

    @property
    def video_keys(self) -> list[str]:
        """Every video feature (cameras, then depth streams)."""
        return [f.key for f in self.features if f.is_video]

    @property
    def camera_keys(self) -> list[str]:
        return [f.key for f in self.features if f.is_video and not (f.video and f.video.is_depth_map)]

    @property
    def depth_keys(self) -> list[str]:
        return [f.key for f in self.features if f.is_video and f.video is not None and f.video.is_depth_map]

    @property
    def data_features(self) -> list[Feature]:
        """The features stored as parquet columns, in declaration order."""
        return [f for f in self.features if not f.is_video]

    @property
    def state_names(self) -> list[str]:
        return list(self[STATE_KEY].names or ())

    @property
    def action_names(self) -> list[str]:
        return list(self[ACTION_KEY].names or ())

    @property
    def environment_names(self) -> list[str] | None:
        """The environment state's names; None when the dataset declares none."""
        return list(self[ENV_STATE_KEY].names or ()) if ENV_STATE_KEY in self else None

    def arrow_schema(self) -> pa.Schema:
        return pa.schema([pa.field(f.key, f.arrow_type(), nullable=False) for f in self.data_features])

    def to_json(self) -> dict[str, dict[str, Any]]:
        """``info.json``'s ``features``."""
        return {f.key: f.to_json() for f in self.features}


def camera_key(camera: str) -> str:
    """The feature key of camera ``camera``'s RGB video (``observation.images.<camera>``)."""
    return IMAGE_PREFIX + camera


def depth_key(camera: str) -> str:
    """The feature key of camera ``camera``'s depth video (``observation.depth.<camera>``)."""
    return DEPTH_PREFIX + camera


def integer_fps(fps: float) -> int:
    """``fps`` as the integer LeRobot's ``info.json`` needs; :class:`PackagingError` if it is not one."""
    if not fps > 0 or abs(fps - round(fps)) > 1e-9:
        raise PackagingError(
            f"LeRobot datasets need a positive integer fps, got {fps}; resample the trajectories to an "
            "integer rate (render.fps)"
        )
    return int(round(fps))


def _video_feature(key: str, fmt: VideoFormat, fps: int, size: tuple[int, int], depth: bool) -> Feature:
    width, height = size
    if width <= 0 or height <= 0:
        raise PackagingError(f"{key}: video size must be positive, got {width}x{height}")
    return Feature(
        key,
        "video",
        (height, width, fmt.channels),
        ("height", "width", "channels"),
        VideoInfo(fmt, fps, width, height, is_depth_map=depth),
    )


def _names(what: str, names: Sequence[str]) -> tuple[str, ...]:
    out = tuple(str(n) for n in names)
    if not out:
        raise PackagingError(f"{what} needs at least one named dimension")
    if len(set(out)) != len(out):
        raise PackagingError(f"{what} names must be unique, got {list(out)}")
    return out


def dataset_features(
    fps: float,
    state_names: Sequence[str],
    action_names: Sequence[str],
    cameras: Mapping[str, tuple[int, int]],
    codec: CameraCodec = "h264",
    depth_cameras: Mapping[str, tuple[int, int]] | None = None,
    environment_names: Sequence[str] | None = None,
) -> DatasetFeatures:
    """The declaration of a dataset: one RGB video per camera, optional depth videos, state and action
    vectors, the optional environment state, then LeRobot's bookkeeping features.

    ``cameras`` / ``depth_cameras`` map camera name -> ``(width, height)`` in pixels (the render sizes);
    ``codec`` is the RGB videos' codec (``RenderSpec.codec``). A dataset without cameras (state only, for
    state-based policies) needs ``environment_names``: a policy then observes the objects through it.
    """
    rate = integer_fps(fps)
    if codec not in ("h264", "av1"):
        raise PackagingError(f"unknown camera codec {codec!r}; use 'h264' or 'av1'")
    if not cameras and not environment_names:
        raise PackagingError("a dataset needs at least one camera video, or an environment state")
    feats = [_video_feature(camera_key(c), VIDEO_FORMATS[codec], rate, s, False) for c, s in cameras.items()]
    feats += [
        _video_feature(depth_key(c), DEPTH_FORMAT, rate, s, True) for c, s in (depth_cameras or {}).items()
    ]
    state = _names(STATE_KEY, state_names)
    action = _names(ACTION_KEY, action_names)
    feats.append(Feature(STATE_KEY, "float32", (len(state),), state))
    feats.append(Feature(ACTION_KEY, "float32", (len(action),), action))
    if environment_names:
        env = _names(ENV_STATE_KEY, environment_names)
        feats.append(Feature(ENV_STATE_KEY, "float32", (len(env),), env))
    feats.append(Feature("timestamp", "float32", (1,), None))
    feats += [Feature(k, "int64", (1,), None) for k in INDEX_KEYS[1:]]
    return DatasetFeatures(rate, tuple(feats))
