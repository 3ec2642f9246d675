"""The planned trajectory file: one compact, versioned ``.npz`` per trajectory.

Frames: world frame of the trajectory's world (z up, metres); base poses planar ``(x, y, yaw)``; object
and camera poses ``T_world_obj`` / ``T_world_cam`` (cameras in the OpenCV optical convention). Arrays
are per frame at ``fps``. The file holds the arrays plus one ``meta`` entry (JSON text) with the format
name and version, names, segments and the feasibility record, so one ``np.load`` reads everything.

Actions follow the usual policy-learning convention: ``action_joints[i]`` is the joint target for the
next step (``joints[i + 1]``, the last repeated), ``action_base[i]`` the base-frame twist
``(vx, vy, wz)`` that moves ``base[i]`` to ``base[i + 1]`` in one step, ``action_gripper[arm][i]`` the
next closure.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from services.geometry.transforms import base_velocities

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FORMAT_NAME = "wanda-trajectory"
FORMAT_VERSION = 1

SegmentKind = Literal["navigation", "approach", "contact", "retreat"]
FailureCause = Literal[
    "no_placement", "no_base_pose", "ik", "nav_plan", "arm_plan", "replay_ik", "collision", "visibility"
]
FAILURE_CAUSES: tuple[str, ...] = (
    "no_placement",
    "no_base_pose",
    "ik",
    "nav_plan",
    "arm_plan",
    "replay_ik",
    "collision",
    "visibility",
)


class TrajectoryFormatError(ValueError):
    pass


@dataclass
class TrajectorySegment:
    """A labelled frame range ``[start, end)`` of the trajectory."""

    kind: SegmentKind
    start: int
    end: int
    label: str
    arms: list[str] = field(default_factory=list)
    object: str | None = None
    contact: int | None = None  # index into the source task's contacts (approach and contact segments)
    T_delta: list[list[float]] | None = None  # contact: the relocation Delta (4x4) of eq. contact_transform
    source_start: int = 0  # contact: the source contact's frame replayed at ``start`` (frames map 1:1)


@dataclass
class Trajectory:
    robot_id: str
    world: str  # the world's id, e.g. "source", "sim_layout/1"
    fps: float
    seed: int
    joint_names: list[str]
    base: FloatArray  # (N, 3)
    joints: FloatArray  # (N, J)
    grippers: dict[str, FloatArray]  # arm -> (N,)
    objects: dict[str, FloatArray]  # object -> (N, 4, 4)
    object_contact: dict[str, BoolArray]  # object -> (N,): touched, carried or falling (no scene check)
    cameras: dict[str, FloatArray]  # camera -> (N, 4, 4)
    segments: list[TrajectorySegment]
    feasibility: dict[str, Any] = field(default_factory=dict)
    placement: dict[str, list[list[float]]] = field(default_factory=dict)  # contact index -> T_world_obj

    @property
    def n_frames(self) -> int:
        return len(self.base)

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    def action_joints(self) -> FloatArray:
        return np.concatenate([self.joints[1:], self.joints[-1:]], axis=0)

    def action_gripper(self) -> dict[str, FloatArray]:
        return {a: np.concatenate([g[1:], g[-1:]]) for a, g in self.grippers.items()}

    def action_base(self) -> FloatArray:
        """Base-frame twist ``(vx, vy, wz)`` per step (m/s, rad/s) from ``base[i]`` to ``base[i + 1]``."""
        return base_velocities(self.base, self.fps)

    def segment_labels(self) -> NDArray[np.int64]:
        """(N,) index of the segment each frame belongs to."""
        out = np.full(self.n_frames, -1, dtype=np.int64)
        for k, s in enumerate(self.segments):
            out[s.start : s.end] = k
        return out

    def check_shapes(self) -> None:
        n, j = self.joints.shape
        problems = []
        if self.base.shape != (n, 3):
            problems.append(f"base {self.base.shape} != ({n}, 3)")
        if j != len(self.joint_names):
            problems.append(f"{j} joint columns for {len(self.joint_names)} joint names")
        for name, arr in [*self.objects.items(), *self.cameras.items()]:
            if arr.shape != (n, 4, 4):
                problems.append(f"{name} poses {arr.shape} != ({n}, 4, 4)")
        for name, g in [*self.grippers.items(), *self.object_contact.items()]:
            if g.shape != (n,):
                problems.append(f"{name} {g.shape} != ({n},)")
        covered = np.zeros(n, dtype=int)
        for s in self.segments:
            covered[s.start : s.end] += 1
        if not np.all(covered == 1):
            problems.append("segments do not cover every frame exactly once")
        if problems:
            raise TrajectoryFormatError("; ".join(problems))

    # ---- file -------------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        self.check_shapes()
        arrays: dict[str, np.ndarray] = {
            "base": self.base.astype(np.float64),
            "joints": self.joints.astype(np.float64),
            "action_joints": self.action_joints(),
            "action_base": self.action_base(),
            "segment_index": self.segment_labels(),
        }
        for a, g in self.grippers.items():
            arrays[f"gripper/{a}"] = g.astype(np.float64)
        for a, g in self.action_gripper().items():
            arrays[f"action_gripper/{a}"] = g
        for o, T in self.objects.items():
            arrays[f"object/{o}"] = T.astype(np.float64)
        for o, c in self.object_contact.items():
            arrays[f"object_contact/{o}"] = c.astype(bool)
        for cam, T in self.cameras.items():
            arrays[f"camera/{cam}"] = T.astype(np.float64)
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "frame": "world of the trajectory's world: z up, metres; cameras OpenCV optical",
            "robot_id": self.robot_id,
            "world": self.world,
            "fps": self.fps,
            "seed": self.seed,
            "n_frames": self.n_frames,
            "joint_names": self.joint_names,
            "arms": sorted(self.grippers),
            "objects": sorted(self.objects),
            "cameras": sorted(self.cameras),
            "segments": [asdict(s) for s in self.segments],
            "placement": self.placement,
            "feasibility": self.feasibility,
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta, default=_json_default).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.write_bytes(self.to_bytes())
        return path

    @classmethod
    def from_bytes(cls, data: bytes) -> Trajectory:
        with np.load(io.BytesIO(data)) as z:
            arrays = {k: z[k] for k in z.files}
        if "meta" not in arrays:
            raise TrajectoryFormatError("not a trajectory file: no 'meta' entry")
        meta = json.loads(arrays["meta"].tobytes().decode())
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            raise TrajectoryFormatError(
                f"trajectory format {meta.get('format')!r} v{meta.get('version')} is not {FORMAT_NAME} "
                f"v{FORMAT_VERSION}"
            )
        traj = cls(
            robot_id=meta["robot_id"],
            world=meta["world"],
            fps=float(meta["fps"]),
            seed=int(meta["seed"]),
            joint_names=list(meta["joint_names"]),
            base=arrays["base"],
            joints=arrays["joints"],
            grippers={a: arrays[f"gripper/{a}"] for a in meta["arms"]},
            objects={o: arrays[f"object/{o}"] for o in meta["objects"]},
            object_contact={o: arrays[f"object_contact/{o}"] for o in meta["objects"]},
            cameras={c: arrays[f"camera/{c}"] for c in meta["cameras"]},
            segments=[TrajectorySegment(**s) for s in meta["segments"]],
            feasibility=meta["feasibility"],
            placement=meta.get("placement", {}),
        )
        traj.check_shapes()
        return traj

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        return cls.from_bytes(Path(path).read_bytes())


def _interp_poses(T: FloatArray, i0: NDArray[np.int64], a: FloatArray) -> FloatArray:
    """Rigid poses between ``T[i0]`` and ``T[i0 + 1]`` at fractions ``a``: linear translation, slerp."""
    from scipy.spatial.transform import Rotation

    i1 = np.minimum(i0 + 1, len(T) - 1)
    R0 = Rotation.from_matrix(T[i0, :3, :3])
    rel = (R0.inv() * Rotation.from_matrix(T[i1, :3, :3])).as_rotvec()
    out = np.tile(np.eye(4), (len(i0), 1, 1))
    out[:, :3, :3] = (R0 * Rotation.from_rotvec(rel * a[:, None])).as_matrix()
    out[:, :3, 3] = (1.0 - a[:, None]) * T[i0, :3, 3] + a[:, None] * T[i1, :3, 3]
    return out


def resampled_frames(n_frames: int, fps: float, new_fps: float) -> int:
    r"""Frames of an ``n_frames``-frame trajectory at ``fps`` once :func:`resample`\ d to ``new_fps``."""
    if abs(new_fps - fps) < 1e-9:
        return n_frames
    return max(1, int(np.floor(n_frames * new_fps / fps + 1e-9)))


def resample(traj: Trajectory, fps: float) -> Trajectory:
    """``traj`` at ``fps`` frames per second (the render and dataset rate): frame ``k`` is the state at
    ``t = k / fps``, ``floor(n_frames * fps / traj.fps)`` frames (at least one), so the duration is kept.

    Joints, grippers and the base (yaw unwrapped) interpolate linearly between the two nearest source
    frames, object and camera poses by linear translation and slerp; contact flags and segment labels
    take the earlier frame's. A segment keeps its kind and labels; one too short to hold a frame at the
    new rate is dropped; a contact segment's ``source_start`` moves with its first kept frame.
    """
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if abs(fps - traj.fps) < 1e-9:
        return traj
    n = resampled_frames(traj.n_frames, traj.fps, fps)
    s = np.arange(n) * (traj.fps / fps)  # source frame positions
    i0 = np.minimum(np.floor(s + 1e-9).astype(np.int64), traj.n_frames - 1)
    a = np.clip(s - i0, 0.0, 1.0)
    i1 = np.minimum(i0 + 1, traj.n_frames - 1)

    def lerp(x: FloatArray) -> FloatArray:
        w = a.reshape(-1, *([1] * (x.ndim - 1)))
        return np.asarray((1.0 - w) * x[i0] + w * x[i1], dtype=np.float64)

    base = np.array(traj.base, dtype=np.float64)
    base[:, 2] = np.unwrap(base[:, 2])
    base = lerp(base)
    base[:, 2] = (base[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    labels = traj.segment_labels()[i0]
    segments = []
    for k, seg in enumerate(traj.segments):
        kept = np.flatnonzero(labels == k)
        if len(kept) == 0:
            continue
        first = int(kept[0])
        shift = int(round(float(s[first]) - seg.start))
        segments.append(
            TrajectorySegment(
                **{
                    **asdict(seg),
                    "start": first,
                    "end": int(kept[-1]) + 1,
                    "source_start": seg.source_start + shift if seg.kind == "contact" else seg.source_start,
                }
            )
        )
    out = Trajectory(
        robot_id=traj.robot_id,
        world=traj.world,
        fps=float(fps),
        seed=traj.seed,
        joint_names=list(traj.joint_names),
        base=base,
        joints=lerp(traj.joints),
        grippers={arm: lerp(g) for arm, g in traj.grippers.items()},
        objects={o: _interp_poses(T, i0, a) for o, T in traj.objects.items()},
        object_contact={o: np.asarray(c, dtype=bool)[i0] for o, c in traj.object_contact.items()},
        cameras={c: _interp_poses(T, i0, a) for c, T in traj.cameras.items()},
        segments=segments,
        feasibility={**traj.feasibility, "resampled_from_fps": traj.fps},
        placement=dict(traj.placement),
    )
    out.check_shapes()
    return out


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


@dataclass
class PlanFailure:
    """Why one trajectory attempt failed (``cause`` one of :data:`FAILURE_CAUSES`)."""

    cause: FailureCause
    detail: str
    contact: int | None = None  # the contact segment being planned
    timings_s: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
