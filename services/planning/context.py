"""What every step of one planner shares: the robot, the target world, the source task, the capped config,
and the caches of the queries they all ask for (:class:`PlannerContext`).

Frames: world frame of the target world (z up, metres); planar base poses ``(x, y, yaw)``; full
configurations ``q`` are the base's then the joints (:meth:`Robot.q`). A context is per worker and per
(robot, world, source task); it holds no state of any one plan except :attr:`PlannerContext.cse`, the running
plan's Corrective State Expansion draws.

Collision queries and occupancy grids are cached by the exact world configuration they were built for
(object poses, carried objects, margins): building a query copies the geometry model and its broadphase,
and a contact asks for the same few again and again.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from services.expansion.config import CSERun
from services.expansion.object_state import ObjectPoseCheck
from services.geometry.transforms import wrap_angle
from services.planning.base_path import retime_base_path
from services.planning.body_path import BodyDiscs, body_discs
from services.planning.collision_world import CollisionQuery
from services.planning.config import PlannerConfig
from services.planning.occupancy import OccupancyGrid2D, with_obstacles
from services.planning.rollout import PlanState, Rollout
from services.planning.source_task import SourceContact, SourceTask, contact_window
from services.planning.visibility import VisibilityConfig
from services.planning.world import SWEEP_MARGIN_M, PlanningWorld, base_radius, swept_radius
from services.robots.ik import IKConfig
from services.robots.kinematics import camera_pose, ee_pose
from services.robots.model import FloatArray, Robot
from services.robots.reach import ArmReach, arm_reach
from services.scenes.mesh_collision import MeshBody

QUERY_CACHE = 16  # collision queries kept per planner (PlannerContext.query)
GRID_CACHE = 8  # occupancy grids with objects marked kept per planner (PlannerContext.grid_with_objects)
REPLAY_POS_TOL_M = 1e-4  # per-frame replay IK tolerances (see PlannerContext.replay_ik_config)
REPLAY_ROT_TOL_RAD = 1e-3
# during a replay the head looks at the target's tracked centre smoothed over this (Gaussian sigma, s): the
# reconstruction tracks it to a millimetre or so per frame, and half a metre from the camera that turns the
# head by a millirad a frame, 2-3 rad/s^2 at 30 fps (past the acceleration limit) for nothing seen
GAZE_SMOOTHING_S = 0.1


def _cached(cache: OrderedDict[Any, Any], key: Any, build: Callable[[], Any], size: int) -> Any:
    """``cache[key]``, built by ``build()`` when missing; the ``size`` most recently used entries are kept."""
    value = cache.get(key)
    if value is not None:
        cache.move_to_end(key)
        return value
    value = cache[key] = build()
    while len(cache) > size:
        cache.popitem(last=False)
    return value


class PlannerContext:
    """Robot, world, source task and config of a planner, and the queries its steps share."""

    def __init__(self, robot: Robot, world: PlanningWorld, source: SourceTask, cfg: PlannerConfig):
        self.robot = robot
        self.world = world
        self.source = source
        self.data = robot.new_data()
        self.fps = float(source.fps)
        self.bodies = {n: MeshBody.from_trimesh(o.mesh) for n, o in source.objects.items()}
        # the robot collides with an object's convex hull, as the independent checker does: a reconstructed
        # object is an open, partial surface (the sides the cameras saw), and a base parked over the
        # unseen half of a bin passes between its triangles
        self.solids = {n: MeshBody.from_trimesh(o.mesh.convex_hull) for n, o in source.objects.items()}
        self.radius = base_radius(robot)
        self._discs: dict[bytes, BodyDiscs] = {}
        self._swept: dict[bytes, float] = {}
        self._queries: OrderedDict[tuple[Any, ...], CollisionQuery] = OrderedDict()
        self._grids: OrderedDict[tuple[Any, ...], OccupancyGrid2D] = OrderedDict()
        head = robot.camera(robot.spec.head_camera)
        self.vis_cfg = VisibilityConfig.from_camera(
            head.hfov_deg, cfg.fov_margin_deg, cfg.facing_cos_min, cfg.occlusion, cfg.weights
        )
        self.same_robot = robot.id == source.robot_id
        lim = robot.spec.base
        cfg = replace(  # the spec's base limits, capped by the robot's own
            cfg,
            base_v_max=min(cfg.base_v_max, lim.max_linear_velocity),
            base_w_max=min(cfg.base_w_max, lim.max_angular_velocity),
            base_a_max=min(cfg.base_a_max, lim.max_linear_acceleration),
            base_alpha_max=min(cfg.base_alpha_max, lim.max_angular_acceleration),
        )
        self.cfg = cfg
        self.v_max = robot.velocity_limits * cfg.arm_velocity_scale
        self.a_max = np.full(robot.n_joints, min(cfg.arm_acceleration, robot.spec.joint_acceleration_limit))
        pan = robot.spec.head[0] if robot.spec.head else None
        self.pan_index = robot.joint_index(pan) if pan else None
        self.head_idx = robot.joint_indices(robot.spec.head)
        self.head_hfov_rad = math.radians(head.hfov_deg - 2.0 * cfg.fov_margin_deg)
        self.bottom = {n: float(o.mesh.vertices[:, 2].min()) for n, o in source.objects.items()}
        self.windows = [contact_window(c) for c in source.contacts]  # replayed frames per contact
        sigma = GAZE_SMOOTHING_S * self.fps
        # per contact: the source world's target centre per frame, smoothed (GAZE_SMOOTHING_S); a linear
        # filter commutes with the rigid relocation, so one smoothing serves every candidate
        self._gaze_src = [
            gaussian_filter1d(np.asarray(c.T_world_obj, float)[:, :3, 3], sigma, axis=0, mode="nearest")
            for c in source.contacts
        ]
        # per arm, the bound beyond which no posture reaches (None: the tree admits no bound)
        self.reach: dict[str, ArmReach | None] = {a: arm_reach(robot, a) for a in robot.spec.arms}
        self.cse: CSERun | None = None  # the running plan's Corrective State Expansion (cfg.cse)
        self._object_check: ObjectPoseCheck | None = None  # built on first use (a BVH of the scene)

    # ---- robot geometry ----------------------------------------------------------------------------
    def q(self, base: FloatArray | tuple[float, float, float], joints: FloatArray) -> FloatArray:
        return self.robot.q(base, joints)

    def body_discs(self, joints: FloatArray) -> BodyDiscs:
        """The driving body's discs in this arm posture (cached: a trajectory drives in one or two)."""
        key = np.round(joints, 6).tobytes()
        if key not in self._discs:
            self._discs[key] = body_discs(self.robot, self.data, joints, self.radius)
        return self._discs[key]

    def swept_radius(self, joints: FloatArray) -> float:
        """:func:`~services.planning.world.swept_radius` of this posture (cached like :meth:`body_discs`)."""
        key = np.round(joints, 6).tobytes()
        if key not in self._swept:
            self._swept[key] = swept_radius(self.robot, self.data, joints)
        return self._swept[key]

    def drive_discs(self, state: PlanState, turning: tuple[str, ...] = ()) -> BodyDiscs:
        """Floor discs (base frame) bounding the driving robot as ``state`` holds it: one per collision
        geometry (unpadded; a geometry the revolute joints ``turning`` move, at any of their angles:
        :func:`body_discs`) and one per carried object (its vertices' planar extent about their xy box
        centre)."""
        robot_discs = body_discs(
            self.robot, self.data, state.joints, self.radius, margin_m=0.0, turning=turning
        )
        centres, radii = [robot_discs.centres], [robot_discs.radii]
        q0 = self.q((0.0, 0.0, 0.0), state.joints)
        for name, (arm, T_ee_obj) in state.carried.items():
            T = ee_pose(self.robot, self.data, q0, arm) @ T_ee_obj
            # the hull's vertices hold the mesh's extreme points: the same disc from far fewer of them
            xy = (self.solids[name].mesh.vertices @ T[:3, :3].T + T[:3, 3])[:, :2]
            centre = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
            centres.append(centre[None])
            radii.append(np.array([float(np.linalg.norm(xy - centre, axis=1).max())]))
        return BodyDiscs(np.vstack(centres), np.concatenate(radii), self.radius)

    def head_model(
        self, base: FloatArray, joints: FloatArray, p_obj: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Head position and forward axis per base pose, the head panning toward the object within its range
        (a closed form of the per-frame look-at the committed trajectory runs)."""
        cam = self.robot.spec.head_camera
        q0 = self.q((0.0, 0.0, 0.0), joints)
        T_base_cam = camera_pose(self.robot, self.data, q0, cam)
        off = T_base_cam[:3, 3]
        c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
        p_head = np.column_stack(
            [
                base[:, 0] + c * off[0] - s * off[1],
                base[:, 1] + s * off[0] + c * off[1],
                np.full(len(base), off[2]),
            ]
        )
        bearing = np.arctan2(p_obj[1] - p_head[:, 1], p_obj[0] - p_head[:, 0]) - base[:, 2]
        bearing = wrap_angle(bearing)
        if self.pan_index is not None:
            lo, hi = self.robot.lower_limits[self.pan_index], self.robot.upper_limits[self.pan_index]
            bearing = np.clip(bearing, lo, hi)
        heading = base[:, 2] + bearing
        d_head = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(len(base))])
        return p_head, d_head

    def gaze(self, k: int, delta: FloatArray) -> FloatArray:
        """(N, 3) world points the head looks at over contact ``k``'s replayed frames, its target relocated
        by ``delta``: the tracked centre smoothed over ``GAZE_SMOOTHING_S``."""
        s0, s1 = self.windows[k]
        g = self._gaze_src[k][s0:s1]
        return np.asarray(g @ delta[:3, :3].T + delta[:3, 3])

    def replay_ik_config(self, c: SourceContact) -> IKConfig:
        cfg = self.cfg
        return IKConfig(
            max_iters=30,
            # tight: a tolerance-terminated solve leaves a residual that varies frame to frame, and second
            # differences at 30 fps turn a 1 mm one into ~3 rad/s^2 of joint jitter
            pos_tol_m=min(REPLAY_POS_TOL_M, cfg.ik_pos_tol_m * 0.5),
            rot_tol_rad=min(REPLAY_ROT_TOL_RAD, math.radians(cfg.ik_rot_tol_deg) * 0.5),
            use_torso=False,  # the torso lift is slow (~0.07 m/s): it holds the height the start IK chose
            use_base=False,
            n_random_seeds=0,
            stall_iters=6,
            # keep the elbows up in the targets' null space (off the table the hand works on), at a rate
            # well inside the joints' speed limits, as an operator does
            lift_frames=tuple(e for a in c.arms if (e := self.robot.spec.arms[a].elbow_link)),
            lift_gain=0.02 * 30.0 / self.fps,
            lift_max_step=0.1 / self.fps,  # rad per frame: ~0.1 rad/s, so it starts within 1 rad/s^2
            min_iters=1,
        )

    def retime(self, waypoints: FloatArray, start_yaw: float, end_yaw: float) -> FloatArray:
        """The base's motion along ``waypoints`` at the (capped) base limits: turn-drive-turn for a
        differential drive, driving while turning for a holonomic one (the registry's ``base.drive``)."""
        cfg = self.cfg
        return retime_base_path(
            waypoints,
            start_yaw,
            end_yaw,
            self.source.fps,
            cfg.base_v_max,
            cfg.base_w_max,
            cfg.base_a_max,
            cfg.base_alpha_max,
            holonomic=self.robot.spec.base.drive == "holonomic",
        )

    # ---- the world as a state has it ---------------------------------------------------------------
    def grid_with_objects(self, state: PlanState, exclude: str | None = None) -> OccupancyGrid2D:
        """The world's occupancy grid with every task object (a contact's target) not in a hand, other than
        ``exclude``, marked at its current pose (the last :data:`GRID_CACHE` distinct ones are kept)."""
        targets = {c.object for c in self.source.contacts} - {exclude}
        marked = sorted((n, T) for n, T in state.objects.items() if n in targets and n not in state.carried)
        key = tuple((n, np.asarray(T, float).tobytes()) for n, T in marked)

        def build() -> OccupancyGrid2D:
            footprints = [self.bodies[n].mesh.vertices @ T[:3, :3].T + T[:3, 3] for n, T in marked]
            return with_obstacles(self.world.grid, footprints) if footprints else self.world.grid

        grid: OccupancyGrid2D = _cached(self._grids, key, build, GRID_CACHE)
        return grid

    def query(
        self,
        state: PlanState,
        margin_m: float | None = None,
        self_collision: bool = True,
        moving: frozenset[str] | None = None,
        scene_margin_m: float | None = None,
    ) -> CollisionQuery:
        """Collision query for the world as ``state`` has it: objects not in a hand placed, carried ones on
        their hands; clearances ``margin_m`` from the scene and objects (default: the config's); without
        the robot's self pairs when ``self_collision`` is False; only the pairs the joints ``moving`` move
        (see :meth:`CollisionWorld.query`). The last :data:`QUERY_CACHE` distinct ones are kept (a query
        answers for exactly the configuration it was built for)."""
        placed = {n: T for n, T in state.objects.items() if n not in state.carried}
        co_holders = {n: tuple(sorted(h)) for n, h in state.co_held.items() if n in state.carried}
        key = (
            tuple((n, np.asarray(T, float).tobytes()) for n, T in sorted(placed.items())),
            tuple((n, arm, np.asarray(T, float).tobytes()) for n, (arm, T) in sorted(state.carried.items())),
            tuple(sorted(co_holders.items())),
            margin_m,
            self_collision,
            moving,
            scene_margin_m,
        )
        query: CollisionQuery = _cached(
            self._queries,
            key,
            lambda: self.world.collision.query(
                {n: (self.solids[n], T) for n, T in placed.items()},
                {n: (arm, self.solids[n], T) for n, (arm, T) in state.carried.items()},
                margins=None
                if margin_m is None
                else (margin_m if scene_margin_m is None else scene_margin_m, margin_m),
                self_collision=self_collision,
                moving=moving,
                co_holders=co_holders,
            ),
            QUERY_CACHE,
        )
        return query

    def sweep_query(self, state: PlanState) -> CollisionQuery:
        """Collision query for the driving robot: the base path keeps the footprint clear, so this guards
        against penetration only (a reconstructed table edge is a centimetre noisy; a full margin would
        forbid parking at it)."""
        return self.query(state, SWEEP_MARGIN_M)

    def sweep_clear_radius(self, state: PlanState) -> float:
        """The 2-D clearance at which the driving robot (``state.joints`` held, any heading) provably misses
        everything in the occupancy grid's obstacle band: its swept radius plus the sweep's margin plus one
        cell (the grid measures clearance between cell centres, the base stands anywhere in its cell)."""
        r = self.swept_radius(state.joints)
        return r + SWEEP_MARGIN_M + self.world.grid.resolution_m

    def object_pose_cause(self, name: str, T_world_obj: FloatArray) -> str | None:
        """Why object ``name`` cannot stand at ``T_world_obj`` in the scene (None: it can)."""
        if self._object_check is None:
            self._object_check = ObjectPoseCheck(
                self.world.mesh, {n: o.mesh for n, o in self.source.objects.items()}
            )
        return self._object_check.cause(name, T_world_obj)

    # ---- frames ------------------------------------------------------------------------------------
    def emit_many(
        self,
        roll: Rollout,
        state: PlanState,
        base: FloatArray,
        joints: FloatArray,
        touching: list[set[str]] | None = None,
    ) -> None:
        """Emit frames with the carried objects following their hands; ``touching[i]`` are objects the
        hand may touch on frame ``i`` (no collision check of them there, like carried ones)."""
        for n, (b, j) in enumerate(zip(base, joints, strict=True)):
            objects = dict(state.objects)
            q = None
            for o, (arm, T_ee_obj) in state.carried.items():
                if q is None:
                    q = self.q(b, j)
                objects[o] = ee_pose(self.robot, self.data, q, arm) @ T_ee_obj
            extra = touching[n] if touching is not None else set()
            emit(roll, b, j, state.grippers, objects, set(state.carried) | extra)
        if len(base):
            for o in state.carried:
                state.objects[o] = roll.objects[o][-1]


def emit(
    roll: Rollout,
    base: FloatArray,
    joints: FloatArray,
    grippers: dict[str, float],
    objects: dict[str, FloatArray],
    contact: set[str],
) -> None:
    """Append one frame: base, joints, grippers, every object's pose and whether something holds it."""
    roll.base.append(np.asarray(base, dtype=float).copy())
    roll.joints.append(np.asarray(joints, dtype=float).copy())
    for a in roll.grippers:
        roll.grippers[a].append(float(grippers.get(a, 0.0)))
    for n in roll.objects:
        roll.objects[n].append(np.asarray(objects[n]).copy())
        roll.contact[n].append(n in contact)
