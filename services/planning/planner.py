"""Whole-body trajectory generation: relocated contact segments chained by navigation and arm approach.

Paper appendix "Whole-Body Motion Planning". Frames: the world frame of the target world (z up, metres);
planar base poses ``(x, y, yaw)``; poses 4x4 ``T_world_*``. For each contact segment ``k`` of the source
task, in order:

1. **Navigation.** Base candidates on SE(2) around the relocated target object (rings x rays about the
   source's object-relative base pose; for symmetric objects also ``symmetric_yaw_variants`` rotations of
   the relocation about the object's axis). A candidate is feasible when its footprint is free on the
   occupancy grid, dual-arm whole-body IK (torso + arms, base fixed, multi-seed: current then source
   posture then random) reaches the segment's first end-effector targets collision-free, and RRT-Connect
   over SE(2) finds a base path, retimed into turn-drive-turn motion. Feasible candidates are ranked by
   the visibility cost C_vis (eq. vis_cost; the head is modelled as panning toward the object within its
   joint range) and committed by the configured policy; a committed path whose whole-body sweep collides
   falls through to the next candidate. When line of sight is lost mid-route (ray-cast against the scene),
   a yaw-only spin re-faces the object and the remainder is retimed from the new heading.
2. **Arm approach.** Joint-space RRT-Connect (torso + acting arms) from the navigation posture to the IK
   solution, collision-checked against the scene, placed and carried objects and self, then
   time-parameterised within the velocity/acceleration limits.
3. **Replay.** ``T_W^E(i) = Delta T_W^E,src(i)`` per frame (eq. contact_transform with the object's
   recorded motion replayed rigidly, ``Delta = T_W^o,new(ref) T_W^o,src(ref)^-1``), tracked by per-frame
   IK seeded from the previous frame, every frame collision-checked (the segment's objects excepted), the
   gripper closures replayed from the source; objects carried out stay attached to the hand; a released
   object without a recorded motion (the can into the bin) falls straight down to what is under it.

The head camera looks at the current target object on every frame (within the head's joint limits).

Two hands holding one object (the bimanual box) form a closed chain: the lift is replayed into the demo's
carrying posture and the place from it, the robot drives with the arms held (no retreat, no arm drift),
and the place's approach is the held object's rigid bridge (:mod:`services.planning.closed_chain`); base
candidates stand square to the object (``PlannerConfig.two_hand_candidates``).

Corrective State Expansion (``PlannerConfig.cse``, :mod:`services.expansion`; draws from its own stream of
the trajectory seed, so with every expansion off or at probability 0 the plan is the plain one): a
feasible candidate is expanded before it is committed -- the navigation start cone with the co-rotation
of the target, endpoint and replay targets, then Object State Expansion of the target about its centroid
with the base parked -- and re-validated (IK, replay at the moved pose, collisions, the frames emitted
before); the commit adds the arm drift to the navigation joints and ends the arm approach with the
cone-cycloid. Each falls back to the plain plan when it fails; ``feasibility["cse"]`` records what was
applied and why samples were rejected, ``feasibility["expansion_type"]`` labels the trajectory.
Failures are returned as :class:`~services.planning.trajectory.PlanFailure` with the cause of the last
candidate that got furthest.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter1d

from services.demo.sim.motion import trapezoid_duration, trapezoid_progress
from services.expansion.config import (
    APPROACH_CYCLOID,
    ARM_DRIFT,
    NAV_START_CONE,
    OBJECT_STATE,
    CSEConfig,
    CSERun,
)
from services.expansion.geometry import group_pivot, rotate_about
from services.expansion.object_state import ObjectPoseCheck, expand_object_state
from services.expansion.robot_state import (
    ArmDrift,
    CycloidApproach,
    HeadModel,
    arm_drift_offsets,
    cycloid_approach,
    expand_nav_start,
)
from services.planning.arm_path import JointPathConfig, JointPathResult, plan_joint_path, time_parameterize
from services.planning.base_candidates import (
    BaseCandidateConfig,
    base_candidates,
    in_bearing_sector,
    object_relative_base,
)
from services.planning.base_path import BasePathConfig, plan_base_path, retime_base_path
from services.planning.body_path import (
    BodyChecker,
    BodyDiscs,
    BodyPathConfig,
    body_discs,
    plan_body_path,
    poses_clear,
)
from services.planning.checker import CONTACT_ACCEL_FACTOR, CheckConfig
from services.planning.closed_chain import ChainError, chain_transition
from services.planning.collision_world import (
    CollisionConfig,
    CollisionQuery,
    CollisionWorld,
    driving_frontier,
    scene_collider,
)
from services.planning.occupancy import OccupancyGrid2D, occupancy_from_mesh, with_known_floor, with_obstacles
from services.planning.source_task import APPROACH_WINDOW_M, SourceContact, SourceTask, contact_window
from services.planning.trajectory import PlanFailure, Trajectory, TrajectorySegment
from services.planning.transforms import base_matrix, invert, pose_error, rot_z, wrap_angle
from services.planning.visibility import (
    OcclusionRaycaster,
    VisibilityConfig,
    VisibilityWeights,
    first_lost_step,
    step_visibility,
    visibility_cost,
)
from services.robots.ik import IKConfig, look_at, solve_ik, solve_ik_multiseed
from services.robots.kinematics import camera_pose, ee_pose
from services.robots.model import BASE_NQ, FloatArray, Robot
from services.robots.reach import ArmReach, arm_reach, out_of_reach
from services.scenes.mesh_collision import MeshBody

GRAVITY = 9.81
# backing away from furniture before turning (TrajectoryPlanner._backoff): distances tried (m), the
# collision-check step along the way (m) and the headings checked for a free turn in place
BACKOFF_M = (0.15, 0.3, 0.45, 0.6)
BACKOFF_STEP_M = 0.025
BACKOFF_TURN_SAMPLES = 36
FINAL_APPROACH_M = 0.6
BRAKE_ACCEL_FRACTION = 0.5  # of the acceleration limits: the stop after a replay (TrajectoryPlanner._brake)
# candidate paths are swept every 0.1 s of their retimed motion (every 3rd frame at 30 fps, every frame at
# 10 fps), the committed one on every frame. Sparser sweeps miss a hand's pass through furniture that the
# committed path's check then finds, failing the commit (0.2-0.3 s did, at 30 fps)
SWEEP_PERIOD_S = 0.1
SWEEP_MARGIN_M = 0.005
# during a replay the head looks at the target's tracked centre smoothed over this (Gaussian sigma, s): the
# reconstruction tracks it to a millimetre or so per frame, and half a metre from the camera that turns the
# head by a millirad a frame, 2-3 rad/s^2 at 30 fps (past the acceleration limit) for nothing seen
GAZE_SMOOTHING_S = 0.1
# a contact's start IK tries its random seeds only when one of its given seeds (the demo's posture, the tuck,
# the carried posture) ended this near the targets. In 407 start IKs over 30 placements (30 fps) the random
# seeds found 23 solutions, each where a given seed had converged into a collision; where every given seed
# stopped farther off (median 19 cm) they found none
START_IK_RANDOM_WITHIN_M = 0.01
DRIVEN_FLOOR_MARGIN_M = 0.12  # the floor a little beyond the demo robot's footprint was driven over too
HEAD_LIMIT_MARGIN_RAD = 0.05


QUERY_CACHE = 16  # collision queries kept per planner (TrajectoryPlanner._query)
GRID_CACHE = 8  # occupancy grids with objects marked kept per planner (TrajectoryPlanner._grid_with_objects)
REPLAY_POS_TOL_M = 1e-4  # per-frame replay IK tolerances (see TrajectoryPlanner._replay_ik_config)
REPLAY_ROT_TOL_RAD = 1e-3


# beyond an arm's reach bound by this much a start target is skipped (IK converges within 1 mm)
REACH_SLACK_M = 0.005
RETREAT_RELEASED_MARGIN_M = 0.01  # the retreat's clearance from the object just let go of (_retreat)


@dataclass(frozen=True)
class PlannerConfig:
    policy: str = "min_cost"  # "min_cost" | "first_feasible"
    candidates: BaseCandidateConfig = BaseCandidateConfig()
    # for a contact whose target two hands hold (the box): the hands keep the demo's grasp on either end,
    # so the base stands square to the object as the demo's did, a few degrees and centimetres off at most
    two_hand_candidates: BaseCandidateConfig = BaseCandidateConfig(
        rays=9, ray_spread_deg=16.0, ring_offsets_m=(0.0, -0.03, 0.03, -0.06, 0.06, -0.1, 0.1)
    )
    visibility_gate: bool = False
    fov_margin_deg: float = 5.0
    facing_cos_min: float = 0.5
    occlusion: bool = True
    respin: bool = True
    weights: VisibilityWeights = VisibilityWeights()
    ik_seeds: int = 8
    ik_max_iters: int = 200
    ik_pos_tol_m: float = 0.002
    ik_rot_tol_deg: float = 1.0
    base_path: BasePathConfig = BasePathConfig()
    # body-aware base paths (services/planning/body_path.py), tried after the whole-sweep disc; None: off
    # bounded by iterations (the same answer on any machine); the time limit is only a cap
    body_path: BodyPathConfig | None = BodyPathConfig(max_iters=1500, time_limit_s=5.0, near_ends_m=0.6)
    joint_path: JointPathConfig = JointPathConfig()
    base_v_max: float = 0.5
    base_w_max: float = math.radians(45.0)
    base_a_max: float = 0.5
    base_alpha_max: float = math.radians(90.0)
    arm_velocity_scale: float = 0.5
    arm_acceleration: float = 2.0
    symmetric_yaw_variants: int = 16
    collision: CollisionConfig = CollisionConfig()
    commit_tries: int = 8  # feasible candidates tried in cost order before the segment fails
    # state checks an arm search gets on a candidate's first try; one that runs out is retried with
    # joint_path.max_checks after the other feasible candidates failed (None: the full budget at once)
    first_pass_arm_checks: int | None = 5000
    grid_resolution_m: float = 0.05
    cse: CSEConfig | None = None  # Corrective State Expansion (services/expansion); None: plain planning

    @property
    def ik(self) -> IKConfig:
        return IKConfig(
            max_iters=self.ik_max_iters,
            pos_tol_m=self.ik_pos_tol_m * 0.5,
            rot_tol_rad=math.radians(self.ik_rot_tol_deg) * 0.5,
            n_random_seeds=self.ik_seeds,
            use_torso=True,
            use_base=False,
        )


@dataclass
class PlanningWorld:
    """Everything about one target world the planner queries: mesh, occupancy grid, colliders, rays."""

    world_id: str
    mesh: trimesh.Trimesh
    grid: OccupancyGrid2D
    collision: CollisionWorld
    raycaster: OcclusionRaycaster


def planning_grid(
    mesh: trimesh.Trimesh,
    robot: Robot,
    cfg: PlannerConfig = PlannerConfig(),
    driven_base: FloatArray | None = None,
) -> OccupancyGrid2D:
    """The occupancy grid of a world's scene mesh (world frame, z up). ``driven_base`` (N, 3): base poses
    the demo's robot drove through (source world): the floor within the footprint radius plus
    ``DRIVEN_FLOOR_MARGIN_M`` of each is known to be floor, though no camera saw it (the robot hid it)."""
    grid = occupancy_from_mesh(mesh.vertices, mesh.faces, resolution_m=cfg.grid_resolution_m)
    if driven_base is not None and len(driven_base):
        radius = base_radius(robot) + DRIVEN_FLOOR_MARGIN_M
        grid = with_known_floor(grid, np.asarray(driven_base)[:, :2], radius)
    return grid


def build_planning_world(
    world_id: str,
    mesh: trimesh.Trimesh,
    robot: Robot,
    cfg: PlannerConfig = PlannerConfig(),
    driven_base: FloatArray | None = None,
    frontier: trimesh.Trimesh | None = None,
) -> PlanningWorld:
    """Occupancy grid (:func:`planning_grid`), collision tiles and ray caster of a world's scene mesh.

    ``frontier``: the closure of the space no camera saw (a reconstruction's,
    :mod:`services.reconstruction.unobserved`). It joins ``mesh`` in the collider (the world's ``mesh`` and
    its collision tiles: unknown space is not free, whatever touches it is checked in 3-D) and, as far as
    it blocks driving, in the occupancy grid (:func:`driving_frontier`); not in the ray caster (visibility
    is what the rendered views show, and they show the observed and completed surfaces)."""
    collider = scene_collider(mesh, frontier)
    driving = None if frontier is None else driving_frontier(frontier, robot)
    grid = planning_grid(scene_collider(mesh, driving), robot, cfg, driven_base)
    return PlanningWorld(
        world_id, collider, grid, CollisionWorld(robot, collider, cfg.collision), OcclusionRaycaster(mesh)
    )


def sweep_clear_slack(grid: OccupancyGrid2D) -> float:
    """Slack (m) by which a floor disc's grid clearance must exceed its radius for the disc to miss the grid's
    obstacle band by the sweep's margin: that margin plus a cell's diagonal (the grid measures between cell
    centres; the disc's centre and an obstacle's point lie anywhere in their cells)."""
    return SWEEP_MARGIN_M + math.sqrt(2.0) * grid.resolution_m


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


def base_radius(robot: Robot) -> float:
    return float(np.max(np.linalg.norm(np.asarray(robot.spec.base.footprint), axis=1)))


def swept_radius(robot: Robot, data: Any, joints: FloatArray, margin_m: float = 0.05) -> float:
    """Radius (m) of the disc about the base z axis that the whole robot stays in while it turns in place
    with ``joints`` held: the farthest bounding sphere of its collision geometries (frames without
    geometry, like virtual sensor frames, do not count; :func:`body_path.body_discs`) plus ``margin_m``
    (the occupancy grid measures clearance between cell centres), at least the footprint's radius."""
    r = body_discs(robot, data, joints, base_radius(robot), margin_m=0.0).turning_radius_m
    return max(base_radius(robot), r + margin_m)


@dataclass
class _Rollout:
    """The trajectory being built, frame by frame."""

    base: list[FloatArray] = field(default_factory=list)
    joints: list[FloatArray] = field(default_factory=list)
    grippers: dict[str, list[float]] = field(default_factory=dict)
    objects: dict[str, list[FloatArray]] = field(default_factory=dict)
    contact: dict[str, list[bool]] = field(default_factory=dict)
    segments: list[TrajectorySegment] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.base)


@dataclass
class _State:
    base: FloatArray
    joints: FloatArray
    grippers: dict[str, float]
    objects: dict[str, FloatArray]  # current T_world_obj of every object
    carried: dict[str, tuple[str, FloatArray]]  # object -> (arm, T_ee_obj)
    # a carried object's other holding hands: object -> {arm: T_ee_obj} (the box between both hands); the
    # object rides on its ``carried`` arm, these hands keep their pose on it (a closed chain)
    co_held: dict[str, dict[str, FloatArray]] = field(default_factory=dict)


class _Fail(Exception):
    def __init__(self, cause: str, detail: str, budget_spent: bool = False):
        super().__init__(detail)
        self.cause = cause
        self.detail = detail
        self.budget_spent = budget_spent  # an arm search ran out of a reduced first-pass budget


class TrajectoryPlanner:
    """Plans trajectories of one robot in one world for one source task (holds per-worker scratch)."""

    def __init__(
        self, robot: Robot, world: PlanningWorld, source: SourceTask, cfg: PlannerConfig = PlannerConfig()
    ):
        self.robot = robot
        self.world = world
        self.source = source
        self.data = robot.new_data()
        self.bodies = {n: MeshBody.from_trimesh(o.mesh) for n, o in source.objects.items()}
        # the robot collides with an object's convex hull, as the independent checker does: a reconstructed
        # object is an open, partial surface (the sides the cameras saw), and a base parked over the
        # unseen half of a bin passes between its triangles
        self.solids = {n: MeshBody.from_trimesh(o.mesh.convex_hull) for n, o in source.objects.items()}
        self.radius = base_radius(robot)
        # the grids of the contact being planned (see _plan_contact): with every task object, and without
        # the contact's own target (where the robot parks next to it)
        self._grid = self._grid_goal = world.grid
        # base RRT-Connect answers of that contact from where its navigation starts (plan_base_path reuses)
        self._base_rrt_paths: dict[tuple[str, float], list[FloatArray]] = {}
        self._discs: dict[bytes, BodyDiscs] = {}
        self._swept: dict[bytes, float] = {}
        # collision queries by world configuration (object poses, carried objects, margins): building one
        # copies the geometry model and its broadphase (~45 ms); a contact asks for the same few repeatedly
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
        self._head_idx = robot.joint_indices(robot.spec.head)
        self._head_hfov_rad = math.radians(head.hfov_deg - 2.0 * cfg.fov_margin_deg)
        self.bottom = {n: float(o.mesh.vertices[:, 2].min()) for n, o in source.objects.items()}
        self.windows = [contact_window(c) for c in source.contacts]  # replayed frames per contact
        sigma = GAZE_SMOOTHING_S * float(source.fps)
        # per contact: the source world's target centre per frame, smoothed (GAZE_SMOOTHING_S); a linear
        # filter commutes with the rigid relocation, so one smoothing serves every candidate
        self._gaze_src = [
            gaussian_filter1d(np.asarray(c.T_world_obj, float)[:, :3, 3], sigma, axis=0, mode="nearest")
            for c in source.contacts
        ]
        self._arm_checks: int | None = None  # the arm searches' first-pass budget while it applies
        # per arm, the bound beyond which no posture reaches (None: the tree admits no bound)
        self._reach: dict[str, ArmReach | None] = {a: arm_reach(robot, a) for a in robot.spec.arms}
        self._cse: CSERun | None = None  # this plan() call's Corrective State Expansion (cfg.cse)
        self._object_check: ObjectPoseCheck | None = None  # built on first use (a BVH of the scene)

    # ---- public -----------------------------------------------------------------------------------
    def plan(
        self, placement: dict[int, FloatArray], start_base: FloatArray, seed: int
    ) -> Trajectory | PlanFailure:
        """One trajectory: ``placement[k]`` is the new ``T_world_obj`` of contact ``k``'s target object at
        its reference frame; the robot starts at ``start_base`` in the navigation posture."""
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        # CSE draws from its own stream of the seed: the planner's rng sees the same draws with CSE off
        self._cse = CSERun(self.cfg.cse, seed) if self.cfg.cse is not None else None
        src = self.source
        missing = [a for c in src.contacts for a in c.arms if a not in self.robot.spec.arms]
        if missing:
            return PlanFailure(
                "ik", f"robot {self.robot.id} has no arm(s) {sorted(set(missing))} the task uses"
            )
        deltas = {k: placement[k] @ invert(c.T_world_obj_ref) for k, c in enumerate(src.contacts)}
        state = _State(
            base=np.asarray(start_base, dtype=float),
            joints=self.robot.navigation_joints(),
            grippers={a: 0.0 for a in self.robot.spec.arms},
            objects=self._initial_objects(deltas),
            carried={},
        )
        roll = _Rollout(
            grippers={a: [] for a in self.robot.spec.arms},
            objects={n: [] for n in src.objects},
            contact={n: [] for n in src.objects},
        )
        feas: dict[str, Any] = {"contacts": []}
        for k, contact in enumerate(src.contacts):
            try:
                record = self._plan_contact(k, contact, deltas[k], state, roll, rng, timings)
            except _Fail as f:
                timings["total"] = time.perf_counter() - t0
                return PlanFailure(f.cause, f.detail, contact=k, timings_s=_rounded(timings))  # type: ignore[arg-type]
            feas["contacts"].append(record)
        timings["total"] = time.perf_counter() - t0
        feas["timings_s"] = _rounded(timings)
        if self._cse is not None:
            feas["cse"] = self._cse.record()
        feas["expansion_type"] = self._cse.expansion_type() if self._cse is not None else "none"
        joints = self._smooth_head(np.asarray(roll.joints))
        traj = Trajectory(
            robot_id=self.robot.id,
            world=self.world.world_id,
            fps=src.fps,
            seed=seed,
            joint_names=list(self.robot.joint_names),
            base=np.asarray(roll.base),
            joints=joints,
            grippers={a: np.asarray(g) for a, g in roll.grippers.items()},
            objects={n: np.asarray(T) for n, T in roll.objects.items()},
            object_contact={n: np.asarray(c, dtype=bool) for n, c in roll.contact.items()},
            cameras=self._cameras(np.asarray(roll.base), joints),
            segments=roll.segments,
            feasibility=feas,
            placement={str(k): np.round(T, 6).tolist() for k, T in placement.items()},
        )
        return traj

    # ---- setup ------------------------------------------------------------------------------------
    def _initial_objects(self, deltas: dict[int, FloatArray]) -> dict[str, FloatArray]:
        out: dict[str, FloatArray] = {}
        for k, c in enumerate(self.source.contacts):
            if c.object not in out and not c.carried_in.get(c.object):
                out[c.object] = deltas[k] @ c.T_world_obj[0]
        for n in self.source.objects:
            out.setdefault(n, np.eye(4))
        return out

    def _q(self, base: FloatArray | tuple[float, float, float], joints: FloatArray) -> FloatArray:
        return self.robot.q(base, joints)

    def _body_discs(self, joints: FloatArray) -> BodyDiscs:
        """The driving body's discs in this arm posture (cached: a trajectory drives in one or two)."""
        key = np.round(joints, 6).tobytes()
        if key not in self._discs:
            self._discs[key] = body_discs(self.robot, self.data, joints, self.radius)
        return self._discs[key]

    def _swept_radius(self, joints: FloatArray) -> float:
        """:func:`swept_radius` of this posture (cached like :meth:`_body_discs`)."""
        key = np.round(joints, 6).tobytes()
        if key not in self._swept:
            self._swept[key] = swept_radius(self.robot, self.data, joints)
        return self._swept[key]

    def _drive_discs(self, state: _State, turning: tuple[str, ...] = ()) -> BodyDiscs:
        """Floor discs (base frame) bounding the driving robot as ``state`` holds it: one per collision
        geometry (unpadded; a geometry the revolute joints ``turning`` move, at any of their angles:
        :func:`body_discs`) and one per carried object (its vertices' planar extent about their xy box
        centre)."""
        robot_discs = body_discs(
            self.robot, self.data, state.joints, self.radius, margin_m=0.0, turning=turning
        )
        centres, radii = [robot_discs.centres], [robot_discs.radii]
        q0 = self._q((0.0, 0.0, 0.0), state.joints)
        for name, (arm, T_ee_obj) in state.carried.items():
            T = ee_pose(self.robot, self.data, q0, arm) @ T_ee_obj
            # the hull's vertices hold the mesh's extreme points: the same disc from far fewer of them
            xy = (self.solids[name].mesh.vertices @ T[:3, :3].T + T[:3, 3])[:, :2]
            centre = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
            centres.append(centre[None])
            radii.append(np.array([float(np.linalg.norm(xy - centre, axis=1).max())]))
        return BodyDiscs(np.vstack(centres), np.concatenate(radii), self.radius)

    def _grid_with_objects(self, state: _State, exclude: str | None = None) -> OccupancyGrid2D:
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

    def _query(
        self,
        state: _State,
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

    # ---- one contact segment ------------------------------------------------------------------------
    def _plan_contact(
        self,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        state: _State,
        roll: _Rollout,
        rng: np.random.Generator,
        timings: dict[str, float],
    ) -> dict[str, Any]:
        cfg = self.cfg
        t = time.perf_counter()
        s0, _ = self.windows[k]
        p_obj = (delta @ c.T_world_obj[s0])[:3, 3]
        variants = [delta]
        # a rotationally symmetric target (the can) may be approached from any side with the demo's
        # object-relative pose: its relocation rotated about its axis. Not a target the robot holds
        # (carried in: rotating it would turn the hand's grasp)
        if (
            self.source.objects[c.object].symmetric
            and cfg.symmetric_yaw_variants > 1
            and c.object not in c.carried_in
        ):
            for j in range(1, cfg.symmetric_yaw_variants):
                R = np.eye(4)
                R[:3, :3] = rot_z(2 * math.pi * j / cfg.symmetric_yaw_variants)
                about = np.eye(4)
                about[:3, 3] = p_obj
                variants.append(about @ R @ invert(about) @ delta)
        contact_ignore = frozenset({c.object, *c.carried_in})
        tried: dict[str, int] = {
            "footprint": 0,
            "goal_collision": 0,
            "path_collision": 0,
            "nav_plan": 0,
            "ik": 0,
            "reach": 0,
            "replay_ik": 0,
            "replay_limits": 0,
            "replay_collision": 0,
            "visibility": 0,
            "chain": 0,
        }
        sweep = self._sweep_query(state)
        # along a candidate's path only the base moves: the goal test above covers self-collision
        drive = self._query(state, SWEEP_MARGIN_M, self_collision=False)
        # the replayed contact is the demo's own: no clearance from the objects, a small one from the scene
        # (CollisionConfig.replay_scene_margin_m: a reconstructed board is a centimetre or two off)
        replay_query = self._query(state, 0.0, scene_margin_m=self.cfg.collision.replay_scene_margin_m)
        # a base pose where every disc of the driving body (arms held, carried objects in hand) clears the
        # grid's obstacle band (below) cannot touch anything there: its exact whole-body test is skipped
        # while ranking candidate paths (the committed path is still checked on every frame)
        # the scene's grid plus the objects standing where this contact's robot drives (the relocated bin):
        # base paths avoid them and the clearance shortcut below stays exact. Base goals and the last
        # straight leg use the grid without this contact's target: the demo parked a few cm from it, the
        # grid's cell-conservative outline would push every base out of reach (the exact 3-D gates decide)
        grid = self._grid = self._grid_with_objects(state)
        goal_grid = self._grid_goal = self._grid_with_objects(state, exclude=c.object)
        self._base_rrt_paths = {}
        drive_discs = self._drive_discs(state)
        clear_slack = sweep_clear_slack(grid)
        sweep_stride = max(1, round(SWEEP_PERIOD_S * float(self.source.fps)))

        def parks(cand: FloatArray) -> bool:
            """The robot as it drives (arms held) fits at the goal."""
            if sweep.in_collision(self._q(cand, state.joints)):
                tried["goal_collision"] += 1
                return False
            return True

        def routes(cand: FloatArray) -> Iterator[dict[str, Any]]:
            """Each base path to ``cand`` (:meth:`_base_paths`' order), retimed, not yet swept."""
            for wp in self._base_paths(state, cand):
                retimed = self._retime(wp, float(state.base[2]), float(cand[2]))
                yield {"base_goal": cand, "base_path": retimed, "waypoints": wp}

        def costed(info: dict[str, Any]) -> dict[str, Any]:
            base = info["base_path"]
            p_head, d_head = self._head_model(base, state.joints, p_obj)
            vc = visibility_cost(base, p_head, d_head, p_obj, self.vis_cfg, self.world.raycaster)
            return {**info, "vis": vc}

        def swept_free(info: dict[str, Any]) -> bool:
            """The whole driving robot misses everything along the retimed path, every ``sweep_stride``-th
            pose, where the grid alone does not already clear it."""
            swept = info["base_path"][::sweep_stride]
            near = ~poses_clear(grid, drive_discs, swept, clear_slack)
            return not any(drive.in_collision(self._q(b, state.joints)) for b in swept[near])

        def gated(info: dict[str, Any]) -> bool:
            if cfg.visibility_gate and info["vis"].rho_vis < 1.0:
                tried["visibility"] += 1
                return False
            return True

        def drivable(cand: FloatArray) -> dict[str, Any] | None:
            """The cheap gates: the robot fits at the goal and along the first retimed path whose sweep is
            free, and that path's visibility cost (and gate)."""
            if not parks(cand):
                return None
            n_paths = 0
            for info in routes(cand):
                n_paths += 1
                if swept_free(info):
                    full = costed(info)
                    return full if gated(full) else None
            tried["nav_plan" if n_paths == 0 else "path_collision"] += 1
            return None

        def reaches(vi: int, dv: FloatArray, info: dict[str, Any]) -> dict[str, Any] | None:
            """The expensive gates: whole-body IK to the segment's first targets, then the whole contact
            segment replayed frame by frame, collision-checked."""
            cand = info["base_goal"]
            targets = {a: dv @ c.T_world_ee[a][s0] for a in c.arms}
            ik = self._solve_start(
                cand,
                targets,
                c,
                state,
                rng,
                lambda q: not replay_query.in_collision(q, ignore=contact_ignore),
            )
            if ik is None or replay_query.in_collision(ik, ignore=contact_ignore):
                tried["ik"] += 1
                return None
            if not self._segment_reachable(ik, dv, c, self.windows[k]):
                tried["reach"] += 1
                return None
            q_goal = look_at(self.robot, self.data, ik, self.robot.spec.head_camera, self._gaze(k, dv)[0])
            bridge = None
            if c.two_handed_in:  # the held object moves to the replay's start with both hands on it
                try:
                    bridge = self._chain_bridge(k, c, dv, cand, state, ik, replay_query)
                except _Fail:
                    tried["chain"] += 1
                    return None
                q_goal = self._q(cand, bridge[-1])
            try:
                replayed = self._replay_joints(k, c, dv, cand, q_goal, replay_query)
            except _Fail as f:
                tried[f.cause if f.cause in ("replay_ik", "replay_limits") else "replay_collision"] += 1
                return None
            return {
                **info,
                "variant": vi,
                "delta": dv,
                "q_ik": q_goal,
                "replayed": replayed,
                "bridge": bridge,
            }

        # Candidates passing the cheap gates, then the expensive ones lazily in commit order: by cost for
        # min_cost (the first to pass them all is the argmin over the feasible set, eq. b*; by_cost), in
        # generation order for first_feasible. The same choice as evaluating every candidate fully
        # (select_candidate; under min_cost but for by_cost's one difference), at a fraction of the IK and
        # sweeps. A candidate whose commit fails (its arm approach, say) gives way to the next feasible one
        # in the same order, under either policy.
        n_cand = 0

        def in_generation_order() -> Iterator[tuple[int, FloatArray, FloatArray]]:
            """Base candidates (variant, its Delta, base pose) past the footprint and reach tests."""
            nonlocal n_cand
            for vi, dv in enumerate(variants):
                p_targets = [(self._reach[a], (dv @ c.T_world_ee[a][s0])[:3, 3]) for a in c.arms]
                T_obj0 = dv @ c.T_world_obj[0]
                ref = object_relative_base(c.T_world_obj[0], c.base[0], T_obj0)
                ring_cfg = cfg.two_hand_candidates if c.two_handed else cfg.candidates
                cands = base_candidates(p_obj[:2], ref, ring_cfg)
                if len(variants) > 1:  # each ray from the variant that puts the demo's relative pose nearest
                    cands = cands[in_bearing_sector(cands, p_obj[:2], ref, math.pi / len(variants))]
                ok = goal_grid.free(cands[:, :2], self.radius)
                tried["footprint"] += int((~ok).sum())
                for cand in cands[ok]:
                    n_cand += 1
                    # a first target no posture reaches from here: the start IK (reaches) would fail on
                    # every seed, so the candidate never commits; skipping its base path changes nothing
                    if any(r is not None and out_of_reach(r, cand, p, REACH_SLACK_M) for r, p in p_targets):
                        tried["reach"] += 1
                        continue
                    yield vi, dv, cand

        def by_cost() -> Iterator[tuple[int, FloatArray, dict[str, Any]]]:
            """Drivable candidates by the cost of their path (ties in generation order, as select_candidate
            breaks them). Every candidate's first path is planned and costed up front; a path is swept only
            when it comes first in line, and one whose sweep fails gives way to its candidate's next path,
            back in line at that path's cost. The sweep is most of a candidate's price, and the min-cost
            order reaches a feasible candidate after a few of them. The one difference from sweeping every
            candidate first: a candidate whose first path fails its sweep while a later one costs less (a
            detour that sees more) is queued at the first path's cost until that path is swept."""
            line: list[tuple[float, int, int]] = []
            held: dict[int, tuple[int, FloatArray, Iterator[dict[str, Any]], dict[str, Any], int]] = {}

            def enqueue(order: int, vi: int, dv: FloatArray, paths: Iterator[dict[str, Any]], n: int) -> None:
                info = next(paths, None)
                if info is None:
                    tried["nav_plan" if n == 0 else "path_collision"] += 1
                    return
                info = costed(info)
                held[order] = (vi, dv, paths, info, n + 1)
                heapq.heappush(line, (float(info["vis"].cost), order, n))

            for order, (vi, dv, cand) in enumerate(in_generation_order()):
                if parks(cand):
                    enqueue(order, vi, dv, routes(cand), 0)
            timings[f"contact{k}_candidates"] = time.perf_counter() - t  # every first path costed
            while line:
                _, order, _ = heapq.heappop(line)
                vi, dv, paths, info, n = held.pop(order)
                if not swept_free(info):
                    enqueue(order, vi, dv, paths, n)
                elif gated(info):
                    yield vi, dv, info

        def feasible_in_order() -> Iterator[dict[str, Any]]:
            if cfg.policy == "first_feasible":
                source: Iterator[tuple[int, FloatArray, dict[str, Any]]] = (
                    (vi, dv, info)
                    for vi, dv, cand in in_generation_order()
                    if (info := drivable(cand)) is not None
                )
                timings[f"contact{k}_candidates"] = time.perf_counter() - t
            else:
                source = by_cost()
            for vi, dv, info in source:
                full = reaches(vi, dv, info)
                if full is not None:
                    yield full

        last: _Fail | None = None
        # arm searches first get a reduced budget: a candidate whose approach (or retreat) needs more is
        # retried with the full one only after every other feasible candidate failed
        deferred: list[dict[str, Any]] = []

        def commit(cand: dict[str, Any], expanded: dict[str, Any] | None) -> dict[str, Any] | None:
            nonlocal last
            mark = roll.n
            saved = _copy_state(state)
            try:
                record = self._commit(k, c, cand, state, roll, timings)
                if "moved" in cand:  # the object was static since frame 0: it was always there
                    name, T_moved = cand["moved"]
                    roll.objects[name][:mark] = [T_moved.copy() for _ in range(mark)]
                if self._cse is not None:
                    self._cse.applied(record["cse"])
                return record
            except _Fail as f:
                last = f
                _truncate(roll, mark)
                state.base, state.joints, state.grippers = saved.base, saved.joints, saved.grippers
                state.objects, state.carried, state.co_held = saved.objects, saved.carried, saved.co_held
                if cand is expanded and self._cse is not None:
                    for e in expanded["cse_events"]:
                        self._cse.reject(e["kind"], f"commit_{f.cause}")
                if f.budget_spent:
                    deferred.append(cand)
                return None

        n_feasible = 0
        self._arm_checks = cfg.first_pass_arm_checks
        try:
            for nominal in feasible_in_order():
                n_feasible += 1
                if n_feasible > cfg.commit_tries:
                    break
                expanded = None
                if self._cse is not None:
                    t = time.perf_counter()
                    expanded = self._expand_candidate(k, c, nominal, state, roll, replay_query)
                    timings["cse"] = timings.get("cse", 0.0) + time.perf_counter() - t
                # a failed expanded commit falls back to the un-expanded candidate
                for cand in [expanded, nominal] if expanded is not None else [nominal]:
                    record = commit(cand, expanded)
                    if record is not None:
                        return record
        finally:
            self._arm_checks = None
        for cand in deferred:  # the hard searches, now with the full budget
            record = commit(cand, None)
            if record is not None:
                return record
        if n_feasible == 0:
            cause = "no_base_pose" if n_cand == 0 else max(tried, key=lambda s: (s != "footprint", tried[s]))
            cause = {
                "reach": "ik",
                "replay_limits": "replay_ik",  # tracked, but too fast or jumping for the joint limits
                "replay_collision": "collision",
                "goal_collision": "no_base_pose",
                "path_collision": "collision",
                "footprint": "no_base_pose",
                "chain": "arm_plan",  # the held object's bridge stands in for the arm approach
            }.get(cause, cause)
            raise _Fail(cause, f"contact {k} ({c.label}): no feasible base candidate of {n_cand} ({tried})")
        assert last is not None
        raise last

    def _sweep_query(self, state: _State) -> CollisionQuery:
        """Collision query for the driving robot: the base path keeps the footprint clear, so this guards
        against penetration only (a reconstructed table edge is a centimetre noisy; a full margin would
        forbid parking at it)."""
        return self._query(state, SWEEP_MARGIN_M)

    def _sweep_clear_radius(self, state: _State) -> float:
        """The 2-D clearance at which the driving robot (``state.joints`` held, any heading) provably misses
        everything in the occupancy grid's obstacle band: its swept radius plus the sweep's margin plus one
        cell (the grid measures clearance between cell centres, the base stands anywhere in its cell)."""
        r = self._swept_radius(state.joints)
        return r + SWEEP_MARGIN_M + self.world.grid.resolution_m

    def _base_paths(self, state: _State, cand: FloatArray) -> Iterator[FloatArray]:
        """Base paths (waypoints, K x 2) to ``cand``, most conservative first: RRT-Connect for discs from
        the robot's whole sweep (arms held, :meth:`_sweep_clear_radius`) down to its footprint, each to a
        point ``FINAL_APPROACH_M`` before the goal on its heading then straight in (the way an operator
        parks at furniture), and finally to the goal itself. The caller keeps the first whose retimed
        whole-body sweep is free."""
        grid, goal_grid, cfg = self._grid, self._grid_goal, self.cfg
        r_swept = self._sweep_clear_radius(state)
        pre = cand[:2] - FINAL_APPROACH_M * np.array([np.cos(cand[2]), np.sin(cand[2])])
        straight_in = goal_grid.segment_free(pre, cand[:2], self.radius)
        for i, r in enumerate(np.linspace(r_swept, self.radius, 3)):
            if straight_in and grid.free(pre[None], r)[0] and grid.free(state.base[None, :2], r)[0]:
                reuse = self._base_rrt_paths.setdefault(("grid", float(r)), [])
                path = plan_base_path(grid, state.base[:2], pre, float(r), cfg.base_path, reuse)
                if path.waypoints is not None:
                    yield np.vstack([path.waypoints, cand[None, :2]])
            if i == 0 and cfg.body_path is not None:
                # the real body (arms out to the sides, turning only where it fits), to the pre-goal
                body = self._body_discs(state.joints)
                bp = cfg.body_path
                ends = (state.base[:2], cand[:2])
                if BodyChecker(goal_grid, body, bp.turn_step_rad, ends, bp.near_ends_m).drive_free(
                    pre, cand[:2]
                ):
                    res = plan_body_path(
                        grid,
                        body,
                        state.base[:2],
                        float(state.base[2]),
                        pre,
                        float(cand[2]),
                        cfg.body_path,
                        self._base_rrt_paths.setdefault(("body", 0.0), []),
                    )
                    if res.waypoints is not None:
                        yield np.vstack([res.waypoints, cand[None, :2]])
        for r in (0.5 * (r_swept + self.radius), self.radius):
            if goal_grid.free(state.base[None, :2], r)[0]:
                reuse = self._base_rrt_paths.setdefault(("goal_grid", float(r)), [])
                path = plan_base_path(goal_grid, state.base[:2], cand[:2], float(r), cfg.base_path, reuse)
                if path.waypoints is not None:
                    yield path.waypoints

    def _segment_reachable(
        self, q_start: FloatArray, delta: FloatArray, c: SourceContact, window: tuple[int, int]
    ) -> bool:
        """Whether IK (seeded along the way) reaches the relocated targets at a few keyframes of the
        segment from this base: the first-frame IK alone admits bases from which the lift or the drop
        is out of reach."""
        q = q_start
        s0, s1 = window
        n = s1 - s0
        for i in sorted({s0 + n // 3, s0 + (2 * n) // 3, s1 - 1} - {s0}):
            res = solve_ik(
                self.robot,
                self.data,
                {a: delta @ c.T_world_ee[a][i] for a in c.arms},
                q,
                replace(self.cfg.ik, use_torso=False),
            )
            if not res.success:
                return False
            q = res.q
        return True

    def _solve_start(
        self,
        cand: FloatArray,
        targets: dict[str, FloatArray],
        c: SourceContact,
        state: _State,
        rng: np.random.Generator,
        accept: Callable[[FloatArray], bool] | None = None,
    ) -> FloatArray | None:
        """Whole-body IK to the contact's first targets at base ``cand`` (the first converged solution
        ``accept`` takes), refined to the replay's tolerance; None when no seed gets there."""
        # the current posture (the navigation tuck), the carried one (the demo's free-space arms: near the
        # manipulation postures, where the tuck is far from them), the source's own posture at the replayed
        # window's first frame (where the targets are). Seeded from the source's posture first, the
        # solutions replayed more often but lay farther from the posture the robot arrives in: at 30 fps
        # the arm approaches took up to 12 s where 2.6 s did, 6 % more data for the same CPU and yield.
        # IK moves only the torso and the contact's arms, and
        # so does the approach: every seed keeps the other joints where they are (a seed's other arm would
        # stand in the replay's first frame, a jump from where the approach left it)
        moved = self.robot.joint_indices(
            [*self.robot.spec.torso, *(j for a in c.arms for j in self.robot.spec.arms[a].joints)]
        )

        def seed(joints: FloatArray) -> FloatArray:
            j = state.joints.copy()
            j[moved] = joints[moved]
            return self._q(cand, j)

        seeds = [self._q(cand, state.joints), seed(self.robot.carried_joints(state.joints))]
        if self.same_robot:
            seeds.append(seed(c.joints[contact_window(c)[0]]))  # the demo at the targets' frame
        res = solve_ik_multiseed(
            self.robot, self.data, targets, seeds, self.cfg.ik, rng, accept, START_IK_RANDOM_WITHIN_M
        )
        if not res.success:
            return None
        # converge to the replay's tolerance here, where the approach will end: otherwise the first replayed
        # frame corrects the start's residual (up to the 2 mm IK tolerance) in one step, a 5-8 rad/s^2 kink
        fine = solve_ik(
            self.robot,
            self.data,
            targets,
            res.q,
            replace(self._replay_ik_config(c), lift_frames=(), min_iters=0),
        )
        return fine.q if fine.success else res.q

    def _chain_bridge(
        self,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        base: FloatArray,
        state: _State,
        q_ik: FloatArray,
        query: CollisionQuery,
    ) -> FloatArray:
        """Joints (N, J) at ``base`` carrying contact ``k``'s two-handed target from where the hands hold it
        to the replay's first targets (:func:`~services.planning.closed_chain.chain_transition`), the torso
        to the height the start IK ``q_ik`` chose, the head to the replay's first gaze; raises
        :class:`_Fail`."""
        primary = state.carried[c.object][0]
        arms = [primary, *state.co_held.get(c.object, {})]
        s0 = self.windows[k][0]
        T_end = {a: delta @ c.T_world_ee[a][s0] for a in arms}
        torso = self.robot.joint_indices(self.robot.spec.torso)
        # the head turns smoothly from where it looks to where the replay's first frame will look (the
        # camera rides on the torso, which ends at q_ik's height): tracking the box half a metre in front
        # of it, the tilt's acceleration ran to 3x its limit
        head_idx = self._head_idx
        h0 = state.joints[head_idx]
        q_end = look_at(self.robot, self.data, q_ik, self.robot.spec.head_camera, self._gaze(k, delta)[0])
        h1 = q_end[BASE_NQ:][head_idx]

        def look(q: FloatArray, s: float) -> FloatArray:
            out = q.copy()
            out[BASE_NQ:][head_idx] = (1.0 - s) * h0 + s * h1
            return out

        check = CheckConfig()
        try:
            return chain_transition(
                self.robot,
                self.data,
                base,
                state.joints,
                primary,
                T_end,
                q_ik[BASE_NQ:][torso],
                float(self.source.fps),
                self._replay_ik_config(c),
                look,
                lambda q: not query.in_collision(q),
                self.v_max,
                check.acceleration_tol * self.robot.spec.joint_acceleration_limit,
            )
        except ChainError as e:
            raise _Fail(
                "arm_plan", f"contact {k}: the two-handed bridge failed ({e.cause}): {e.detail}"
            ) from e

    def _head_model(
        self, base: FloatArray, joints: FloatArray, p_obj: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Head position and forward axis per base pose, the head panning toward the object within its range
        (a closed form of the per-frame look-at the committed trajectory runs)."""
        cam = self.robot.spec.head_camera
        q0 = self._q((0.0, 0.0, 0.0), joints)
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

    # ---- committing one candidate -----------------------------------------------------------------
    def _commit(
        self,
        k: int,
        c: SourceContact,
        cand: dict[str, Any],
        state: _State,
        roll: _Rollout,
        timings: dict[str, float],
    ) -> dict[str, Any]:
        t = time.perf_counter()
        events: list[dict[str, Any]] = list(cand.get("cse_events", []))
        if "moved" in cand:  # an expansion moved the (static) target object: it stands there from now on
            state.objects[cand["moved"][0]] = cand["moved"][1].copy()
        p_obj = (cand["delta"] @ c.T_world_obj[self.windows[k][0]])[:3, 3]
        base = cand["base_path"]
        spins = 0
        if cand.get("respin", True):  # a nav-start-cone drive stays straight
            base, spins = self._respin(
                base, cand["waypoints"], state.joints, p_obj, float(cand["base_goal"][2])
            )
        # the approach ends at the replayed window's first posture, itself checked for penetration only
        query = self._query(state, 0.0)
        drift = self._arm_drift(len(base), state.joints)
        if drift is not None and state.co_held:
            # the drift moves each arm on its own: between two hands on one object it would break the
            # closed chain, so both hold still (coherent drift would need a closed-chain IK per frame)
            assert self._cse is not None
            self._cse.reject(ARM_DRIFT, "closed_chain")
            drift = None
        nav_joints = None
        tries = 0
        while drift is not None:
            try:
                nav_joints = self._navigation_joints(k, base, p_obj, state, drift.offsets)
                break
            except _Fail:
                assert self._cse is not None and self._cse.cfg.arm_drift is not None
                self._cse.reject(ARM_DRIFT, "collision")
                tries += 1
                # another offset (the arms tuck close to the body: a wrist's noise can reach it)
                drift = (
                    self._draw_drift(len(base), state.joints)
                    if tries < self._cse.cfg.arm_drift.attempts
                    else None
                )
        if nav_joints is None:
            nav_joints = self._navigation_joints(k, base, p_obj, state, None)
        elif drift is not None:
            events.append(drift.event(k, roll.n))
        start = roll.n
        self._emit_many(roll, state, base, nav_joints)
        state.base, state.joints = base[-1].copy(), nav_joints[-1].copy()
        roll.segments.append(
            TrajectorySegment("navigation", start, roll.n, f"navigate: {c.label}", object=c.object)
        )
        timings[f"contact{k}_navigation"] = time.perf_counter() - t

        # arm approach
        t = time.perf_counter()
        q_goal = cand["q_ik"]  # the look-at posture the replay was computed from
        moving = [*self.robot.spec.torso, *(j for a in c.arms for j in self.robot.spec.arms[a].joints)]
        idx = self.robot.joint_indices(moving)
        # the arm search moves only these joints, the base parked: the pairs they do not move are checked
        # once, at the start
        arm_query = self._query(state, 0.0, moving=frozenset(moving))
        head_idx = self.robot.joint_indices(self.robot.spec.head)
        j0 = state.joints.copy()
        goal_j = q_goal[BASE_NQ:]
        approach_ignore = frozenset(c.carried_in)
        near_ignore = frozenset({c.object, *c.carried_in})
        q_goal_full = self._q(state.base, goal_j)
        ee_goal = {a: ee_pose(self.robot, self.data, q_goal_full, a)[:3, 3] for a in c.arms}

        def approach_near(q: FloatArray) -> bool:
            # within the replayed window's reach of its first posture the hand may touch the target, as
            # it does in the demo there; farther away the target is an obstacle like any other
            return all(
                np.linalg.norm(ee_pose(self.robot, self.data, q, a)[:3, 3] - ee_goal[a]) <= APPROACH_WINDOW_M
                for a in c.arms
            )

        def ignored(q: FloatArray) -> frozenset[str]:
            return near_ignore if approach_near(q) else approach_ignore

        def free(q: FloatArray) -> bool:
            return not arm_query.in_collision(q, ignore=ignored(q))

        def valid(x: FloatArray) -> bool:
            jj = j0.copy()
            jj[idx] = x
            jj[head_idx] = goal_j[head_idx]
            return free(self._q(state.base, jj))

        if cand.get("bridge") is not None:  # both hands hold the target: its bridge is the approach
            self._emit_approach(k, c, state, roll, cand["bridge"], None)
            timings[f"contact{k}_approach"] = time.perf_counter() - t
            return self._replay_and_leave(k, c, cand, state, roll, timings, events, spins, 0)
        j0[head_idx] = goal_j[head_idx]
        q_start = self._q(state.base, j0)
        if query.in_collision(q_start, ignore=ignored(q_start)):
            raise _Fail("arm_plan", f"contact {k}: the arm approach starts in collision")

        lo, hi = self.robot.lower_limits[idx], self.robot.upper_limits[idx]
        via = [self.robot.carried_joints(j0)[idx]]  # the acting arms up in the demo's free-space posture
        goal_row = j0.copy()
        goal_row[idx] = goal_j[idx]  # the approach's last row: the replay's first posture on these joints
        # the cone-cycloid end of the approach (Robot State Expansion), after a joint path to its start
        cycloid = self._cycloid_approach(k, c, state.base, goal_row, free)
        tail = np.zeros((0, len(j0)))
        res = None
        if cycloid is not None:
            res = plan_joint_path(j0[idx], cycloid.joints[0][idx], lo, hi, valid, self._joint_path_cfg, via)
            if res.path is None:
                assert self._cse is not None
                self._cse.reject(APPROACH_CYCLOID, "arm_plan")
                res = None
            else:
                tail = cycloid.joints[1:]
                events.append(cycloid.event(k))
        if res is None:
            res = plan_joint_path(j0[idx], goal_j[idx], lo, hi, valid, self._joint_path_cfg, via)
        if res.path is None:
            raise _Fail(
                "arm_plan",
                f"contact {k}: arm approach RRT-Connect failed ({res.reason}, {res.checks} checks)",
                self._budget_spent(res),
            )
        samples = time_parameterize(res.path, self.v_max[idx], self.a_max[idx], self.source.fps)
        seq = np.repeat(j0[None], len(samples), axis=0)
        seq[:, idx] = samples
        seq[:, head_idx] = goal_j[head_idx]
        if len(tail):
            seq = np.vstack([seq, tail])
        touching = [
            {c.object} if approach_near(self._q(state.base, jj)) else set() for jj in seq
        ]  # the last centimetres before the replayed window, where the demo's hand may touch the target
        self._emit_approach(k, c, state, roll, seq, touching)
        timings[f"contact{k}_approach"] = time.perf_counter() - t
        return self._replay_and_leave(k, c, cand, state, roll, timings, events, spins, len(res.path))

    def _emit_approach(
        self,
        k: int,
        c: SourceContact,
        state: _State,
        roll: _Rollout,
        seq: FloatArray,
        touching: list[set[str]] | None,
    ) -> None:
        """Emit the arm approach ``seq`` (N, J) of contact ``k`` at the parked base as its segment."""
        start = roll.n
        self._emit_many(roll, state, np.repeat(state.base[None], len(seq), axis=0), seq, touching)
        state.joints = seq[-1].copy()
        roll.segments.append(
            TrajectorySegment(
                "approach",
                start,
                roll.n,
                f"approach: {c.label}",
                arms=list(c.arms),
                object=c.object,
                contact=k,
            )
        )

    def _replay_and_leave(
        self,
        k: int,
        c: SourceContact,
        cand: dict[str, Any],
        state: _State,
        roll: _Rollout,
        timings: dict[str, float],
        events: list[dict[str, Any]],
        spins: int,
        approach_waypoints: int,
    ) -> dict[str, Any]:
        """The rest of a commit after the approach: the replay, the retreat and the back-off; the record."""
        t = time.perf_counter()
        record = self._replay(k, c, cand["delta"], state, roll, cand["replayed"])
        timings[f"contact{k}_replay"] = time.perf_counter() - t
        t = time.perf_counter()
        record["retreat_waypoints"] = self._retreat(k, c, state, roll)
        if k + 1 < len(self.source.contacts):
            record["backoff_m"] = self._backoff(c, state, roll)
        timings[f"contact{k}_retreat"] = time.perf_counter() - t
        vis = cand["vis"]
        record.update(
            base_goal=np.round(cand["base_goal"], 4).tolist(),
            yaw_variant=cand["variant"],
            visibility={
                "rho_vis": round(vis.rho_vis, 4),
                "c_bar": round(vis.c_bar, 4),
                "theta_err": round(vis.theta_err, 4),
                "L_xy": round(vis.L_xy, 3),
                "Psi_yaw": round(vis.Psi_yaw, 3),
                "cost": round(vis.cost, 4),
            },
            respins=spins,
            approach_waypoints=approach_waypoints,
        )
        if self._cse is not None:
            record["cse"] = events
        return record

    @property
    def _joint_path_cfg(self) -> JointPathConfig:
        """The arm searches' settings, with the first pass's reduced check budget while it runs."""
        jp = self.cfg.joint_path
        if self._arm_checks is None or (jp.max_checks is not None and jp.max_checks <= self._arm_checks):
            return jp
        return replace(jp, max_checks=self._arm_checks)

    def _budget_spent(self, res: JointPathResult) -> bool:
        """Whether a failed arm search stopped at a first-pass budget below the full one."""
        cfg = self._joint_path_cfg
        return (
            res.reason == "no_path"
            and cfg is not self.cfg.joint_path
            and cfg.max_checks is not None
            and res.checks >= cfg.max_checks
        )

    def _retreat(self, k: int, c: SourceContact, state: _State, roll: _Rollout) -> int:
        """After the replayed window, the acting arms go back to their navigation posture (the registry's
        compact tuck, else the carried posture: what the demo's arms did through free space) by joint-space
        RRT-Connect, carried objects attached, every state collision-checked for penetration, once the joints
        are at rest (:meth:`_brake`); to the carried posture where the navigation one collides here. Returns
        the path's waypoint count (0: already there). Hands holding one object together stay where the
        replay left them, the demo's carrying posture: the next navigation drives with it. Within
        ``APPROACH_WINDOW_M`` of where the replay left them the hands may touch the target they just let go
        of (the box put down between them), as at the approach's end."""
        robot = self.robot
        start = roll.n
        idx = robot.joint_indices([j for a in c.arms for j in robot.spec.arms[a].joints])
        goal = robot.navigation_joints(state.joints)
        q_end = self._q(state.base, state.joints)
        ee_end = {a: ee_pose(robot, self.data, q_end, a)[:3, 3] for a in c.arms}
        near_ignore = frozenset({c.object} - set(state.carried))

        def ignored(q: FloatArray) -> frozenset[str]:
            near = all(
                np.linalg.norm(ee_pose(robot, self.data, q, a)[:3, 3] - ee_end[a]) <= APPROACH_WINDOW_M
                for a in c.arms
            )
            return near_ignore if near else frozenset()

        if self._query(state, 0.0).in_collision(q_end, ignore=near_ignore):
            raise _Fail("arm_plan", f"contact {k}: the arm retreat starts in collision")
        self._brake(k, state, roll, near_ignore)

        def segment() -> TrajectorySegment:
            label = f"retreat: {c.label}"
            return TrajectorySegment(
                "retreat", start, roll.n, label, arms=list(c.arms), object=c.object, contact=k
            )

        if state.co_held or np.allclose(goal[idx], state.joints[idx], atol=1e-6):
            if roll.n > start:
                roll.segments.append(segment())
            return 0
        j0 = state.joints.copy()
        # only the acting arms move, the base parked: the pairs they do not move were checked just now
        arms = frozenset(j for a in c.arms for j in robot.spec.arms[a].joints)
        # past the zone where the hands may touch what they let go of, they keep RETREAT_RELEASED_MARGIN_M
        # from it (penetration only left a finger's convex hull, what the checker collides, 3 mm in the box)
        query = self._query(
            state, RETREAT_RELEASED_MARGIN_M if near_ignore else 0.0, moving=arms, scene_margin_m=0.0
        )

        def valid(x: FloatArray) -> bool:
            jj = j0.copy()
            jj[idx] = x
            q = self._q(state.base, jj)
            return not query.in_collision(q, ignore=ignored(q))

        carried = robot.carried_joints(j0)
        if not valid(goal[idx]) and valid(carried[idx]):
            # parked close to furniture, the tucked arms (or what they hold) meet it: the carried posture
            # is the demo's own way through free space; the next navigation drives with it
            goal = carried
        res = plan_joint_path(
            j0[idx],
            goal[idx],
            robot.lower_limits[idx],
            robot.upper_limits[idx],
            valid,
            self._joint_path_cfg,
            via=[carried[idx]],  # up through the demo's free-space posture
        )
        if res.path is None:
            raise _Fail(
                "arm_plan",
                f"contact {k}: arm retreat to the navigation posture failed "
                f"({res.reason}, {res.checks} checks)",
                self._budget_spent(res),
            )
        samples = time_parameterize(res.path, self.v_max[idx], self.a_max[idx], self.source.fps)
        seq = np.repeat(j0[None], len(samples), axis=0)
        seq[:, idx] = samples
        touching = [set(ignored(self._q(state.base, jj))) for jj in seq[1:]]
        self._emit_many(roll, state, np.repeat(state.base[None], len(seq) - 1, axis=0), seq[1:], touching)
        state.joints = seq[-1].copy()
        roll.segments.append(segment())
        return len(res.path)

    def _brake(self, k: int, state: _State, roll: _Rollout, touching: frozenset[str] = frozenset()) -> None:
        """Bring the joints to rest after the replayed window, which may end with them moving (the demo's
        hand already leaving the contact), before the retreat starts from rest: along their last velocity
        ``v``, decelerating uniformly at no more than half the planner's acceleration limits (frames
        ``q + v (t - t^2 / 2T)``), so the junctions stay within the limits at any frame rate (a stop within
        one frame is a jump of ``|v| fps`` in acceleration: 3x larger at 30 fps than at 10). Every frame
        collision-checked (penetration only, as the retreat; ``touching`` excepted: the hands stay on what
        they just let go of); none when the stop fits in one frame."""
        if roll.n < 2:
            return
        fps = float(self.source.fps)
        q1 = np.asarray(roll.joints[-1], dtype=float)
        v = (q1 - np.asarray(roll.joints[-2], dtype=float)) * fps
        a = BRAKE_ACCEL_FRACTION * self.a_max
        if np.all(np.abs(v) * fps <= a):
            return
        n = math.ceil(float(np.max(np.abs(v) / a)) * fps)
        T = n / fps
        t = np.arange(1, n + 1) / fps
        frames = q1[None] + (t - t * t / (2.0 * T))[:, None] * v[None]
        lo, hi = self.robot.lower_limits, self.robot.upper_limits
        query = self._query(state, 0.0)
        for q in frames:
            if (
                np.any(q < lo)
                or np.any(q > hi)
                or query.in_collision(self._q(state.base, q), ignore=touching)
            ):
                raise _Fail("arm_plan", f"contact {k}: the arms cannot come to rest after the replay")
        self._emit_many(roll, state, np.repeat(state.base[None], n, axis=0), frames, [set(touching)] * n)
        state.joints = frames[-1].copy()

    def _backoff(self, c: SourceContact, state: _State, roll: _Rollout) -> float:
        """Back straight away from the furniture just worked at, when the robot (whole body, arms held,
        carried objects in hand) cannot turn in place where it stands but can after the shortest of
        :data:`BACKOFF_M`: turn-drive-turn navigation only drives forward, and parked at a table the arms
        sweep over it when it turns. Emits the reverse drive (rest to rest, trapezoidal at the base
        limits) as a ``retreat`` segment; returns the distance (0: it turns where it stands)."""
        sweep = self._sweep_query(state)
        joints = state.joints
        yaws = np.linspace(0.0, 2.0 * math.pi, BACKOFF_TURN_SAMPLES, endpoint=False)

        def turns(b: FloatArray) -> bool:
            return not any(sweep.in_collision(self._q((b[0], b[1], b[2] + a), joints)) for a in yaws)

        b0 = state.base.copy()
        if turns(b0):
            return 0.0
        back = -np.array([math.cos(b0[2]), math.sin(b0[2]), 0.0])
        done = 0.0
        for d in BACKOFF_M:
            steps = np.arange(done, d + 1e-9, BACKOFF_STEP_M)[1:]
            poses = b0[None] + steps[:, None] * back[None]
            if not self._grid_goal.free(poses[:, :2], self.radius).all() or any(
                sweep.in_collision(self._q(b, joints)) for b in poses
            ):
                return 0.0  # the way back is blocked: navigation plans from where it stands
            done = d
            if turns(b0 + d * back):
                cfg = self.cfg
                T = trapezoid_duration(d, cfg.base_v_max, cfg.base_a_max)
                t = np.arange(1, math.ceil(T * self.source.fps) + 1) / self.source.fps
                s = trapezoid_progress(t, d, cfg.base_v_max, cfg.base_a_max)
                base = b0[None] + (s * d)[:, None] * back[None]
                start = roll.n
                self._emit_many(roll, state, base, np.repeat(joints[None], len(base), axis=0))
                state.base = base[-1].copy()
                roll.segments.append(
                    TrajectorySegment("retreat", start, roll.n, f"back off: {c.label}", object=c.object)
                )
                return d
        return 0.0

    def _respin(
        self, base: FloatArray, waypoints: FloatArray, joints: FloatArray, p_obj: FloatArray, end_yaw: float
    ) -> tuple[FloatArray, int]:
        """Insert a yaw-only spin where line of sight is first lost: at the last waypoint reached before that
        step (where turn-drive-turn is at rest, so every limit still holds) the robot turns to face the
        object, and the rest of the route is retimed from the new heading. Kept only when it raises the
        visible ratio."""
        if not self.cfg.respin:
            return base, 0
        p_head, d_head = self._head_model(base, joints, p_obj)
        vis, _ = step_visibility(p_head, d_head, p_obj, self.vis_cfg, self.world.raycaster)
        i = first_lost_step(vis)
        if i is None or i >= len(base) - 2:
            return base, 0
        d_done = float(np.linalg.norm(np.diff(base[: i + 1, :2], axis=0), axis=1).sum())
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
        r = int(np.searchsorted(cum, d_done + 1e-9, side="right")) - 1  # last waypoint reached at step i
        w = waypoints[r]
        face = math.atan2(p_obj[1] - w[1], p_obj[0] - w[0])
        head = self._retime(waypoints[: r + 1] if r > 0 else np.array([w, w]), float(base[0, 2]), face)
        tail = self._retime(waypoints[r:], float(head[-1, 2]), end_yaw)
        new = np.vstack([head, tail[1:]])
        p2, d2 = self._head_model(new, joints, p_obj)
        vis2, _ = step_visibility(p2, d2, p_obj, self.vis_cfg, self.world.raycaster)
        if vis2.mean() <= vis.mean():
            return base, 0
        return new, 1

    def _retime(self, waypoints: FloatArray, start_yaw: float, end_yaw: float) -> FloatArray:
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
        )

    def _replay_ik_config(self, c: SourceContact) -> IKConfig:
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
            lift_gain=0.02 * 30.0 / self.source.fps,
            lift_max_step=0.1 / self.source.fps,  # rad per frame: ~0.1 rad/s, so it starts within 1 rad/s^2
            min_iters=1,
        )

    def _meets(self, q: FloatArray, targets: dict[str, FloatArray], cfg: IKConfig) -> bool:
        for a, T in targets.items():
            dp, dr = pose_error(ee_pose(self.robot, self.data, q, a), T)
            if float(dp) > cfg.pos_tol_m * 2 or float(dr) > cfg.rot_tol_rad * 2:
                return False
        return True

    def _replay_joints(
        self,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        base: FloatArray,
        q_start: FloatArray,
        query: CollisionQuery,
    ) -> tuple[FloatArray, float, float]:
        """Per-frame IK tracking of ``Delta T_W^E,src(i)`` from ``q_start`` (base fixed), the head on the
        object (:meth:`_gaze`), every frame collision-checked (the segment's objects excepted). Returns the
        joints (N, J) and the worst position (m) and rotation (rad) errors; raises :class:`_Fail` on an IK
        miss or a collision."""
        robot = self.robot
        ik_cfg = self._replay_ik_config(c)
        gaze = self._gaze(k, delta)
        ignore = frozenset({c.object, *c.carried_in})
        q = self._q(base, q_start[BASE_NQ:])
        worst_p = worst_r = 0.0
        head = robot.spec.head_camera
        s0, s1 = self.windows[k]
        out = np.empty((s1 - s0, robot.n_joints))
        for i in range(s0, s1):
            targets = {a: delta @ c.T_world_ee[a][i] for a in c.arms}
            if i == s0 and self._meets(q, targets, ik_cfg):
                # the approach ends at this posture: the first replayed frame is exactly it (no jump)
                out[0] = q[BASE_NQ:]
                continue
            res = solve_ik(robot, self.data, targets, q, ik_cfg)
            if not res.success:
                res = solve_ik_multiseed(
                    robot,
                    self.data,
                    targets,
                    [q],
                    replace(self.cfg.ik, use_torso=False),
                    np.random.default_rng(i),
                )
            if not res.success:
                raise _Fail(
                    "replay_ik", f"contact {k} frame {i}: replay IK error {res.worst_pos_err_m * 1000:.1f} mm"
                )
            q = look_at(robot, self.data, res.q, head, gaze[i - s0])
            if query.in_collision(q, ignore=ignore):
                raise _Fail(
                    "collision",
                    f"contact {k} frame {i}: the replayed posture collides: "
                    f"{query.colliding_pairs(q, ignore=ignore)[:2]}",
                )
            for a in c.arms:
                dp, dr = pose_error(ee_pose(robot, self.data, q, a), targets[a])
                worst_p, worst_r = max(worst_p, float(dp)), max(worst_r, float(dr))
            out[i - s0] = q[BASE_NQ:]
        self._check_replay_limits(k, s0, out)
        return out, worst_p, worst_r

    def _gaze(self, k: int, delta: FloatArray) -> FloatArray:
        """(N, 3) world points the head looks at over contact ``k``'s replayed frames, its target relocated
        by ``delta``: the tracked centre smoothed over ``GAZE_SMOOTHING_S``."""
        s0, s1 = self.windows[k]
        g = self._gaze_src[k][s0:s1]
        return np.asarray(g @ delta[:3, :3].T + delta[:3, 3])

    def _check_replay_limits(self, k: int, s0: int, joints: FloatArray) -> None:
        """The replayed joints (N, J) must keep the limits the independent checker holds every trajectory to
        (:class:`~services.planning.checker.CheckConfig`: the registry's velocity limits, and its acceleration
        limit or ``CONTACT_ACCEL_FACTOR`` x the demo's own peak over this contact, whichever is higher, both
        with the checker's tolerance), at the demo's rate, over the replay's own frames. A tracking IK that
        switched branches fails here, not in the checker after the whole trajectory was built. The junctions
        with the approach and the retreat are left to the checker: assuming rest there rejected trajectories
        the checker accepts."""
        fps = float(self.source.fps)
        check = CheckConfig()
        vel = np.diff(joints, axis=0) * fps
        acc = np.diff(joints, n=2, axis=0) * fps * fps
        src = np.asarray(self.source.contacts[k].joints, dtype=float)[s0 : s0 + len(joints)]
        peak = float(np.abs(np.diff(src, 2, axis=0)).max()) * fps * fps if len(src) >= 3 else 0.0
        v_lim = self.robot.velocity_limits * check.velocity_tol
        a_lim = check.acceleration_tol * max(
            self.robot.spec.joint_acceleration_limit, CONTACT_ACCEL_FACTOR * peak
        )
        bad_v = np.abs(vel) > v_lim
        bad_a = np.abs(acc) > a_lim
        if bad_v.any() or bad_a.any():
            kind, bad, value, lim = (
                ("velocity", bad_v, vel, v_lim) if bad_v.any() else ("acceleration", bad_a, acc, a_lim)
            )
            i, j = np.argwhere(bad)[0]
            limit = float(np.broadcast_to(lim, bad.shape[1:])[j])
            raise _Fail(
                "replay_limits",
                f"contact {k} frame {s0 + int(i) + (1 if kind == 'acceleration' else 0)}: joint "
                f"{self.robot.joint_names[j]} {kind} "
                f"{abs(float(value[i, j])):.2f} > {limit:.2f}",
            )

    def _replay(
        self,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        state: _State,
        roll: _Rollout,
        replayed: tuple[FloatArray, float, float],
    ) -> dict[str, Any]:
        """Emit the contact segment: the per-frame joints from :meth:`_replay_joints`, the gripper
        closures, the replayed object motion, carried, released and falling objects."""
        robot = self.robot
        joint_seq, worst_p, worst_r = replayed
        obj_track = delta @ c.T_world_obj
        start = roll.n
        released_at = c.released
        carried = dict(state.carried)
        falling: dict[str, tuple[FloatArray, float, float]] = {}  # obj -> (T at release, rest drop, t0)
        q = self._q(state.base, state.joints)
        s0, s1 = self.windows[k]
        for i in range(s0, s1):
            q = self._q(state.base, joint_seq[i - s0])
            joints = joint_seq[i - s0].copy()
            grippers = dict(state.grippers)
            for a in c.gripper:
                if a in c.arms and a in grippers:
                    grippers[a] = float(c.gripper[a][i])
            objects = dict(state.objects)
            contact_now = {c.object, *carried}
            objects[c.object] = obj_track[i]
            for o, (arm, T_ee_obj) in list(carried.items()):
                if o in released_at and i >= released_at[o]:
                    del carried[o]
                    if o != c.object:
                        T_rel = ee_pose(robot, self.data, q, arm) @ T_ee_obj
                        falling[o] = (T_rel, self._drop_height(o, T_rel, objects), i)
                    continue
                # in the hand until released, the target too: its track would jump from the hand by the
                # track's error where the replay takes over from the planned motion carrying it
                objects[o] = ee_pose(robot, self.data, q, arm) @ T_ee_obj
            for o, (T_rel, drop, i0) in falling.items():
                dt = (i - i0) / self.source.fps
                fall = min(0.5 * GRAVITY * dt * dt, drop)
                T = T_rel.copy()
                T[2, 3] -= fall
                objects[o] = T
                contact_now.add(o)
            self._emit(roll, state.base, joints, grippers, objects, contact_now)
            state.joints, state.grippers, state.objects = joints, grippers, objects
        state.carried, state.co_held = {}, {}
        for o, arm in c.carried_out.items():
            T_ee = ee_pose(robot, self.data, q, arm)
            state.carried[o] = (arm, invert(T_ee) @ state.objects[o])
        if c.two_handed_out:
            others = [a for a in c.holding_arms(c.n_frames - 1) if a != c.carried_out[c.object]]
            state.co_held[c.object] = {
                a: invert(ee_pose(robot, self.data, q, a)) @ state.objects[c.object] for a in others
            }
        roll.segments.append(
            TrajectorySegment(
                "contact",
                start,
                roll.n,
                c.label,
                arms=list(c.arms),
                object=c.object,
                contact=k,
                T_delta=np.round(delta, 9).tolist(),
                source_start=s0,
            )
        )
        return {
            "label": c.label,
            "replay_max_pos_err_mm": round(worst_p * 1000, 3),
            "replay_max_rot_err_deg": round(math.degrees(worst_r), 3),
            "frames": s1 - s0,
            "source_window": [s0, s1],
        }

    def _drop_height(self, name: str, T_world_obj: FloatArray, objects: dict[str, FloatArray]) -> float:
        """How far a released object falls: from its lowest point straight down to the scene or an object."""
        bottom = T_world_obj[2, 3] + self.bottom[name]
        origin = np.array([[T_world_obj[0, 3], T_world_obj[1, 3], bottom - 1e-3]])
        down = np.array([[0.0, 0.0, -1.0]])
        best = max(bottom, 0.0)  # the floor at z = 0 at worst
        meshes = [self.world.mesh] + [
            self.source.objects[o].mesh.copy().apply_transform(T) for o, T in objects.items() if o != name
        ]
        for m in meshes:
            loc, _, _ = m.ray.intersects_location(origin, down, multiple_hits=False)
            if len(loc):
                best = min(best, bottom - float(loc[0][2]))
        return max(best, 0.0)

    # ---- Corrective State Expansion hooks (the sampling and acceptance live in services/expansion) -----
    def _navigation_joints(
        self,
        k: int,
        base: FloatArray,
        p_obj: FloatArray,
        state: _State,
        offsets: FloatArray | None,
    ) -> FloatArray:
        """Joints (N, J) along the navigation ``base`` (N, 3): ``state.joints`` plus ``offsets`` (N, J, the
        arm drift; None: none), the head looking at ``p_obj``, every frame checked as the driving sweep
        (:meth:`_sweep_query` of ``state``'s objects)."""
        joints0 = state.joints
        sweep = self._sweep_query(state)
        nav_joints = []
        joints = joints0.copy()
        head = self.robot.spec.head_camera
        # arms held, only the head turns: of the self pairs only the head's can change (all are checked on
        # the first frame); the robot against the world is checked in full on every frame where the grid
        # does not clear it: every disc of the driving body, the head's at any pan and tilt, clears the
        # obstacle band by the sweep's margin plus a cell's diagonal (as the candidate sweeps do)
        world_only = self._query(state, SWEEP_MARGIN_M, self_collision=False)
        head_joints = frozenset(self.robot.spec.head)
        if offsets is None:
            grid = self._grid_with_objects(state)  # where they stand now (an expansion may move one)
            discs = self._drive_discs(state, turning=tuple(self.robot.spec.head))
            clear = poses_clear(grid, discs, base, sweep_clear_slack(grid))

        def collides(q: FloatArray, i: int) -> bool:
            if offsets is not None:
                return sweep.in_collision(q)
            moving = head_joints if i > 0 else None
            return (not clear[i] and world_only.in_collision(q)) or self.world.collision.self_collides(
                q, moving
            )

        for i, b in enumerate(base):
            if offsets is None:
                q = look_at(self.robot, self.data, self._q(b, joints), head, p_obj)
                joints = q[BASE_NQ:]
            else:
                q = look_at(self.robot, self.data, self._q(b, joints + offsets[i]), head, p_obj)
                head_now = q[BASE_NQ:][self._head_idx]
                joints = joints0.copy()
                joints[self._head_idx] = (
                    head_now  # the head carries on from frame to frame; the drift does not
                )
            if collides(q, i):
                raise _Fail(
                    "collision",
                    f"contact {k}: the navigation sweep collides at base {np.round(b, 2)}: "
                    f"{sweep.colliding_pairs(q)[:2]}",
                )
            nav_joints.append(q[BASE_NQ:].copy())
        return np.asarray(nav_joints)

    def _arm_drift(self, n_frames: int, joints: FloatArray) -> ArmDrift | None:
        """A drawn arm drift over a navigation of ``n_frames`` from the carried ``joints``, or None."""
        cse = self._cse
        if cse is None or cse.cfg.arm_drift is None or not cse.draw(ARM_DRIFT):
            return None
        return self._draw_drift(n_frames, joints)

    def _draw_drift(self, n_frames: int, joints: FloatArray) -> ArmDrift | None:
        """One arm drift sample (:meth:`_arm_drift`, already drawn), or None for a short navigation."""
        cse = self._cse
        assert cse is not None and cse.cfg.arm_drift is not None
        drift = arm_drift_offsets(
            cse.cfg.arm_drift, cse.rng, self.robot, joints, n_frames, self.source.fps, self.v_max, self.a_max
        )
        if drift is None:
            cse.reject(ARM_DRIFT, "short_navigation")
        return drift

    def _cycloid_approach(
        self, k: int, c: SourceContact, base: FloatArray, goal_row: FloatArray, free: Any
    ) -> CycloidApproach | None:
        """A drawn cone-cycloid end of contact ``k``'s approach into ``goal_row`` (the replay's first
        posture), every frame passing ``free(q)``, or None."""
        cse = self._cse
        if cse is None or cse.cfg.approach_cycloid is None or not cse.draw(APPROACH_CYCLOID):
            return None
        ccfg = cse.cfg.approach_cycloid
        # converged far below the acceptance tolerances: at 30 fps a millimetre of IK residual noise
        # between neighbouring frames is already rad/s^2 of joint acceleration
        ik = IKConfig(
            max_iters=100,
            pos_tol_m=1e-5,
            rot_tol_rad=1e-4,
            use_torso=False,  # as in the replay: the torso holds the height the start IK chose
            use_base=False,
            n_random_seeds=0,
        )
        cyc, rejected = cycloid_approach(
            self.robot,
            self.data,
            ccfg,
            cse.rng,
            b_world=base,
            joints_goal=goal_row,
            arms=list(c.arms),
            fps=self.source.fps,
            v_max=self.v_max,
            a_max=self.a_max,
            ik=ik,
            frame_free=free,
        )
        cse.reject(APPROACH_CYCLOID, rejected)
        if cyc is None:
            cse.reject(APPROACH_CYCLOID, "no_candidate")
        return cyc

    def _static_target(self, k: int, c: SourceContact, state: _State) -> bool:
        """Whether contact ``k``'s target has stood still since frame 0 (never touched, carried or a target
        before), so moving it means it always stood at the new pose."""
        earlier = self.source.contacts[:k]
        return (
            c.object not in c.carried_in
            and c.object not in state.carried
            and all(e.object != c.object and c.object not in e.carried_out for e in earlier)
        )

    def _history_free(self, name: str, T_world_obj: FloatArray, roll: _Rollout) -> bool:
        """Whether every frame emitted so far keeps the robot off object ``name`` moved to ``T_world_obj``
        (those frames passed their own checks, which this query's scene and self pairs repeat)."""
        if roll.n == 0:
            return True
        query = self.world.collision.query({name: (self.bodies[name], T_world_obj)}, {}, margins=(0.0, 0.0))
        return not any(query.in_collision(self._q(b, j)) for b, j in zip(roll.base, roll.joints, strict=True))

    def _object_pose_cause(self, name: str, T_world_obj: FloatArray) -> str | None:
        if self._object_check is None:
            self._object_check = ObjectPoseCheck(
                self.world.mesh, {n: o.mesh for n, o in self.source.objects.items()}
            )
        return self._object_check.cause(name, T_world_obj)

    def _expand_candidate(
        self,
        k: int,
        c: SourceContact,
        cand: dict[str, Any],
        state: _State,
        roll: _Rollout,
        replay_query: CollisionQuery,
    ) -> dict[str, Any] | None:
        """Contact ``k``'s feasible candidate with the drawn navigation start cone and Object State
        Expansion applied and re-validated, or None when neither was drawn or accepted. The target moves
        (co-rotated, perturbed), so both need it static since frame 0."""
        cse = self._cse
        assert cse is not None
        want_nav = cse.cfg.nav_start_cone is not None and cse.draw(NAV_START_CONE)
        want_obj = cse.cfg.object_state is not None and cse.draw(OBJECT_STATE)
        if not (want_nav or want_obj):
            return None
        if not self._static_target(k, c, state):
            for kind, want in ((NAV_START_CONE, want_nav), (OBJECT_STATE, want_obj)):
                if want:
                    cse.reject(kind, "target_not_static")
            return None
        out = dict(cand, cse_events=[])
        if want_nav:
            out = self._nav_start_cone(k, c, out, state, roll, replay_query) or out
        if want_obj:
            out = self._object_state(k, c, out, roll, replay_query) or out
        return out if out["cse_events"] else None

    def _revalidate(
        self,
        k: int,
        c: SourceContact,
        cand: dict[str, Any],
        Delta: FloatArray,
        base_goal: FloatArray,
        q_seed: FloatArray,
        roll: _Rollout,
        replay_query: CollisionQuery,
    ) -> tuple[dict[str, Any] | None, str]:
        """``cand`` with its contact moved by the world-frame ``Delta`` (object, replay targets) and parked at
        ``base_goal``, its start posture ``q_seed`` re-aimed at the object, the replay re-run at the new pose
        (IK and collision on every frame) and the moved object checked against what was emitted before.
        Returns the candidate, or None and the cause."""
        delta = Delta @ cand["delta"]
        T_rest = delta @ c.T_world_obj[0]
        contact_ignore = frozenset({c.object, *c.carried_in})
        q_goal = look_at(
            self.robot,
            self.data,
            self._q(base_goal, q_seed[BASE_NQ:]),
            self.robot.spec.head_camera,
            self._gaze(k, delta)[0],
        )
        if replay_query.in_collision(q_goal, ignore=contact_ignore):
            return None, "collision"
        try:
            replayed = self._replay_joints(k, c, delta, base_goal, q_goal, replay_query)
        except _Fail:
            return None, "replay"
        if not self._history_free(c.object, T_rest, roll):
            return None, "history"
        return dict(
            cand, delta=delta, base_goal=base_goal, q_ik=q_goal, replayed=replayed, moved=(c.object, T_rest)
        ), ""

    def _nav_start_cone(
        self,
        k: int,
        c: SourceContact,
        cand: dict[str, Any],
        state: _State,
        roll: _Rollout,
        replay_query: CollisionQuery,
    ) -> dict[str, Any] | None:
        """Navigation start cone + co-rotation (Robot State Expansion) of a candidate, re-validated."""
        cse = self._cse
        assert cse is not None and cse.cfg.nav_start_cone is not None
        T_rest = cand["delta"] @ c.T_world_obj[0]
        p_o = T_rest[:3, 3]
        grid = self._grid_goal  # the cone's straight drive ends next to the target
        name = c.object

        def rotated_state(dpsi: float) -> _State:
            s = _copy_state(state)
            s.objects[name] = rotate_about(T_rest, p_o, dpsi)
            return s

        def route(p_s: FloatArray, yaw: float) -> FloatArray | None:
            return next(iter(self._base_paths(state, np.array([p_s[0], p_s[1], yaw]))), None)

        def path_free(path: FloatArray, dpsi: float) -> bool:
            if self._object_pose_cause(name, rotate_about(T_rest, p_o, dpsi)) is not None:
                return False
            sweep = self._sweep_query(rotated_state(dpsi))
            return not any(sweep.in_collision(self._q(b, state.joints)) for b in path)

        head_cam = camera_pose(
            self.robot, self.data, self._q((0.0, 0.0, 0.0), state.joints), self.robot.spec.head_camera
        )
        lim = (self.robot.lower_limits, self.robot.upper_limits)
        pan = 0.0 if self.pan_index is None else max(abs(float(b[self.pan_index])) for b in lim)
        head = HeadModel.from_camera(head_cam, self._head_hfov_rad, pan)
        start, rejected = expand_nav_start(
            cse.cfg.nav_start_cone,
            cse.rng,
            b_world_end=np.asarray(cand["base_goal"], dtype=float),
            p_world_obj=p_o,
            head=head,
            route=None if roll.n == 0 else route,
            yaw_current=float(state.base[2]),
            retime=self._retime,
            drive_free=lambda a, b: grid.segment_free(a, b, self.radius),
            path_free=path_free,
            ray_clear=lambda p_head, p_obj: not bool(self.world.raycaster.blocked(p_head[None], p_obj)[0]),
        )
        cse.reject(NAV_START_CONE, rejected)
        if start is None:
            cse.reject(NAV_START_CONE, "no_candidate")
            return None
        Rz = rotate_about(np.eye(4), p_o, start.dpsi)
        q_seed = cand["q_ik"]
        out, cause = self._revalidate(k, c, cand, Rz, start.b_world_end, q_seed, roll, replay_query)
        if out is None:
            cse.reject(NAV_START_CONE, cause)
            return None
        p_vis, d_vis = self._head_model(
            start.base_path, state.joints, (out["delta"] @ c.T_world_obj[self.windows[k][0]])[:3, 3]
        )
        out.update(
            base_path=start.base_path,
            waypoints=start.waypoints,
            vis=visibility_cost(start.base_path, p_vis, d_vis, p_o, self.vis_cfg, self.world.raycaster),
            respin=False,
        )
        out["cse_events"] = [*cand["cse_events"], start.event(k, out["moved"][1], roll.n > 0)]
        return out

    def _object_state(
        self, k: int, c: SourceContact, cand: dict[str, Any], roll: _Rollout, replay_query: CollisionQuery
    ) -> dict[str, Any] | None:
        """Object State Expansion of a candidate (base parked at its goal), re-validated."""
        cse = self._cse
        assert cse is not None and cse.cfg.object_state is not None
        ocfg = cse.cfg.object_state
        s0, s1 = self.windows[k]
        T_rest = cand["delta"] @ c.T_world_obj[0]
        base_goal = np.asarray(cand["base_goal"], dtype=float)
        contact_ignore = frozenset({c.object, *c.carried_in})
        sample, rejected = expand_object_state(
            self.robot,
            self.data,
            ocfg,
            cse.rng,
            T_world_base=base_matrix(base_goal),
            p_world_pivot=group_pivot(T_rest),
            q_seed=cand["q_ik"],
            T_world_ee_window={a: cand["delta"] @ c.T_world_ee[a][s0:s1] for a in c.arms},
            ik=self.cfg.ik,
            replay_ik=replace(self.cfg.ik, use_torso=False),
            configuration_free=lambda q: not replay_query.in_collision(q, ignore=contact_ignore),
            object_ok=lambda D: self._object_pose_cause(c.object, D @ T_rest),
        )
        cse.reject(OBJECT_STATE, rejected)
        if sample is None:
            cse.reject(OBJECT_STATE, "no_candidate")
            return None
        out, cause = self._revalidate(k, c, cand, sample.Delta_world, base_goal, sample.q, roll, replay_query)
        if out is None:
            cse.reject(OBJECT_STATE, cause)
            return None
        event = sample.event(k, ocfg.frame, base_matrix(base_goal), T_rest)
        out["cse_events"] = [*cand["cse_events"], event]
        return out

    # ---- frames -------------------------------------------------------------------------------------
    def _emit_many(
        self,
        roll: _Rollout,
        state: _State,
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
                    q = self._q(b, j)
                objects[o] = ee_pose(self.robot, self.data, q, arm) @ T_ee_obj
            extra = touching[n] if touching is not None else set()
            self._emit(roll, b, j, state.grippers, objects, set(state.carried) | extra)
        if len(base):
            for o in state.carried:
                state.objects[o] = roll.objects[o][-1]

    def _emit(
        self,
        roll: _Rollout,
        base: FloatArray,
        joints: FloatArray,
        grippers: dict[str, float],
        objects: dict[str, FloatArray],
        contact: set[str],
    ) -> None:
        roll.base.append(np.asarray(base, dtype=float).copy())
        roll.joints.append(np.asarray(joints, dtype=float).copy())
        for a in roll.grippers:
            roll.grippers[a].append(float(grippers.get(a, 0.0)))
        for n in roll.objects:
            roll.objects[n].append(np.asarray(objects[n]).copy())
            roll.contact[n].append(n in contact)

    def _smooth_head(self, joints: FloatArray) -> FloatArray:
        """The head joints (looking at each frame's target, which jumps between segments) tracked within
        their velocity and acceleration limits: at every step the fastest speed from which the head can
        still stop at the target, changed by at most the acceleration limit."""
        idx = self.robot.joint_indices(self.robot.spec.head)
        if not idx or len(joints) < 2:
            return joints
        dt = 1.0 / self.source.fps
        v_max = 0.9 * self.robot.velocity_limits[idx]
        a_max = 0.9 * self.a_max[idx]
        out = joints.copy()
        v = np.zeros(len(idx))
        lo, hi = self.robot.lower_limits[idx], self.robot.upper_limits[idx]
        for i in range(1, len(joints)):
            # targets kept off the limits, so braking toward them never runs into a limit at speed
            err = (
                np.clip(joints[i, idx], lo + HEAD_LIMIT_MARGIN_RAD, hi - HEAD_LIMIT_MARGIN_RAD)
                - out[i - 1, idx]
            )
            reach = np.minimum(np.sqrt(2.0 * a_max * np.abs(err)), np.abs(err) / dt)  # no overshoot
            v_stop = np.sign(err) * np.minimum(v_max, reach)
            v = np.clip(v_stop, v - a_max * dt, v + a_max * dt)
            # braking envelope: never faster toward a joint limit than the head can still stop before it
            room_hi = np.maximum(hi - out[i - 1, idx], 0.0)
            room_lo = np.maximum(out[i - 1, idx] - lo, 0.0)
            v = np.clip(v, -np.sqrt(2.0 * 0.8 * a_max * room_lo), np.sqrt(2.0 * 0.8 * a_max * room_hi))
            out[i, idx] = np.clip(out[i - 1, idx] + v * dt, lo, hi)
            v = (out[i, idx] - out[i - 1, idx]) / dt  # what was actually moved (zero against a limit)
        return out

    def _cameras(self, base: FloatArray, joints: FloatArray) -> dict[str, FloatArray]:
        out = {name: np.empty((len(base), 4, 4)) for name in self.robot.spec.cameras}
        for i, (b, j) in enumerate(zip(base, joints, strict=True)):
            q = self._q(b, j)
            for n, name in enumerate(out):
                out[name][i] = camera_pose(self.robot, self.data, q if n == 0 else None, name)
        return out


def _copy_state(s: _State) -> _State:
    return _State(
        s.base.copy(), s.joints.copy(), dict(s.grippers), dict(s.objects), dict(s.carried), dict(s.co_held)
    )


def _truncate(roll: _Rollout, n: int) -> None:
    del roll.base[n:], roll.joints[n:]
    for v in roll.grippers.values():
        del v[n:]
    for o in roll.objects.values():
        del o[n:]
    for cc in roll.contact.values():
        del cc[n:]
    roll.segments = [s for s in roll.segments if s.end <= n]


def _rounded(d: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 4) for k, v in d.items()}
