"""Demo bundle format, version 1: the manifest and the layout of files around it.

A bundle is a directory (uploaded as .tar, .tar.gz or .zip of that directory)::

    manifest.json                      Manifest (this module), written last
    states.parquet                     one row per frame, see STATE_COLUMNS
    cameras/<cam>/rgb.mp4              RGB video (H.264/AV1, any PyAV-readable codec) ...
    cameras/<cam>/rgb/<frame:06d>.png  ... or RGB frames (8-bit PNG); Manifest says which
    cameras/<cam>/depth/<frame:06d>.png  16-bit PNG, millimetres, 0 = no reading
    cameras/<cam>/masks/<object>/<frame:06d>.png  8-bit PNG, nonzero = object
    cameras/<cam>/masks/<object>.rle.json         ... or run-length masks (MaskRLE)

Frames are indexed 0..n_frames-1 on one common clock (the camera rate);
``states.parquet`` carries the timestamp of each frame. Segment frame ranges
are half-open ``[start, end)``.

Frames: base odometry ``(x, y, yaw)`` is the pose of the robot's base frame
in the odometry/world frame (z up). Camera mounts give ``T_frame_cam`` with
the camera in the OpenCV optical convention (x right, y down, z forward).
"""

from __future__ import annotations

import re
from typing import Annotated, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

FORMAT_NAME: Final = "wanda-demo-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
STATES = "states.parquet"
DEPTH_UNIT_M = 0.001  # depth PNGs hold millimetres

# states.parquet columns besides one float64 column per joint (named as in Manifest.joint_names)
# and one float64 column "gripper.<arm>" per arm in Manifest.arms (0 open .. 1 closed).
STATE_COLUMNS = ("frame_index", "timestamp", "base_x", "base_y", "base_yaw")


_NAME = re.compile(r"[A-Za-z0-9_\-]{1,64}")


def rgb_frame_path(camera: str, frame: int) -> str:
    return f"cameras/{camera}/rgb/{frame:06d}.png"


def rgb_video_path(camera: str) -> str:
    return f"cameras/{camera}/rgb.mp4"


def depth_frame_path(camera: str, frame: int) -> str:
    return f"cameras/{camera}/depth/{frame:06d}.png"


def mask_frame_path(camera: str, obj: str, frame: int) -> str:
    return f"cameras/{camera}/masks/{obj}/{frame:06d}.png"


def mask_rle_path(camera: str, obj: str) -> str:
    return f"cameras/{camera}/masks/{obj}.rle.json"


def gripper_column(arm: str) -> str:
    return f"gripper.{arm}"


def rgb_frames_dir(camera: str) -> str:
    return f"cameras/{camera}/rgb"


def depth_dir(camera: str) -> str:
    return f"cameras/{camera}/depth"


def masks_dir(camera: str) -> str:
    return f"cameras/{camera}/masks"


def mask_frames_dir(camera: str, obj: str) -> str:
    return f"cameras/{camera}/masks/{obj}"


def frame_file_name(frame: int) -> str:
    """File name of frame ``frame`` inside an rgb/, depth/ or masks/<object>/ folder."""
    return f"{frame:06d}.png"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Intrinsics(_Model):
    """Pinhole intrinsics in pixels (OpenCV convention); distortion is OpenCV's (k1, k2, p1, p2, k3)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


class Mount(_Model):
    """Camera mount: URDF frame plus fixed offset ``T_frame_cam`` (xyz metres, rpy radians)."""

    frame: str
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


class CameraInfo(_Model):
    """One camera. ``depth: false`` means the camera has no depth images at all (e.g. imported
    LeRobot data): no ``depth/`` folder is expected and readers return no depth for it."""

    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    intrinsics: Intrinsics
    mount: Mount
    rgb: Literal["video", "frames"] = "video"
    depth: bool = True
    mask_format: Literal["png", "rle"] = "png"


class MaskRLE(_Model):
    """Run-length masks of one object in one camera, ``cameras/<cam>/masks/<object>.rle.json``.

    ``size`` is ``[height, width]``; ``frames`` maps a frame index (a JSON string key) to the
    row-major run lengths of that frame's mask, starting with a run of background (possibly 0):
    ``[bg, fg, bg, fg, ...]`` summing to ``height * width`` (see :meth:`bad_frames`). A frame
    absent from ``frames`` has no mask.
    """

    size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    frames: dict[Annotated[int, Field(ge=0)], list[Annotated[int, Field(ge=0)]]] = Field(default_factory=dict)

    def bad_frames(self) -> list[tuple[int, str]]:
        """``(frame, why)`` for every frame whose runs do not cover exactly ``height * width`` pixels."""
        h, w = self.size
        return [
            (frame, f"run lengths sum to {sum(counts)}, expected {h * w} (= height * width)")
            for frame, counts in self.frames.items()
            if sum(counts) != h * w
        ]


class ObjectInfo(_Model):
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", max_length=64)
    symmetric: bool = False
    description: str = ""


class Segment(_Model):
    """An annotated part of the demo: ``navigation`` (base moves) or ``contact`` (arms act on ``object``)."""

    kind: Literal["navigation", "contact"]
    start: int = Field(ge=0, description="first frame (inclusive)")
    end: int = Field(gt=0, description="end frame (exclusive)")
    arms: list[str] = Field(default_factory=list, description="acting arm(s) in contact segments")
    object: str | None = Field(default=None, description="target object name")
    label: str = ""

    @model_validator(mode="after")
    def _range(self) -> Segment:
        if self.end <= self.start:
            raise ValueError(f"segment end ({self.end}) must be greater than start ({self.start})")
        if self.kind == "contact" and (not self.arms or self.object is None):
            raise ValueError("a contact segment needs its acting arm(s) and its target object")
        return self


class Manifest(_Model):
    format: Literal["wanda-demo-bundle"] = FORMAT_NAME
    format_version: int = FORMAT_VERSION
    robot_id: str
    task_instruction: str = Field(min_length=1, max_length=2000)
    fps: float = Field(gt=0, le=1000)
    n_frames: int = Field(gt=0, le=10_000_000)
    joint_names: list[str] = Field(min_length=1)
    arms: list[str] = Field(min_length=1, description="arm names as in the robot registry")
    cameras: dict[str, CameraInfo] = Field(min_length=1)
    head_camera: str
    objects: list[ObjectInfo] = Field(default_factory=list)
    segments: list[Segment] = Field(default_factory=list)
    source: dict[str, str] = Field(
        default_factory=dict, description="free-form provenance (recorder, seed...)"
    )

    @field_validator("cameras")
    @classmethod
    def _camera_names(cls, cameras: dict[str, CameraInfo]) -> dict[str, CameraInfo]:
        # camera names become folder names under cameras/: nothing that could leave the bundle
        for name in cameras:
            if not _NAME.fullmatch(name):
                raise ValueError(f"camera name {name!r} must match {_NAME.pattern} (it names a folder)")
        return cameras

    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]
