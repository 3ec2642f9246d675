"""Convert one episode of a LeRobot dataset into a demo bundle.

LeRobot has no robot model, segments, objects or masks, so an annotations JSON
(:class:`LeRobotAnnotations`) supplies them, plus the mapping from the
dataset's state vector (by the feature's ``names``) to the robot's joints,
base pose and grippers. Depth is optional (a folder of 16-bit PNGs per
camera); cameras without it are written with ``depth: false``.

Frames: bundle frame ``i`` is row ``i`` of the episode (``frame_index`` order)
and frame ``i`` of each camera's episode video; segment ranges and RLE mask
frame keys in the annotations use these episode-local indices.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.demo import schema
from services.demo.lerobot_dataset import LeRobotEpisode, LeRobotFormatError, open_episode
from services.demo.masks import rle_decode
from services.demo.media import MediaError, probe_video, read_png
from services.demo.problems import Problem, ProblemCollector, problems_from_validation_error
from services.demo.schema import CameraInfo, Intrinsics, Manifest, MaskRLE, Mount, ObjectInfo, Segment
from services.demo.states import StatesTable
from services.demo.validate import validate_bundle
from services.demo.writer import BundleWriteError, BundleWriter
from services.robots.model import Robot, load_robot
from services.robots.registry import UnknownRobotError, get_robot_spec, known_robots

DEFAULT_STATE_FEATURE = "observation.state"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StateSource(_Model):
    """One value read from a LeRobot vector feature: ``value = scale * raw + offset``.

    ``name`` is an entry of the feature's ``names`` in ``meta/info.json``. Use ``scale``
    to convert units (e.g. ``0.017453292519943295`` for degrees to radians).
    """

    name: str
    feature: str = DEFAULT_STATE_FEATURE
    scale: float = 1.0
    offset: float = 0.0


class GripperSource(_Model):
    """A gripper reading mapped linearly to closure: ``open`` raw -> 0, ``closed`` raw -> 1 (clipped)."""

    name: str
    feature: str = DEFAULT_STATE_FEATURE
    open: float = 0.0
    closed: float = 1.0


class BaseSource(_Model):
    """Where the planar base comes from.

    ``pose``: ``x``, ``y`` (m) and ``yaw`` (rad) of the base in the odometry frame.
    ``velocity``: ``x``, ``y`` (m/s, base frame) and ``yaw`` (rad/s) integrated from
    ``(0, 0, 0)`` over the episode timestamps.
    """

    kind: Literal["pose", "velocity"] = "pose"
    x: StateSource | str
    y: StateSource | str
    yaw: StateSource | str


class StateMapping(_Model):
    """How the robot state of each frame is read from the LeRobot data.

    A bare string is shorthand for ``{"name": <string>}`` in ``observation.state``.
    Actuated joints not in ``joints`` are held at ``fixed_joints[name]`` or, failing
    that, at the robot's neutral value. Without ``base`` the base stays at the origin.
    """

    joints: dict[str, StateSource | str] = Field(default_factory=dict)
    fixed_joints: dict[str, float] = Field(default_factory=dict)
    base: BaseSource | None = None
    grippers: dict[str, GripperSource | str] = Field(min_length=1, description="arm name -> gripper source")


class CameraAnnotation(_Model):
    """A LeRobot video feature as a bundle camera.

    ``depth_dir`` (relative to the annotations file) holds this camera's depth of the
    episode as ``<frame:06d>.png`` 16-bit millimetre PNGs; without it the camera has no depth.
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    intrinsics: Intrinsics
    mount: Mount
    depth_dir: str | None = None


class LeRobotAnnotations(_Model):
    """The annotations file of :func:`import_lerobot` (see docs/demo-bundle.md for an example).

    ``cameras`` is keyed by LeRobot video key (e.g. ``observation.images.head``);
    ``masks`` maps a bundle camera name to object name to RLE masks, given inline or as a
    path (relative to the annotations file) to a ``.rle.json`` document.
    """

    robot_id: str
    task_instruction: str | None = Field(default=None, description="defaults to the episode's task")
    state: StateMapping
    cameras: dict[str, CameraAnnotation] = Field(min_length=1)
    head_camera: str
    objects: list[ObjectInfo] = Field(default_factory=list)
    segments: list[Segment] = Field(default_factory=list)
    masks: dict[str, dict[str, MaskRLE | str]] = Field(default_factory=dict)


def _source(value: StateSource | str) -> StateSource:
    return StateSource(name=value) if isinstance(value, str) else value


class _Importer:
    def __init__(self, ann: LeRobotAnnotations, ann_path: Path, episode: LeRobotEpisode, robot: Robot):
        self.ann = ann
        self.ann_dir = ann_path.parent
        self.where = ann_path.name
        self.ep = episode
        self.robot = robot
        self.out = ProblemCollector()
        self._features: dict[str, tuple[list[str], NDArray[np.float64]]] = {}

    def problem(self, field: str, problem: str, hint: str) -> None:
        self.out.add(f"{self.where}:{field}", problem, hint)

    # ---- states --------------------------------------------------------------------
    def _read(self, src: StateSource | GripperSource, field: str) -> NDArray[np.float64] | None:
        if src.feature not in self._features:
            try:
                self._features[src.feature] = (
                    self.ep.feature_names(src.feature),
                    self.ep.feature_values(src.feature),
                )
            except LeRobotFormatError as exc:
                self.out.extend(exc.problems)
                self._features[src.feature] = ([], np.zeros((self.ep.length, 0)))
        names, values = self._features[src.feature]
        if not names:
            return None
        if values.shape[1] != len(names):
            self.problem(
                field,
                f"feature {src.feature!r} has {values.shape[1]} values but {len(names)} names",
                "the dataset's info.json does not match its data",
            )
            return None
        if src.name not in names:
            self.problem(
                field, f"{src.name!r} is not among the names of {src.feature!r}", f"use one of {names}"
            )
            return None
        return values[:, names.index(src.name)]

    def _value(self, src: StateSource | str, field: str) -> NDArray[np.float64] | None:
        s = _source(src)
        raw = self._read(s, field)
        return None if raw is None else s.scale * raw + s.offset

    def states(self) -> StatesTable | None:
        mapping = self.ann.state
        n = self.ep.length
        joints = np.tile(self.robot.neutral_joints(), (n, 1))
        actuated = list(self.robot.joint_names)
        for name, value in mapping.fixed_joints.items():
            if name not in actuated:
                self.problem(
                    f"state.fixed_joints.{name}",
                    f"not an actuated joint of {self.robot.id}",
                    f"use one of {actuated}",
                )
            else:
                joints[:, actuated.index(name)] = value
        for name, src in mapping.joints.items():
            if name not in actuated:
                self.problem(
                    f"state.joints.{name}",
                    f"not an actuated joint of {self.robot.id}",
                    f"use one of {actuated}",
                )
                continue
            values = self._value(src, f"state.joints.{name}")
            if values is not None:
                joints[:, actuated.index(name)] = values
        timestamps = self.ep.timestamps()
        base = np.zeros((n, 3))
        if mapping.base is not None:
            parts = [self._value(getattr(mapping.base, k), f"state.base.{k}") for k in ("x", "y", "yaw")]
            if all(p is not None for p in parts):
                stacked = np.stack([p for p in parts if p is not None], axis=1)
                base = (
                    stacked if mapping.base.kind == "pose" else integrate_base_velocity(stacked, timestamps)
                )
        grippers = {}
        for arm, gsrc in mapping.grippers.items():
            g = GripperSource(name=gsrc) if isinstance(gsrc, str) else gsrc
            if arm not in self.robot.spec.arms:
                self.problem(
                    f"state.grippers.{arm}",
                    f"unknown arm of {self.robot.id}",
                    f"use {list(self.robot.spec.arms)}",
                )
                continue
            if g.closed == g.open:
                self.problem(
                    f"state.grippers.{arm}", "open and closed are equal", "give the raw open/closed values"
                )
                continue
            raw = self._read(g, f"state.grippers.{arm}")
            if raw is not None:
                grippers[arm] = np.clip((raw - g.open) / (g.closed - g.open), 0.0, 1.0)
        if self.out.problems:
            return None
        return StatesTable(actuated, timestamps, base, joints, grippers)

    # ---- cameras ---------------------------------------------------------------------
    def cameras(self) -> dict[str, CameraInfo]:
        cams: dict[str, CameraInfo] = {}
        masks_of = self.ann.masks
        for key, cam in self.ann.cameras.items():
            field = f"cameras.{key}"
            video = self.ep.videos.get(key)
            if video is None:
                self.problem(
                    field,
                    f"{key!r} is not a video feature of the dataset",
                    f"use one of {sorted(self.ep.videos)}",
                )
                continue
            try:
                probe = probe_video(video.path)
            except MediaError as exc:
                self.out.add(video.relative, str(exc).split(": ", 1)[-1], "re-download the dataset's videos")
                continue
            depth = cam.depth_dir is not None
            if depth and not (self.ann_dir / str(cam.depth_dir)).is_dir():
                self.problem(
                    f"{field}.depth_dir",
                    f"folder {cam.depth_dir!r} not found",
                    "give a folder of <frame:06d>.png depth images relative to the annotations file",
                )
                continue
            even = probe.width % 2 == 0 and probe.height % 2 == 0
            cams[cam.name] = CameraInfo(
                width=probe.width,
                height=probe.height,
                intrinsics=cam.intrinsics,
                mount=cam.mount,
                rgb="video" if even else "frames",  # H.264 yuv420p needs even sizes
                depth=depth,
                mask_format="rle" if cam.name in masks_of else "png",
            )
        return cams

    def masks(self, cams: dict[str, CameraInfo]) -> dict[tuple[str, str], MaskRLE]:
        docs = {}
        for cam_name, per_object in self.ann.masks.items():
            if cam_name not in cams:
                self.problem(
                    f"masks.{cam_name}", "not one of the imported cameras", f"use one of {sorted(cams)}"
                )
                continue
            for obj, value in per_object.items():
                field = f"masks.{cam_name}.{obj}"
                doc: MaskRLE | None = value if isinstance(value, MaskRLE) else None
                if isinstance(value, str):
                    try:
                        doc = MaskRLE.model_validate_json((self.ann_dir / value).read_bytes())
                    except (OSError, ValidationError, ValueError) as exc:
                        self.problem(
                            field, f"cannot read RLE masks {value!r} ({exc})", "give a valid .rle.json path"
                        )
                        continue
                assert doc is not None
                cam = cams[cam_name]
                if tuple(doc.size) != (cam.height, cam.width):
                    self.problem(
                        f"{field}.size",
                        f"{list(doc.size)} differs from the video's [{cam.height}, {cam.width}]",
                        "size is [height, width]",
                    )
                    continue
                for frame, why in doc.bad_frames():
                    self.problem(f"{field}.frames.{frame}", why, "re-encode the mask")
                docs[(cam_name, obj)] = doc
        return docs

    # ---- writing ---------------------------------------------------------------------
    def write(
        self, out_dir: Path, manifest: Manifest, states: StatesTable, masks: dict[tuple[str, str], MaskRLE]
    ) -> None:
        n = manifest.n_frames
        with BundleWriter(out_dir, manifest) as writer:
            for key, ann_cam in self.ann.cameras.items():
                name = ann_cam.name
                count = 0
                for i, rgb in enumerate(self.ep.video_frames(key)):
                    writer.write_rgb(name, i, rgb)
                    count += 1
                if count != n:
                    raise _ImportFailed(
                        Problem(
                            self.ep.videos[key].relative,
                            f"episode {self.ep.index} has {count} video frames but {n} data rows",
                            "the dataset's videos and data disagree",
                        )
                    )
                if ann_cam.depth_dir is not None:
                    self._write_depth(writer, name, manifest.cameras[name], ann_cam.depth_dir, n)
            for (cam_name, obj), doc in masks.items():
                h, w = doc.size
                for frame, counts in sorted(doc.frames.items()):
                    if frame < n:
                        writer.write_mask(cam_name, obj, frame, rle_decode(counts, h, w))
            writer.write_states(states)

    def _write_depth(self, writer: BundleWriter, name: str, cam: CameraInfo, depth_dir: str, n: int) -> None:
        for i in range(n):
            where = f"{depth_dir.rstrip('/')}/{schema.frame_file_name(i)}"
            try:
                depth = read_png(self.ann_dir / where)
            except MediaError as exc:
                raise _ImportFailed(
                    Problem(
                        where,
                        f"depth frame {i}: {str(exc).split(': ', 1)[-1]}",
                        "give one 16-bit PNG per frame",
                    )
                ) from exc
            if depth.dtype != np.uint16 or depth.shape != (cam.height, cam.width):
                raise _ImportFailed(
                    Problem(
                        where,
                        f"depth frame {i} is {depth.dtype} {depth.shape}, expected "
                        f"uint16 ({cam.height}, {cam.width})",
                        "write 16-bit millimetre PNGs",
                    )
                )
            writer.write_depth(name, i, depth)


class _ImportFailed(Exception):
    def __init__(self, problem: Problem):
        super().__init__(str(problem))
        self.problem = problem


def integrate_base_velocity(
    velocity: NDArray[np.float64], timestamps: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Base poses ``(x, y, yaw)`` in the odometry frame from base-frame velocities ``(vx, vy, wz)``.

    Starts at the origin; each step applies the previous frame's velocity for ``dt``.
    """
    n = velocity.shape[0]
    pose = np.zeros((n, 3))
    for k in range(1, n):
        dt = timestamps[k] - timestamps[k - 1]
        vx, vy, wz = velocity[k - 1]
        x, y, yaw = pose[k - 1]
        pose[k] = (
            x + (vx * np.cos(yaw) - vy * np.sin(yaw)) * dt,
            y + (vx * np.sin(yaw) + vy * np.cos(yaw)) * dt,
            yaw + wz * dt,
        )
    return pose


def load_annotations(path: Path) -> tuple[LeRobotAnnotations | None, list[Problem]]:
    """Parse the annotations JSON; problems are located as ``<file name>:<field path>``."""
    try:
        raw = json.loads(Path(path).read_bytes())
    except FileNotFoundError:
        return None, [Problem(Path(path).name, "missing", "pass the annotations JSON file")]
    except (OSError, ValueError) as exc:
        return None, [Problem(Path(path).name, f"not valid JSON ({exc})", "fix the JSON syntax")]
    try:
        return LeRobotAnnotations.model_validate(raw), []
    except ValidationError as exc:
        return None, problems_from_validation_error(exc, Path(path).name)


def import_lerobot(
    dataset_root: Path, annotations: Path, out_dir: Path, episode_index: int = 0
) -> list[Problem]:
    """Write episode ``episode_index`` of the LeRobot dataset at ``dataset_root`` as a bundle at ``out_dir``.

    Returns the problems found: in the annotations or dataset (then nothing is written), or
    :func:`validate_bundle`'s problems of the written bundle (which is kept for inspection).
    An empty list means a valid bundle was written.
    """
    ann_path = Path(annotations)
    ann, problems = load_annotations(ann_path)
    if ann is None:
        return problems
    try:
        get_robot_spec(ann.robot_id)
    except UnknownRobotError:
        return [
            Problem(
                f"{ann_path.name}:robot_id",
                f"unknown robot {ann.robot_id!r}",
                f"use a registered robot ({', '.join(known_robots())})",
            )
        ]
    try:
        episode = open_episode(Path(dataset_root), episode_index)
    except LeRobotFormatError as exc:
        return exc.problems
    imp = _Importer(ann, ann_path, episode, load_robot(ann.robot_id))
    states = imp.states()
    cams = imp.cameras()
    masks = imp.masks(cams)
    if ann.head_camera not in cams and not imp.out.problems:
        imp.problem(
            "head_camera",
            f"{ann.head_camera!r} is not one of the cameras {sorted(cams)}",
            "name the bundle camera (cameras.<key>.name) that sees the manipulated objects",
        )
    if imp.out.problems or states is None:
        return imp.out.problems
    task = ann.task_instruction or (episode.tasks[0] if episode.tasks else "")
    try:
        manifest = Manifest(
            robot_id=ann.robot_id,
            task_instruction=task,
            fps=episode.fps,
            n_frames=episode.length,
            joint_names=states.joint_names,
            arms=states.arms,
            cameras=cams,
            head_camera=ann.head_camera,
            objects=ann.objects,
            segments=ann.segments,
            source={
                "importer": "wanda lerobot_import",
                "lerobot_codebase_version": episode.version,
                "lerobot_dataset": Path(dataset_root).name,
                "lerobot_episode_index": str(episode_index),
            }
            | (
                {"lerobot_robot_type": str(episode.info["robot_type"])}
                if episode.info.get("robot_type")
                else {}
            ),
        )
    except ValidationError as exc:
        return problems_from_validation_error(exc, ann_path.name)
    try:
        imp.write(Path(out_dir), manifest, states, masks)
    except _ImportFailed as exc:
        return [exc.problem]
    except (BundleWriteError, FileExistsError) as exc:
        return [Problem(str(out_dir), str(exc), "choose an empty output folder and check the annotations")]
    return validate_bundle(Path(out_dir))
