"""Planned source-world trajectories re-checked against the simulator's true scene.

Why: planning in the world reconstructed from a demo checks collisions against the reconstructed mesh,
which lacks every surface no camera saw (the back of a shelf, a table's underside). A simulated demo
carries the true house, so each accepted trajectory can be re-checked where it would really run.

Method: one pybullet client holds the demo's layout (:class:`SceneCollisionChecker`: the layout's static
bodies with their primitive collision shapes, the robot with its URDF collision meshes) rebuilt from the
sidecar's ``layout`` id and seed. Per frame the robot is posed at the trajectory's base, joints and
gripper closures, each task object at its planned pose, and pybullet's closest points
(``getClosestPoints`` within ``probe_m``) give the signed distance of every robot link and every task
object to every scene body; a penetration is a negative distance, its depth ``-distance``.

The scene is the layout's static bodies except the floor (the wheels stand on it, objects rest on it)
and except task objects, plus the layout's objects that are no task object, standing where they stood at
the demo's first frame. Task objects are not scene: drop_trash's bin is a static body of the house and a
task object (the planner may relocate it), so it is moved to its planned pose and checked like the can.
Robot-vs-task-object contacts (grasps, a hand in the bin) and object-vs-object contacts (the can in the
bin) are by design and not counted; self-collisions are the planner's checker's business.

Frames: the trajectory's world ``src`` is the demo's odometry frame at its first frame (frame ``odom``);
the simulator's is ``world``, ``T_world_src`` the sidecar's ``T_world_odom``. Bases are planar
``(x, y, yaw)`` in ``src``; task-object poses are ``T_src_obj`` in each object's canonical frame
(:mod:`services.planning.source_task`), mapped to the simulator's body frame by ``T_canon_sim``
(:func:`services.demo.sim.fidelity.canonical_to_sim`). A static task object's body has its base at the
world origin (world-posed meshes), so it is moved by ``T_planned @ inv(T_rest)``, ``T_rest`` its pose at
the demo's first frame.

Failure modes: the canonical-to-sim offset carries the object tracker's error at the first contact
frame (a few mm), and the reconstruction's drift correction is not applied (``T_world_src`` is exact at
frame 0 only), so sub-centimetre depths are noise; count frames beyond 1 cm and 2 cm. pybullet's depth
between convex pieces is the smallest translation that separates them: a link buried in a thick body
reports less than the overlap along its path. A trajectory object that has no contact in the source task
has no ``T_canon_sim`` and is not checked (its name is in :attr:`TruthReport.unmapped`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from services.demo.sim.fidelity import canonical_to_sim, planar, planar_matrix
from services.demo.sim.kinematic_check import SceneCollisionChecker
from services.demo.sim.layout import house_layout
from services.demo.sim.record import load_ground_truth
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory
from services.robots.model import Robot

FloatArray = NDArray[np.float64]

PROBE_M = 0.005  # closest points within this distance; only negative distances (penetrations) count
MIN_DEPTH_M = 1e-4  # shallower is touching (a can standing on the table, numerically a hair inside)
NOT_SCENE = ("floor",)  # static bodies never checked: the wheels stand on the floor, objects rest on it


@dataclass(frozen=True)
class Penetration:
    """One penetration: ``part`` (a robot link or a task object) into the scene body ``body``."""

    frame: int
    depth_m: float
    part: str
    body: str


@dataclass
class TruthReport:
    """A trajectory against the true scene: per-frame deepest penetration (m, >= 0, 0 = none) and which
    part and body it was; per part (robot link or task object) its per-frame deepest penetration, for the
    parts that penetrated at all."""

    depth_m: FloatArray  # (N,)
    part: list[str]  # (N,) deepest part per frame, "" where none
    body: list[str]  # (N,) its scene body, "" where none
    part_depth_m: dict[str, FloatArray] = field(default_factory=dict)  # part -> (N,)
    unmapped: list[str] = field(default_factory=list)  # trajectory objects not checked (no T_canon_sim)

    @property
    def frames(self) -> int:
        return len(self.depth_m)

    def frames_beyond(self, depth_m: float) -> int:
        return int((self.depth_m > depth_m).sum())

    def part_frames_beyond(self, depth_m: float) -> dict[str, int]:
        """Part -> frames where that part penetrates deeper than ``depth_m`` (parts with none left out)."""
        out = {n: int((d > depth_m).sum()) for n, d in self.part_depth_m.items()}
        return {n: c for n, c in sorted(out.items()) if c}

    @property
    def worst(self) -> Penetration | None:
        if not self.frames or self.depth_m.max() <= 0.0:
            return None
        k = int(np.argmax(self.depth_m))
        return Penetration(k, float(self.depth_m[k]), self.part[k], self.body[k])

    def summary(self) -> dict[str, Any]:
        w = self.worst
        return {
            "frames": self.frames,
            "frames_beyond_1cm": self.frames_beyond(0.01),
            "frames_beyond_2cm": self.frames_beyond(0.02),
            "worst_penetration_m": round(w.depth_m, 4) if w else 0.0,
            "worst": {"frame": w.frame, "link": w.part, "body": w.body} if w else None,
            "by_link": self.part_frames_beyond(0.01),
        }


class TruthChecker:
    """Re-checks trajectories planned in the source world against the true scene (module docstring).

    ``gt_dir``: the demo's ground-truth sidecar (``<bundle>.groundtruth``); ``source``: the source task the
    trajectories were planned for (its contacts give ``T_canon_sim``); ``asset_dir``: where the layout's
    meshes are written (a temporary folder when None). Close it (or use it as a context manager)."""

    def __init__(
        self,
        robot: Robot,
        gt_dir: Path,
        source: SourceTask,
        asset_dir: Path | None = None,
        probe_m: float = PROBE_M,
    ):
        meta, arrays = load_ground_truth(Path(gt_dir))
        self.robot = robot
        self.probe_m = probe_m
        self.T_world_src = np.asarray(arrays["T_world_odom"], dtype=np.float64)
        self.T_canon_sim = canonical_to_sim(source, arrays)
        rest = {k.split("/", 1)[1]: v[0] for k, v in arrays.items() if k.startswith("T_world_obj/")}
        layout = house_layout(int(meta["layout"]["id"]), int(meta["layout"]["seed"]))
        self.sim = SceneCollisionChecker(robot, layout, asset_dir)
        world = self.sim.world
        self.client = self.sim.client
        task = set(self.T_canon_sim)
        # task objects: the simulator's body, and the rest pose of those that are static bodies
        self._task_body = {n: world.objects.get(n, world.static.get(n)) for n in task}
        self._static_rest = {n: rest[n] for n in task if n not in world.objects and n in world.static}
        self.scene: dict[int, str] = {
            bid: n for n, bid in world.static.items() if n not in NOT_SCENE and n not in task
        }
        for name, bid in world.objects.items():
            if name not in task:
                world.set_object_pose(name, rest.get(name, layout.objects[name].T_world_obj))
                self.scene[bid] = name
        self._link_name = {-1: p.getBodyInfo(self.sim.body, physicsClientId=self.client)[0].decode()}
        for j in range(p.getNumJoints(self.sim.body, physicsClientId=self.client)):
            self._link_name[j] = p.getJointInfo(self.sim.body, j, physicsClientId=self.client)[12].decode()

    @property
    def scene_bodies(self) -> list[str]:
        """Names of the bodies checked as scene."""
        return sorted(self.scene.values())

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> TruthChecker:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _pose_task_object(self, name: str, T_world_obj: FloatArray) -> None:
        body = self._task_body[name]
        if body is None:
            return
        T = T_world_obj @ np.linalg.inv(self._static_rest[name]) if name in self._static_rest else T_world_obj
        quat = Rotation.from_matrix(T[:3, :3]).as_quat()
        p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), quat.tolist(), physicsClientId=self.client)

    def _penetrations(self, body: int, part_of: dict[int, str] | str) -> dict[str, tuple[float, str]]:
        """Part -> (deepest penetration m, scene body) of ``body``'s links (or the object) in the scene."""
        out: dict[str, tuple[float, str]] = {}
        for sid, sname in self.scene.items():
            for cp in p.getClosestPoints(body, sid, distance=self.probe_m, physicsClientId=self.client):
                depth = -float(cp[8])
                if depth <= MIN_DEPTH_M:
                    continue
                part = part_of if isinstance(part_of, str) else part_of[cp[3]]
                if depth > out.get(part, (0.0, ""))[0]:
                    out[part] = (depth, sname)
        return out

    def check(self, traj: Trajectory) -> TruthReport:
        """Every frame of ``traj`` (planned in the source world) against the true scene."""
        n = traj.n_frames
        depth = np.zeros(n)
        part, body = [""] * n, [""] * n
        part_depth: dict[str, FloatArray] = {}
        objects = [o for o in traj.objects if o in self.T_canon_sim and self._task_body[o] is not None]
        unmapped = sorted(o for o in traj.objects if o not in objects)
        index = {name: i for i, name in enumerate(traj.joint_names)}
        cols = [index[name] for name in self.robot.joint_names]
        for k in range(n):
            values = dict(zip(self.robot.joint_names, traj.joints[k, cols], strict=True))
            for arm, g in traj.grippers.items():
                values.update(self.robot.gripper_joint_values(arm, float(g[k])))
            T_world_base = self.T_world_src @ planar_matrix(traj.base[k])
            self.sim.set_state(planar(T_world_base), values)
            hits = self._penetrations(self.sim.body, self._link_name)
            for o in objects:
                self._pose_task_object(o, self.T_world_src @ traj.objects[o][k] @ self.T_canon_sim[o])
            for o in objects:
                hits.update(self._penetrations(self._task_body[o], o))  # type: ignore[arg-type]
            for name, (d, sname) in hits.items():
                part_depth.setdefault(name, np.zeros(n))[k] = d
                if d > depth[k]:
                    depth[k], part[k], body[k] = d, name, sname
        return TruthReport(depth, part, body, part_depth, unmapped)
