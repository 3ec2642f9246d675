"""The source demonstration as the planner needs it: contact segments in world coordinates.

Frames: ``world`` is the source scene's world frame (the demo's odometry frame at its first frame, drift
corrected by the background reconstruction; z up, metres). Base poses are planar ``(x, y, yaw)``.
Object poses are ``T_world_obj`` in each object's *canonical* frame: the object frame of its first
contact segment's track (origin at the object's observed centroid, axes parallel to the world at that
segment's first frame; see :mod:`services.reconstruction.objects`). A later segment's track of the same
object is re-expressed in the canonical frame through the object's known pose at that segment's first
frame (carried in the hand, or resting where it was left).

For each contact segment the planner relocates the whole segment rigidly by
``Delta = T_W^o,new(ref) (T_W^o,src(ref))^-1`` (:mod:`services.geometry.transforms`), with ``ref`` the
segment's reference frame: its first frame, or its last frame when the target object is carried into the
segment (a place segment: the new configuration gives where it is put down).

Carried objects: an object is carried out of a contact segment when a segment arm's gripper is closed at
its end, the object moved during the segment and it ends within reach of that arm's end effector. It stays
attached to that arm (constant ``T_ee_obj``) until the gripper opens in a later contact segment; a
released object that is not that segment's tracked target has no recorded motion after release (it fell
out of view into a container): :attr:`SourceContact.released` says so, and the planner drops it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.geometry.transforms import invert

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SOURCE_TASK_JSON = "source_task.json"
SOURCE_TASK_NPZ = "source_task.npz"
FORMAT_VERSION = 1

GRIPPER_CLOSED = 0.5  # closure at or above which a gripper holds
CARRY_MIN_TRAVEL_M = 0.02
CARRY_MAX_EE_DISTANCE_M = 0.25


class SourceTaskError(ValueError):
    """The demo cannot be turned into a plannable task (no contact segment, a missing object track...)."""


@dataclass
class SourceObject:
    """A task object: its mesh in its canonical frame and whether it is rotationally symmetric (about z)."""

    name: str
    mesh: trimesh.Trimesh
    symmetric: bool


@dataclass
class SourceContact:
    """One contact segment of the source demo (arrays are per frame of the segment, ``N`` frames)."""

    segment_index: int  # index into :attr:`SourceTask.segments`
    label: str
    object: str  # the segment's target object
    arms: list[str]
    frames: IntArray  # (N,) bundle frames
    T_world_obj: FloatArray  # (N, 4, 4) target object, canonical frame
    T_world_ee: dict[str, FloatArray]  # arm -> (N, 4, 4) source end-effector poses
    gripper: dict[str, FloatArray]  # arm -> (N,) closure in [0, 1] (every arm of the source robot)
    joints: FloatArray  # (N, J) source joints (source robot's model order)
    base: FloatArray  # (N, 3) source base poses
    ref: int  # reference frame of the relocation (0 or N - 1)
    carried_in: dict[str, str] = field(default_factory=dict)  # object -> arm holding it at the start
    carried_out: dict[str, str] = field(default_factory=dict)  # object -> arm holding it at the end
    T_ee_obj_out: dict[str, FloatArray] = field(default_factory=dict)  # carried-out object's grasp
    released: dict[str, int] = field(default_factory=dict)  # carried-in object -> release frame offset
    fps: float = 0.0  # the demo's frame rate, set by the SourceTask holding the contact

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def T_world_obj_ref(self) -> FloatArray:
        return np.asarray(self.T_world_obj[self.ref])

    def holding_arms(self, i: int) -> list[str]:
        """The segment's arms holding its target at frame ``i``: gripper closed and the end effector within
        ``CARRY_MAX_EE_DISTANCE_M`` of the object's centre."""
        p = self.T_world_obj[i, :3, 3]
        return [
            a
            for a in self.arms
            if a in self.gripper
            and a in self.T_world_ee
            and self.gripper[a][i] >= GRIPPER_CLOSED
            and float(np.linalg.norm(self.T_world_ee[a][i, :3, 3] - p)) <= CARRY_MAX_EE_DISTANCE_M
        ]

    @property
    def two_handed_out(self) -> bool:
        """The target leaves the segment carried by two or more hands (a box lifted with both)."""
        return self.object in self.carried_out and len(self.holding_arms(self.n_frames - 1)) >= 2

    @property
    def two_handed_in(self) -> bool:
        """The target enters the segment carried by two or more hands (the box carried to be put down)."""
        return self.object in self.carried_in and len(self.holding_arms(0)) >= 2

    @property
    def two_handed(self) -> bool:
        """Two hands hold the target together in this segment (a closed chain: see ``contact_window``)."""
        return self.two_handed_in or self.two_handed_out


@dataclass
class SourceSegment:
    kind: str  # "navigation" | "contact"
    start: int
    end: int
    label: str
    arms: list[str]
    object: str | None


@dataclass
class SourceTask:
    """Everything trajectory generation takes from the demo and its reconstruction."""

    robot_id: str
    fps: float
    instruction: str
    joint_names: list[str]
    segments: list[SourceSegment]
    contacts: list[SourceContact]
    objects: dict[str, SourceObject]
    driven_base: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) the demo's base path

    def __post_init__(self) -> None:
        for c in self.contacts:
            c.fps = self.fps

    def contact_of_segment(self, segment_index: int) -> SourceContact:
        for c in self.contacts:
            if c.segment_index == segment_index:
                return c
        raise KeyError(segment_index)

    @property
    def duration_s(self) -> float:
        return sum(s.end - s.start for s in self.segments) / self.fps

    # ---- files ---------------------------------------------------------------------------------
    def save(self, out: Path) -> dict[str, Path]:
        """Write ``source_task.json``, ``source_task.npz`` and one ``source_object_<name>.ply`` per object."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {"driven_base": self.driven_base}
        contacts = []
        for k, c in enumerate(self.contacts):
            pre = f"contact{k}/"
            arrays[pre + "frames"] = c.frames
            arrays[pre + "T_world_obj"] = c.T_world_obj
            arrays[pre + "joints"] = c.joints
            arrays[pre + "base"] = c.base
            for a, T in c.T_world_ee.items():
                arrays[pre + f"T_world_ee/{a}"] = T
            for a, g in c.gripper.items():
                arrays[pre + f"gripper/{a}"] = g
            for o, T in c.T_ee_obj_out.items():
                arrays[pre + f"T_ee_obj_out/{o}"] = T
            contacts.append(
                {
                    "segment_index": c.segment_index,
                    "label": c.label,
                    "object": c.object,
                    "arms": c.arms,
                    "ref": c.ref,
                    "ee_arms": sorted(c.T_world_ee),
                    "gripper_arms": sorted(c.gripper),
                    "carried_in": c.carried_in,
                    "carried_out": c.carried_out,
                    "released": c.released,
                }
            )
        files = {
            SOURCE_TASK_JSON: out / SOURCE_TASK_JSON,
            SOURCE_TASK_NPZ: out / SOURCE_TASK_NPZ,
        }
        for name, obj in self.objects.items():
            files[object_mesh_file(name)] = out / object_mesh_file(name)
            obj.mesh.export(files[object_mesh_file(name)])
        np.savez_compressed(files[SOURCE_TASK_NPZ], **arrays)  # type: ignore[arg-type]
        doc = {
            "format": "wanda-source-task",
            "version": FORMAT_VERSION,
            "frame": "world: the source scene's (drift-corrected odometry at the first frame), z up, m",
            "robot_id": self.robot_id,
            "fps": self.fps,
            "instruction": self.instruction,
            "joint_names": self.joint_names,
            "segments": [s.__dict__ for s in self.segments],
            "contacts": contacts,
            "objects": {
                n: {"symmetric": o.symmetric, "mesh": object_mesh_file(n)} for n, o in self.objects.items()
            },
        }
        files[SOURCE_TASK_JSON].write_text(json.dumps(doc, indent=2) + "\n")
        return files

    @classmethod
    def load(cls, folder: Path) -> SourceTask:
        folder = Path(folder)
        doc = json.loads((folder / SOURCE_TASK_JSON).read_text())
        if doc.get("version") != FORMAT_VERSION:
            raise SourceTaskError(f"source task version {doc.get('version')} is not {FORMAT_VERSION}")
        with np.load(folder / SOURCE_TASK_NPZ) as z:
            arrays = {k: z[k] for k in z.files}
        contacts = []
        for k, c in enumerate(doc["contacts"]):
            pre = f"contact{k}/"
            contacts.append(
                SourceContact(
                    segment_index=c["segment_index"],
                    label=c["label"],
                    object=c["object"],
                    arms=list(c["arms"]),
                    frames=arrays[pre + "frames"],
                    T_world_obj=arrays[pre + "T_world_obj"],
                    T_world_ee={a: arrays[pre + f"T_world_ee/{a}"] for a in c["ee_arms"]},
                    gripper={a: arrays[pre + f"gripper/{a}"] for a in c["gripper_arms"]},
                    joints=arrays[pre + "joints"],
                    base=arrays[pre + "base"],
                    ref=int(c["ref"]),
                    carried_in=dict(c["carried_in"]),
                    carried_out=dict(c["carried_out"]),
                    T_ee_obj_out={o: arrays[pre + f"T_ee_obj_out/{o}"] for o in c["carried_out"]},
                    released={o: int(v) for o, v in c["released"].items()},
                )
            )
        objects = {
            n: SourceObject(n, _load_mesh(folder / o["mesh"]), bool(o["symmetric"]))
            for n, o in doc["objects"].items()
        }
        return cls(
            robot_id=doc["robot_id"],
            fps=float(doc["fps"]),
            instruction=doc["instruction"],
            joint_names=list(doc["joint_names"]),
            segments=[SourceSegment(**s) for s in doc["segments"]],
            contacts=contacts,
            objects=objects,
            driven_base=arrays.get("driven_base", np.zeros((0, 3))),
        )


APPROACH_WINDOW_M = 0.15
REST_SPEED_M_S = 0.02  # hand speed below which the demo's hands count as at rest


def contact_window(c: SourceContact, reach_m: float = APPROACH_WINDOW_M) -> tuple[int, int]:
    """The frames ``[s0, s1)`` of a contact segment that are replayed verbatim: from the first frame after
    which the end effectors stay within ``reach_m`` of where they are when a gripper first changes, to the
    last frame within ``reach_m`` of where they are when a gripper last changes. Before and after, the
    demo's arms move through free space (from and back to the carried posture); the planner replaces those
    parts by collision-checked arm motions for the new configuration (its robot, its base pose). A segment
    whose grippers never change is replayed whole."""
    n = c.n_frames
    arms = [a for a in c.arms if a in c.gripper and a in c.T_world_ee]
    if not arms:
        return 0, n
    if c.two_handed:
        # two hands on one object form a closed chain: the demo's own motion keeps them on it, from the
        # grasp to the segment's end (the lift, into the demo's carrying posture) and from the segment's
        # start to the release (the place); the planner drives and bridges with the hands held rigidly
        s0, s1 = _free_hand_window(c, arms, reach_m)
        return (0 if c.two_handed_in else s0), (n if c.two_handed_out else s1)
    return _free_hand_window(c, arms, reach_m)


def _free_hand_window(c: SourceContact, arms: list[str], reach_m: float) -> tuple[int, int]:
    """:func:`contact_window` for hands that move through free space before and after the contact."""
    n = c.n_frames
    g = np.stack([c.gripper[a] for a in arms])  # (A, N)
    changed_from_start = np.flatnonzero(np.any(np.abs(g - g[:, :1]) > 0.1, axis=0))
    changed_from_end = np.flatnonzero(np.any(np.abs(g - g[:, -1:]) > 0.1, axis=0))
    if len(changed_from_start) == 0:
        return 0, n
    first, last = int(changed_from_start[0]), int(changed_from_end[-1]) + 1
    p = np.stack([c.T_world_ee[a][:, :3, 3] for a in arms])  # (A, N, 3)
    near_first = np.all(np.linalg.norm(p - p[:, first : first + 1], axis=2) <= reach_m, axis=0)
    near_last = np.all(
        np.linalg.norm(p - p[:, min(last, n - 1) : min(last, n - 1) + 1], axis=2) <= reach_m, axis=0
    )
    s0 = first
    while s0 > 0 and near_first[s0 - 1]:
        s0 -= 1
    s1 = min(last, n)
    while s1 < n and near_last[s1]:
        s1 += 1
    # start and end where the hands are slowest (the operator's pause at the pre-grasp, after the lift):
    # the planned motions before and after come to rest there, so the joints' accelerations stay bounded
    speed = np.zeros(n)
    speed[1:] = np.max(np.linalg.norm(np.diff(p, axis=1), axis=2), axis=0) * c.fps
    slow = speed <= REST_SPEED_M_S
    head = np.flatnonzero(slow[s0 : first + 1])
    s0 = s0 + int(head[0]) if len(head) else s0 + int(np.argmin(speed[s0 : first + 1]))
    if s1 > last:
        tail = np.flatnonzero(slow[last:s1])
        s1 = last + int(tail[-1]) + 1 if len(tail) else last + int(np.argmin(speed[last:s1])) + 1
    return s0, s1


def object_mesh_file(name: str) -> str:
    return f"source_object_{name}.ply"


def _load_mesh(path: Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, force="mesh", process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


# ---- assembling from recorded states and object tracks (pure) -------------------------------------------


@dataclass
class ContactInput:
    """What :func:`assemble_source_task` needs of one contact segment (world frame, see the module doc)."""

    segment_index: int
    label: str
    object: str
    arms: list[str]
    frames: IntArray
    T_world_obj_track: FloatArray  # (N, 4, 4) the track in its own segment frame
    mesh: trimesh.Trimesh  # the track's mesh (its segment frame)
    T_world_ee: dict[str, FloatArray]  # every arm of the source robot
    gripper: dict[str, FloatArray]
    joints: FloatArray
    base: FloatArray


def assemble_source_task(
    robot_id: str,
    fps: float,
    instruction: str,
    joint_names: list[str],
    segments: list[SourceSegment],
    contacts_in: list[ContactInput],
    symmetric: dict[str, bool],
    driven_base: FloatArray | None = None,
) -> SourceTask:
    """Canonical object frames, carried objects and releases (module docstring) from the per-segment tracks.

    Raises :class:`SourceTaskError` for a demo without contact segments."""
    if not contacts_in:
        raise SourceTaskError("the demo has no contact segment: nothing to relocate and replay")
    objects: dict[str, SourceObject] = {}
    T_last: dict[str, FloatArray] = {}  # object -> canonical pose at the end of the last segment it was in
    holding: dict[str, tuple[str, FloatArray]] = {}  # object -> (arm, T_ee_obj)
    contacts: list[SourceContact] = []
    for ci in contacts_in:
        name = ci.object
        track = np.asarray(ci.T_world_obj_track, dtype=float)
        if name not in objects:
            objects[name] = SourceObject(name, ci.mesh, bool(symmetric.get(name, False)))
            T_canon = track
        else:
            # the object's canonical pose at this segment's first frame: in the hand, or where it was left
            if name in holding:
                arm, T_ee_obj = holding[name]
                T_start = ci.T_world_ee[arm][0] @ T_ee_obj
            else:
                T_start = T_last[name]
            T_canon = track @ (invert(track[0]) @ T_start)
        carried_in = {o: arm for o, (arm, _) in holding.items()}
        released: dict[str, int] = {}
        for o, (arm, _) in list(holding.items()):
            g = ci.gripper.get(arm)
            opened = np.flatnonzero(g < GRIPPER_CLOSED) if g is not None else np.array([], dtype=int)
            if len(opened):
                released[o] = int(opened[0])
                del holding[o]
                if o != name:
                    T_last.pop(o, None)  # fell out of view: its resting pose is unknown
        carried_out: dict[str, str] = {}
        T_ee_obj_out: dict[str, FloatArray] = {}
        for o, (arm, T_ee_obj) in holding.items():  # held through the whole segment
            carried_out[o] = arm
            T_ee_obj_out[o] = T_ee_obj
        travel = float(np.linalg.norm(T_canon[-1, :3, 3] - T_canon[0, :3, 3]))
        if name not in holding and travel >= CARRY_MIN_TRAVEL_M:
            best: tuple[float, str] | None = None
            for arm in ci.arms:
                g = ci.gripper.get(arm)
                if g is None or g[-1] < GRIPPER_CLOSED:
                    continue
                d = float(np.linalg.norm(ci.T_world_ee[arm][-1, :3, 3] - T_canon[-1, :3, 3]))
                if d <= CARRY_MAX_EE_DISTANCE_M and (best is None or d < best[0]):
                    best = (d, arm)
            if best is not None:
                arm = best[1]
                T_ee_obj = invert(ci.T_world_ee[arm][-1]) @ T_canon[-1]
                holding[name] = (arm, T_ee_obj)
                carried_out[name] = arm
                T_ee_obj_out[name] = T_ee_obj
        T_last[name] = T_canon[-1]
        contacts.append(
            SourceContact(
                segment_index=ci.segment_index,
                label=ci.label,
                object=name,
                arms=list(ci.arms),
                frames=np.asarray(ci.frames, dtype=np.int64),
                T_world_obj=T_canon,
                T_world_ee={a: np.asarray(T, dtype=float) for a, T in ci.T_world_ee.items()},
                gripper={a: np.asarray(g, dtype=float) for a, g in ci.gripper.items()},
                joints=np.asarray(ci.joints, dtype=float),
                base=np.asarray(ci.base, dtype=float),
                ref=len(ci.frames) - 1 if name in carried_in else 0,
                carried_in=carried_in,
                carried_out=carried_out,
                T_ee_obj_out=T_ee_obj_out,
                released=released,
            )
        )
    driven = np.zeros((0, 3)) if driven_base is None else np.asarray(driven_base, dtype=float)
    return SourceTask(robot_id, fps, instruction, joint_names, segments, contacts, objects, driven)
