"""Independent validation of planned trajectories (a second code path next to the planner's).

The planner checks its own work with pinocchio and coal; this module re-verifies every accepted trajectory
with pybullet (forward kinematics and collision, robot from its URDF) and its own numpy math (replay
transform, limits, camera model), so a bug in one path is caught by the other. Rejected trajectories never
reach rendering.

Frames and units: the world frame of the trajectory's world (z up, metres, radians); planar base poses
``(x, y, yaw)``; poses are 4x4 ``T_world_<frame>``; cameras ``T_world_cam`` in the OpenCV optical
convention (x right, y down, z forward). Signed distances are negative when shapes overlap.

Checks (:meth:`TrajectoryChecker.check`), each counted by kind in :class:`CheckReport`:

* ``robot_scene`` / ``self``: robot links vs the static scene (the floor excepted) and vs each other, at
  every frame and at states interpolated between frames (joints linear, base straight in xy with the
  shortest yaw) no more than ``dense_max_joint_step_rad`` / ``dense_max_base_step_m`` apart.
* ``robot_object`` / ``object_scene``: robot vs each object and object vs scene (floor included), skipped for
  an object on the frames where it is in contact, carried or falling (``object_contact``).
* ``joint_limits``, ``velocity``, ``acceleration``: URDF position and velocity limits (velocity scaled by the
  registry's ``joint_velocity_scale``) and the registry's acceleration limit, by finite differences at the
  trajectory's fps; ``base_limits``: base speed, yaw rate and their accelerations against the registry.
* ``replay_ee``: on contact segments the end effector (pybullet FK) against ``T_delta @ T_world_ee_src``.
* ``closed_chain``: while two or more hands hold one object (it is in contact, their grippers closed at
  ``GRIPPER_CLOSED`` or more, their end effectors within ``CARRY_MAX_EE_DISTANCE_M`` of its centre), the
  hands' relative pose (pybullet FK) stays within ``ee_pos_tol_m`` / ``ee_rot_tol_deg`` of the one at the
  hold's first frame: the object is rigid between them.
* ``camera``: the trajectory's camera poses against pybullet FK of the camera frame and the mount offset.
* ``visibility``: per navigation segment, the fraction of frames whose head camera sees the target object's
  centre (inside the pinhole image, in front, line of sight not blocked by the scene).

Collision geometry: robot links are convex hulls of their URDF collision meshes (pybullet's default), so
they are at least as large as the planner's meshes; the scene is a concave triangle mesh, hence surface
based: a shape wholly inside a closed scene volume without touching its triangles is not reported.
Collision margins are set to zero so pybullet's distances are exact.

This module holds the pybullet world and runs the checks; the checks on arrays (limits, replay, closed
chain, cameras) are :mod:`.kinematic_checks`, the numpy math :mod:`.check_math`, tolerances and the report
:mod:`.check_report`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pybullet as p
import trimesh
from numpy.typing import ArrayLike, NDArray

from services.geometry.transforms import invert
from services.planning.check_math import (
    dense_substeps,
    floor_faces,
    in_camera_view,
    interpolate_states,
    matrix_to_quat_xyzw,
    pose_distance,
    poses_from_pybullet,
    quat_xyzw_to_matrix,
    wrap,
)
from services.planning.check_report import (
    CONTACT_ACCEL_FACTOR,
    KINDS,
    CheckConfig,
    CheckReport,
    Messages,
    TrajectoryCheckError,
)
from services.planning.kinematic_checks import check_cameras, check_closed_chain, check_limits, check_replay
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory
from services.robots.model import Robot
from services.robots.pybullet_urdf import PLANAR_BASE_JOINTS, pybullet_urdf

__all__ = [  # the checker's parts, importable from here as before the split
    "CONTACT_ACCEL_FACTOR",
    "KINDS",
    "CheckConfig",
    "CheckReport",
    "TrajectoryCheckError",
    "TrajectoryChecker",
    "dense_substeps",
    "floor_faces",
    "in_camera_view",
    "interpolate_states",
    "matrix_to_quat_xyzw",
    "pose_distance",
    "poses_from_pybullet",
    "quat_xyzw_to_matrix",
    "wrap",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# pybullet collision filter groups. Only robot-robot pairs go through performCollisionDetection (its
# persistent contact manifolds are the self-collision query). Robot vs scene and everything involving objects
# is asked with getClosestPoints, which ignores filters and computes afresh: manifolds between a link and a
# concave mesh survive leaving the contact (the chunk's bounding box still overlaps) and report stale,
# growing penetrations. Rays carry pybullet's default group 1, so the scene's mask admits group 1 and the
# robot uses group 32.
_GROUP_RAY = 1
_GROUP_SCENE = 4
_GROUP_FLOOR = 8
_GROUP_OBJECT = 16
_GROUP_ROBOT = 32
# createCollisionShape's shared-memory command holds at most 131072 vertices and 524288 indices; one
# chunk of this many triangles stays below both.
_MAX_CHUNK_FACES = 40_000
_RAY_BATCH = 16_000  # pybullet's MAX_RAY_INTERSECTION_BATCH_SIZE is 16384
_RAY_STOP_SHORT_M = 0.05


# ---- the checker ---------------------------------------------------------------------------------------


class TrajectoryChecker:
    """A pybullet DIRECT client holding the robot, the scene and the task objects; see the module doc.

    ``scene_vertices`` (V, 3) / ``scene_faces`` (F, 3): the world's collision mesh in the world frame.
    ``object_meshes``: each task object's mesh in its own (canonical) frame, posed per frame by the
    trajectory's ``objects``. Call :meth:`close` when done (or use it as a context manager).
    """

    def __init__(
        self,
        robot: Robot,
        scene_vertices: ArrayLike,
        scene_faces: ArrayLike,
        object_meshes: dict[str, trimesh.Trimesh],
        cfg: CheckConfig = CheckConfig(),  # noqa: B008 (frozen dataclass)
    ):
        self.robot = robot
        self.cfg = cfg
        V = np.asarray(scene_vertices, dtype=float)
        F = np.asarray(scene_faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
            raise TrajectoryCheckError(
                f"scene mesh must be vertices (V, 3) and faces (F, 3), got {V.shape}, {F.shape}"
            )
        if len(F) and (F.min() < 0 or F.max() >= len(V)):
            raise TrajectoryCheckError("scene faces index vertices out of range")
        self.client = p.connect(p.DIRECT)
        try:
            self._load_robot()
            is_floor = floor_faces(V, F, cfg.floor_clearance_m)
            self.scene_bodies = self._static_mesh_bodies(V, F[~is_floor], _GROUP_SCENE, _GROUP_RAY)
            # the floor is only checked against objects, never by the robot's wheels standing on it
            self.floor_bodies = self._static_mesh_bodies(V, F[is_floor], _GROUP_FLOOR, 0)
            self.object_bodies = {name: self._object_body(m) for name, m in object_meshes.items()}
            self.object_centres = {
                name: np.asarray(m.bounds.mean(axis=0), dtype=float) for name, m in object_meshes.items()
            }
            self._structural_pairs()
        except BaseException:
            self.close()
            raise

    # ---- setup --------------------------------------------------------------------------------------
    def _load_robot(self) -> None:
        c = self.client
        # URDF_USE_SELF_COLLISION alone: pybullet then skips only parent/child link pairs; the rest of the
        # exclusions (rigid groups, adjacent bodies, structural contacts) are set pair by pair below. Not
        # ..._EXCLUDE_ALL_PARENTS: it would hide the hands vs the torso (an ancestor of every arm link).
        # The base stands on planar x / y / yaw joints from a fixed world link: one joint reset per state
        self.body = p.loadURDF(
            str(pybullet_urdf(self.robot.spec, planar_base=True)),
            useFixedBase=True,
            flags=p.URDF_USE_SELF_COLLISION,
            physicsClientId=c,
        )
        n = p.getNumJoints(self.body, physicsClientId=c)
        infos = [p.getJointInfo(self.body, j, physicsClientId=c) for j in range(n)]
        self.joint_index = {info[1].decode(): j for j, info in enumerate(infos)}
        self.link_index = {info[12].decode(): j for j, info in enumerate(infos)}
        base_name = p.getBodyInfo(self.body, physicsClientId=c)[0].decode()
        self.link_index[base_name] = -1
        self.link_name = {j: name for name, j in self.link_index.items()}
        self._parent = {j: int(info[16]) for j, info in enumerate(infos)}
        self._limits = {j: (float(info[8]), float(info[9]), float(info[11])) for j, info in enumerate(infos)}
        self.collision_links = [
            j for j in range(-1, n) if p.getCollisionShapeData(self.body, j, physicsClientId=c)
        ]
        for j in self.collision_links:
            p.changeDynamics(self.body, j, collisionMargin=0.0, physicsClientId=c)
            p.setCollisionFilterGroupMask(self.body, j, _GROUP_ROBOT, _GROUP_ROBOT, physicsClientId=c)
        for name, value in self.robot.locked_values.items():
            if name in self.joint_index:
                p.resetJointState(self.body, self.joint_index[name], value, physicsClientId=c)
        self._planar = [self.joint_index[j] for j in PLANAR_BASE_JOINTS]
        # what the robot's joints (the planar ones too) were last reset to
        self._joint_values: dict[int, float] = {}
        self._gripper_joints = {
            arm: [j for j in spec.gripper.joints if j in self.joint_index]
            for arm, spec in self.robot.spec.arms.items()
        }
        self._actuated = {self.joint_index[n] for n in self.robot.joint_names if n in self.joint_index}

    def _static_mesh_bodies(self, V: FloatArray, F: NDArray[np.int64], group: int, mask: int) -> list[int]:
        """Concave static triangle-mesh bodies, chunked to fit pybullet's command buffer (faces sorted along
        x, so each chunk is compact and a query far from it ends at its BVH root)."""
        if len(F) == 0:
            return []
        c = self.client
        order = np.argsort(V[F].mean(axis=1)[:, 0], kind="stable")
        bodies = []
        for start in range(0, len(F), _MAX_CHUNK_FACES):
            chunk = F[order[start : start + _MAX_CHUNK_FACES]]
            used, inverse = np.unique(chunk.reshape(-1), return_inverse=True)
            shape = p.createCollisionShape(
                p.GEOM_MESH,
                vertices=V[used].tolist(),
                indices=inverse.astype(int).tolist(),
                flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
                physicsClientId=c,
            )
            bid = p.createMultiBody(0, shape, physicsClientId=c)
            p.changeDynamics(bid, -1, collisionMargin=0.0, physicsClientId=c)
            p.setCollisionFilterGroupMask(bid, -1, group, mask, physicsClientId=c)
            bodies.append(bid)
        return bodies

    def _object_body(self, mesh: trimesh.Trimesh) -> int:
        # Moving objects are convex hulls: pybullet collides a concave mesh only with convex shapes, so a
        # concave object could not meet the concave scene. A concave static object (an open bin the hand
        # reaches into) would need its concave mesh for the robot check; objects vs objects are not checked.
        c = self.client
        hull = mesh.convex_hull
        shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=np.asarray(hull.vertices).tolist(), physicsClientId=c
        )
        bid = p.createMultiBody(0, shape, basePosition=[0.0, 0.0, -100.0], physicsClientId=c)
        p.changeDynamics(bid, -1, collisionMargin=0.0, physicsClientId=c)
        p.setCollisionFilterGroupMask(bid, -1, _GROUP_OBJECT, 0, physicsClientId=c)
        return int(bid)

    def _moving_body(self, link: int) -> int:
        """The link whose parent joint is the nearest actuated joint at or above ``link`` (-1: the base).
        Fixed and registry-locked joints (wheels, suspension, hands) are rigid, as in the reduced model."""
        while link != -1 and link not in self._actuated:
            link = self._parent[link]
        return link

    def _structural_pairs(self) -> None:
        """Disable self-collision for link pairs on one rigid body, on adjacent rigid bodies, listed in the
        registry's ``self_collision_skip_pairs``, or touching at the neutral posture with the base at the
        origin (structural contacts)."""
        c, body = self.client, self.body
        mb = {j: self._moving_body(j) for j in self.collision_links}
        parent_mb = {m: (self._moving_body(self._parent[m]) if m != -1 else None) for m in set(mb.values())}
        skip = {frozenset(pair) for pair in self.robot.spec.self_collision_skip_pairs}
        excluded: set[tuple[int, int]] = set()
        links = self.collision_links
        for a_i, a in enumerate(links):
            for b in links[a_i + 1 :]:
                ma, mb_ = mb[a], mb[b]
                rigid_or_adjacent = ma == mb_ or parent_mb[ma] == mb_ or parent_mb[mb_] == ma
                if rigid_or_adjacent or frozenset((self.link_name[a], self.link_name[b])) in skip:
                    excluded.add((a, b))
        for a, b in excluded:
            p.setCollisionFilterPair(body, body, a, b, 0, physicsClientId=c)
        self._reset_posture()
        p.performCollisionDetection(physicsClientId=c)
        structural = set()
        for cp in p.getContactPoints(body, body, physicsClientId=c):
            if cp[8] <= 0.0:
                structural.add((min(cp[3], cp[4]), max(cp[3], cp[4])))
        for a, b in structural:
            p.setCollisionFilterPair(body, body, a, b, 0, physicsClientId=c)
        self.excluded_self_pairs = excluded | structural
        self.structural_self_pairs = {(self.link_name[a], self.link_name[b]) for a, b in sorted(structural)}

    # ---- state --------------------------------------------------------------------------------------
    def _set_joints(self, idx: list[int], values: list[float]) -> None:
        """Reset the joints at pybullet indices ``idx`` whose value changed since they were last set."""
        last = self._joint_values
        changed = [(j, v) for j, v in zip(idx, values, strict=True) if last.get(j) != v]
        if changed:
            p.resetJointStatesMultiDof(
                self.body, [j for j, _ in changed], [[v] for _, v in changed], physicsClientId=self.client
            )
            last.update(changed)

    def _set_robot(self, base: FloatArray, joints: FloatArray, idx: list[int]) -> None:
        """Planar base pose ``(x, y, yaw)`` (world; the URDF root link's frame) and the joints at pybullet
        joint indices ``idx``, in one reset of what changed."""
        self._set_joints([*self._planar, *idx], [*(float(v) for v in base), *(float(v) for v in joints)])

    def _reset_posture(self) -> None:
        """Neutral joints and open hands: nothing a trajectory leaves out keeps a previous check's value."""
        idx = [self.joint_index[n] for n in self.robot.joint_names if n in self.joint_index]
        values = [
            v
            for n, v in zip(self.robot.joint_names, self.robot.neutral_joints(), strict=True)
            if n in self.joint_index
        ]
        self._set_robot(np.zeros(3), np.asarray(values), idx)
        self._set_grippers(dict.fromkeys(self.robot.spec.arms, 0.0))

    def _set_grippers(self, closures: dict[str, float]) -> None:
        for arm, closure in closures.items():
            names = self._gripper_joints.get(arm)
            if not names:
                continue
            values = self.robot.gripper_joint_values(arm, closure)
            self._set_joints([self.joint_index[j] for j in names], [float(values[j]) for j in names])

    def link_poses(self, links: list[int]) -> FloatArray:
        """(L, 4, 4) ``T_world_link`` (URDF link frames) of the current state, by pybullet FK."""
        if not links:
            return np.zeros((0, 4, 4))
        states = p.getLinkStates(self.body, links, computeForwardKinematics=True, physicsClientId=self.client)
        return poses_from_pybullet(np.array([s[4] for s in states]), np.array([s[5] for s in states]))

    # ---- queries ------------------------------------------------------------------------------------
    def _deepest(self, contacts: Any, link_field: int) -> tuple[float, int]:
        d, link = math.inf, -2
        for cp in contacts:
            if cp[8] < d:
                d, link = float(cp[8]), int(cp[link_field])
        return d, link

    def _robot_scene(self) -> tuple[float, int]:
        best = (math.inf, -2)
        for sid in self.scene_bodies:
            found = self._deepest(p.getClosestPoints(self.body, sid, 0.0, physicsClientId=self.client), 3)
            best = min(best, found)
        return best

    def _check_robot_state(
        self, where: str, msgs: Messages, frame: int | None = None, between: int | None = None
    ) -> None:
        """Robot-vs-scene and self collision of the state last set (after collision detection ran)."""
        tol = self.cfg.penetration_tol_m
        d, link = self._robot_scene()
        if d < -tol:
            msgs.add(
                "robot_scene",
                f"{where}: robot link {self.link_name[link]} penetrates the scene by {_cm(d)}",
                frame=frame,
                between=between,
            )
        ds, la, lb = self._self(self.cfg.self_penetration_tol_m)
        if ds < -tol:
            msgs.add(
                "self",
                f"{where}: robot links {self.link_name[la]} and {self.link_name[lb]} overlap by {_cm(ds)}",
                frame=frame,
                between=between,
            )

    def _self(self, tol: float) -> tuple[float, int, int]:
        """Deepest self-contact deeper than ``tol`` (inf if none) and its links. The broadphase's contact
        manifolds find candidate pairs; each is confirmed by a fresh closest-point query."""
        c, body = self.client, self.body
        deepest: dict[tuple[int, int], float] = {}
        for cp in p.getContactPoints(body, body, physicsClientId=c):
            if cp[8] < -tol:
                pair = (int(cp[3]), int(cp[4]))
                deepest[pair] = min(deepest.get(pair, 0.0), float(cp[8]))
        d, a, b = math.inf, -2, -2
        for la, lb in deepest:
            fresh = p.getClosestPoints(body, body, 0.0, linkIndexA=la, linkIndexB=lb, physicsClientId=c)
            df = min((float(x[8]) for x in fresh), default=math.inf)
            if df < d:
                d, a, b = df, la, lb
        return d, a, b

    def self_overlap(self, joints: FloatArray) -> tuple[float, str, str]:
        """The check's self-collision verdict on one posture (base at the origin, hands open): the deepest
        overlap of two robot links beyond the self tolerance (metres, negative; inf when none) and their
        names. For tools that pick postures (scripts/robot_postures.py) by what the check accepts."""
        self._reset_posture()
        idx = [self.joint_index[n] for n in self.robot.joint_names if n in self.joint_index]
        keep = [k for k, n in enumerate(self.robot.joint_names) if n in self.joint_index]
        self._set_robot(np.zeros(3), np.asarray(joints, dtype=float)[keep], idx)
        p.performCollisionDetection(physicsClientId=self.client)
        d, a, b = self._self(self.cfg.self_penetration_tol_m)
        return d, self.link_name.get(a, ""), self.link_name.get(b, "")

    # ---- the check ----------------------------------------------------------------------------------
    def check(
        self, traj: Trajectory, source: SourceTask, visibility_target: dict[str, str] | None = None
    ) -> CheckReport:
        """Re-verify ``traj`` (planned in this checker's world) against ``source``; see the module doc.

        ``visibility_target`` maps a navigation segment's label to the object it must keep in view (default:
        the object of the next contact segment). Raises :class:`TrajectoryCheckError` when the trajectory
        does not fit this robot, scene objects or source task (names), never for a failed check."""
        t0 = time.perf_counter()
        traj.check_shapes()
        self._validate(traj, visibility_target)
        cfg, c = self.cfg, self.client
        msgs = Messages(cfg)
        tol = cfg.penetration_tol_m
        n = traj.n_frames
        idx = [self.joint_index[name] for name in traj.joint_names]
        self._reset_posture()
        base = np.asarray(traj.base, dtype=float)
        joints = np.asarray(traj.joints, dtype=float)

        limits = [self._limits[self.joint_index[name]] for name in traj.joint_names]
        check_limits(traj, self.robot, limits, cfg, msgs, source)

        # an end effector the registry adds (a grasp frame) is its URDF link's pose times a fixed offset
        ee_anchor = {arm: self.robot.urdf_anchor(spec.ee_frame) for arm, spec in self.robot.spec.arms.items()}
        ee_links = {arm: self.link_index[link] for arm, (link, _) in ee_anchor.items()}
        cam_links = {cam: self.link_index[self.robot.camera(cam).frame] for cam in traj.cameras}
        head = self.robot.spec.head_camera
        fk_links = sorted(
            {*ee_links.values(), *cam_links.values(), self.link_index[self.robot.camera(head).frame]}
        )
        fk_pos = {link: k for k, link in enumerate(fk_links)}
        T_links = np.zeros((n, len(fk_links), 4, 4))
        substeps = dense_substeps(base, joints, cfg.dense_max_joint_step_rad, cfg.dense_max_base_step_m)
        objects = list(traj.objects)
        checked = 0
        grip_last: dict[str, float] = {}
        # per object: the pose its scene penetration was last measured at, and that depth
        scene_depth: dict[str, tuple[bytes, float]] = {}
        for i in range(n):
            self._set_robot(base[i], joints[i], idx)
            grip = {a: float(g[i]) for a, g in traj.grippers.items()}
            if grip != grip_last:
                self._set_grippers(grip)
                grip_last = grip
            for name in objects:
                T = traj.objects[name][i]
                if i > 0 and np.array_equal(T, traj.objects[name][i - 1]):
                    continue  # standing still: pybullet has it there
                p.resetBasePositionAndOrientation(
                    self.object_bodies[name],
                    T[:3, 3].tolist(),
                    matrix_to_quat_xyzw(T[:3, :3]).tolist(),
                    physicsClientId=c,
                )
            p.performCollisionDetection(physicsClientId=c)
            checked += 1
            self._check_robot_state(f"frame {i}", msgs, frame=i)
            for name in objects:
                if traj.object_contact[name][i]:
                    continue
                ob = self.object_bodies[name]
                do, lo = self._deepest(p.getClosestPoints(self.body, ob, 0.0, physicsClientId=c), 3)
                if do < -tol:
                    msgs.add(
                        "robot_object",
                        f"frame {i}: robot link {self.link_name[lo]} penetrates object {name} by {_cm(do)}",
                        frame=i,
                    )
                pose = traj.objects[name][i].tobytes()
                hit = scene_depth.get(name)
                if hit is not None and hit[0] == pose:  # standing where it was last checked: same answer
                    dsc = hit[1]
                else:
                    dsc = math.inf
                    for sid in (*self.scene_bodies, *self.floor_bodies):
                        found = self._deepest(p.getClosestPoints(ob, sid, 0.0, physicsClientId=c), 3)
                        dsc = min(dsc, found[0])
                    scene_depth[name] = (pose, dsc)
                if dsc < -tol:
                    msgs.add(
                        "object_scene",
                        f"frame {i}: object {name} penetrates the scene by {_cm(dsc)}",
                        frame=i,
                    )
            T_links[i] = self.link_poses(fk_links)
            if i + 1 < n and substeps[i] > 1:
                fr, b_mid, q_mid = interpolate_states(
                    base[i], base[i + 1], joints[i], joints[i + 1], int(substeps[i])
                )
                for s, bm, qm in zip(fr, b_mid, q_mid, strict=True):
                    self._set_robot(bm, qm, idx)
                    p.performCollisionDetection(physicsClientId=c)
                    checked += 1
                    self._check_robot_state(f"between frames {i} and {i + 1} (at {s:.2f})", msgs, between=i)

        T_ee = {arm: T_links[:, fk_pos[link]] @ ee_anchor[arm][1] for arm, link in ee_links.items()}
        max_pos, max_rot = check_replay(traj, source, T_ee, self.robot.id, cfg, msgs)
        chain = check_closed_chain(traj, T_ee, cfg, msgs)
        T_cam = {
            cam: T_links[:, fk_pos[link]] @ self.robot.T_frame_cam(cam) for cam, link in cam_links.items()
        }
        check_cameras(traj, T_cam, cfg, msgs)
        T_head = T_links[:, fk_pos[self.link_index[self.robot.camera(head).frame]]] @ self.robot.T_frame_cam(
            head
        )
        nav = self._check_visibility(traj, T_head, visibility_target or {}, msgs)

        counts = msgs.counts()
        violations = [m for k in KINDS for m in msgs.text[k]]
        return CheckReport(
            ok=not any(counts.values()),
            violations=violations,
            counts=counts,
            max_ee_pos_err_m=max_pos,
            max_ee_rot_err_deg=max_rot,
            nav_visible_fraction=min(nav.values()) if nav else None,
            checked_states=checked,
            time_s=time.perf_counter() - t0,
            frames={k: sorted(v) for k, v in msgs.frames.items()},
            dense_between={k: sorted(v) for k, v in msgs.dense.items()},
            nav_visibility=nav,
            max_chain_pos_err_m=chain[0],
            max_chain_rot_err_deg=chain[1],
            chain_frames=chain[2],
        )

    def _validate(self, traj: Trajectory, visibility_target: dict[str, str] | None) -> None:
        if traj.robot_id != self.robot.id:
            raise TrajectoryCheckError(
                f"trajectory is for robot {traj.robot_id!r}, the checker holds {self.robot.id!r}"
            )
        unknown = [j for j in traj.joint_names if j not in self.joint_index]
        if unknown:
            raise TrajectoryCheckError(
                f"trajectory joints {unknown} are not joints of {self.robot.id}'s URDF"
            )
        missing = sorted(set(traj.objects) - set(self.object_bodies))
        if missing:
            raise TrajectoryCheckError(f"trajectory objects {missing} have no mesh in the checker")
        cams = sorted(set(traj.cameras) - set(self.robot.spec.cameras))
        if cams:
            raise TrajectoryCheckError(f"trajectory cameras {cams} are not cameras of {self.robot.id}")
        arms = sorted(set(traj.grippers) - set(self.robot.spec.arms))
        if arms:
            raise TrajectoryCheckError(f"trajectory grippers {arms} are not arms of {self.robot.id}")
        for label, obj in (visibility_target or {}).items():
            if obj not in traj.objects:
                raise TrajectoryCheckError(
                    f"visibility target {obj!r} of segment {label!r} is not a trajectory object"
                )

    # ---- visibility ---------------------------------------------------------------------------------
    def _check_visibility(
        self, traj: Trajectory, T_head: FloatArray, targets: dict[str, str], msgs: Messages
    ) -> dict[str, float]:
        mount = self.robot.camera(self.robot.spec.head_camera)
        out: dict[str, float] = {}
        segs = traj.segments
        for k, seg in enumerate(segs):
            if seg.kind != "navigation" or seg.end <= seg.start:
                continue
            target = targets.get(seg.label)
            if target is None:
                target = next((s.object for s in segs[k + 1 :] if s.kind == "contact"), None)
            if target is None or target not in traj.objects:
                continue
            frames = np.arange(seg.start, seg.end)
            T_obj = np.asarray(traj.objects[target], dtype=float)[frames]
            p_obj = T_obj[:, :3, :3] @ self.object_centres[target] + T_obj[:, :3, 3]
            T_cam = T_head[frames]
            T_cam_world = invert(T_cam)
            p_cam = np.einsum("nij,nj->ni", T_cam_world[:, :3, :3], p_obj) + T_cam_world[:, :3, 3]
            visible = in_camera_view(p_cam, mount)
            visible &= self._line_of_sight(T_cam[:, :3, 3], p_obj, visible)
            frac = float(visible.mean())
            out[seg.label] = frac
            if frac < self.cfg.min_nav_visible_fraction:
                msgs.add(
                    "visibility",
                    f"navigation segment {seg.label!r} (frames {seg.start}-{seg.end - 1}): "
                    f"{target} is visible in {100 * frac:.0f}% of frames "
                    f"< {100 * self.cfg.min_nav_visible_fraction:.0f}%",
                )
        return out

    def _line_of_sight(self, p_from: FloatArray, p_to: FloatArray, todo: BoolArray) -> BoolArray:
        """(N,) True where the segment from ``p_from`` to ``p_to``, stopped 5 cm short of ``p_to`` (the
        surface the object rests on), hits no scene triangle. Only rows in ``todo`` are cast."""
        clear = np.ones(len(p_from), dtype=bool)
        d = p_to - p_from
        length = np.linalg.norm(d, axis=1)
        cast = np.flatnonzero(todo & (length > _RAY_STOP_SHORT_M))
        if len(cast) == 0 or not self.scene_bodies:
            return clear
        end = p_from[cast] + d[cast] * ((length[cast] - _RAY_STOP_SHORT_M) / length[cast])[:, None]
        for s in range(0, len(cast), _RAY_BATCH):
            hits = p.rayTestBatch(
                p_from[cast[s : s + _RAY_BATCH]].tolist(),
                end[s : s + _RAY_BATCH].tolist(),
                collisionFilterMask=_GROUP_SCENE,
                physicsClientId=self.client,
            )
            clear[cast[s : s + _RAY_BATCH]] = [h[0] < 0 for h in hits]
        return clear

    # ---- lifetime -----------------------------------------------------------------------------------
    def close(self) -> None:
        if getattr(self, "client", None) is not None and p.isConnected(self.client):
            p.disconnect(self.client)

    def __enter__(self) -> TrajectoryChecker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cm(d: float) -> str:
    return f"{100 * abs(d):.1f} cm"
