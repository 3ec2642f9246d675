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
Failures are returned as :class:`~services.planning.trajectory.PlanFailure` with the cause of the last
candidate that got furthest.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.planning.arm_path import JointPathConfig, plan_joint_path, time_parameterize
from services.planning.base_candidates import BaseCandidateConfig, base_candidates, object_relative_base
from services.planning.base_path import BasePathConfig, plan_base_path, retime_base_path
from services.planning.collision_world import CollisionConfig, CollisionQuery, CollisionWorld
from services.planning.occupancy import OccupancyGrid2D, occupancy_from_mesh, with_known_floor
from services.planning.source_task import SourceContact, SourceTask
from services.planning.trajectory import PlanFailure, Trajectory, TrajectorySegment
from services.planning.transforms import invert, pose_error, rot_z, wrap_angle
from services.planning.visibility import (
    OcclusionRaycaster,
    VisibilityConfig,
    VisibilityWeights,
    first_lost_step,
    select_candidate,
    step_visibility,
    visibility_cost,
)
from services.robots.ik import IKConfig, look_at, solve_ik, solve_ik_multiseed
from services.robots.kinematics import camera_pose, ee_pose
from services.robots.model import BASE_NQ, FloatArray, Robot
from services.scenes.mesh_collision import MeshBody

GRAVITY = 9.81
FINAL_APPROACH_M = 0.6


@dataclass(frozen=True)
class PlannerConfig:
    policy: str = "min_cost"  # "min_cost" | "first_feasible"
    candidates: BaseCandidateConfig = BaseCandidateConfig()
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
    joint_path: JointPathConfig = JointPathConfig()
    base_v_max: float = 0.5
    base_w_max: float = math.radians(45.0)
    base_a_max: float = 0.5
    base_alpha_max: float = math.radians(90.0)
    arm_velocity_scale: float = 0.5
    arm_acceleration: float = 2.0
    symmetric_yaw_variants: int = 4
    collision: CollisionConfig = CollisionConfig()
    commit_tries: int = 4  # feasible candidates tried in cost order before the segment fails
    grid_resolution_m: float = 0.05
    pause_s: float = 0.3  # still frames between phases (the robot settles, like an operator)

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


def build_planning_world(
    world_id: str,
    mesh: trimesh.Trimesh,
    robot: Robot,
    cfg: PlannerConfig = PlannerConfig(),
    driven_base: FloatArray | None = None,
    driven_radius_m: float = 0.0,
) -> PlanningWorld:
    """Occupancy grid, collision tiles and ray caster of a world's scene mesh (world frame, z up).

    ``driven_base`` (N, 3): base poses the demo's robot drove through (source world): the floor under a
    disc of ``driven_radius_m`` around each is known to be floor, though no camera saw it (the robot
    hid it)."""
    grid = occupancy_from_mesh(mesh.vertices, mesh.faces, resolution_m=cfg.grid_resolution_m)
    if driven_base is not None and len(driven_base):
        grid = with_known_floor(grid, np.asarray(driven_base)[:, :2], driven_radius_m)
    return PlanningWorld(
        world_id, mesh, grid, CollisionWorld(robot, mesh, cfg.collision), OcclusionRaycaster(mesh)
    )


def base_radius(robot: Robot) -> float:
    return float(np.max(np.linalg.norm(np.asarray(robot.spec.base.footprint), axis=1)))


def swept_radius(robot: Robot, data: Any, joints: FloatArray, margin_m: float = 0.05) -> float:
    """Radius (m) of the disc about the base origin that the whole robot stays in while it turns in place
    with ``joints`` held: the farthest point of its collision geometry's origins from the base z axis
    (frames without geometry, like virtual sensor frames, do not count) plus ``margin_m``, at least the
    footprint's radius."""
    import pinocchio as pin

    gd = pin.GeometryData(robot.collision_model)
    pin.updateGeometryPlacements(
        robot.model, data, robot.collision_model, gd, robot.q((0.0, 0.0, 0.0), joints)
    )
    r = max(float(np.hypot(*g.translation[:2])) for g in gd.oMg)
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


class _Fail(Exception):
    def __init__(self, cause: str, detail: str):
        super().__init__(detail)
        self.cause = cause
        self.detail = detail


class TrajectoryPlanner:
    """Plans trajectories of one robot in one world for one source task (holds per-worker scratch)."""

    def __init__(
        self, robot: Robot, world: PlanningWorld, source: SourceTask, cfg: PlannerConfig = PlannerConfig()
    ):
        self.robot = robot
        self.world = world
        self.source = source
        self.cfg = cfg
        self.data = robot.new_data()
        self.bodies = {n: MeshBody.from_trimesh(o.mesh) for n, o in source.objects.items()}
        self.radius = base_radius(robot)
        head = robot.camera(robot.spec.head_camera)
        self.vis_cfg = VisibilityConfig.from_camera(
            head.hfov_deg, cfg.fov_margin_deg, cfg.facing_cos_min, cfg.occlusion, cfg.weights
        )
        self.same_robot = robot.id == source.robot_id
        self.v_max = robot.velocity_limits * cfg.arm_velocity_scale
        self.a_max = np.full(robot.n_joints, min(cfg.arm_acceleration, robot.spec.joint_acceleration_limit))
        pan = robot.spec.head[0] if robot.spec.head else None
        self.pan_index = robot.joint_index(pan) if pan else None
        self.bottom = {n: float(o.mesh.vertices[:, 2].min()) for n, o in source.objects.items()}

    # ---- public -----------------------------------------------------------------------------------
    def plan(
        self, placement: dict[int, FloatArray], start_base: FloatArray, seed: int
    ) -> Trajectory | PlanFailure:
        """One trajectory: ``placement[k]`` is the new ``T_world_obj`` of contact ``k``'s target object at
        its reference frame; the robot starts at ``start_base`` in the carried posture."""
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        src = self.source
        missing = [a for c in src.contacts for a in c.arms if a not in self.robot.spec.arms]
        if missing:
            return PlanFailure(
                "ik", f"robot {self.robot.id} has no arm(s) {sorted(set(missing))} the task uses"
            )
        deltas = {k: placement[k] @ invert(c.T_world_obj_ref) for k, c in enumerate(src.contacts)}
        state = _State(
            base=np.asarray(start_base, dtype=float),
            joints=self.robot.carried_joints(),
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
        traj = Trajectory(
            robot_id=self.robot.id,
            world=self.world.world_id,
            fps=src.fps,
            seed=seed,
            joint_names=list(self.robot.joint_names),
            base=np.asarray(roll.base),
            joints=np.asarray(roll.joints),
            grippers={a: np.asarray(g) for a, g in roll.grippers.items()},
            objects={n: np.asarray(T) for n, T in roll.objects.items()},
            object_contact={n: np.asarray(c, dtype=bool) for n, c in roll.contact.items()},
            cameras=self._cameras(np.asarray(roll.base), np.asarray(roll.joints)),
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

    def _query(self, state: _State, exclude: set[str]) -> CollisionQuery:
        placed = {
            n: (self.bodies[n], T)
            for n, T in state.objects.items()
            if n not in state.carried and n not in exclude
        }
        carried = {n: (arm, self.bodies[n], T) for n, (arm, T) in state.carried.items() if n not in exclude}
        return self.world.collision.query(placed, carried)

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
        p_obj = (delta @ c.T_world_obj[0])[:3, 3]
        variants = [delta]
        if self.source.objects[c.object].symmetric and cfg.symmetric_yaw_variants > 1 and not c.carried_in:
            for j in range(1, cfg.symmetric_yaw_variants):
                R = np.eye(4)
                R[:3, :3] = rot_z(2 * math.pi * j / cfg.symmetric_yaw_variants)
                about = np.eye(4)
                about[:3, 3] = p_obj
                variants.append(about @ R @ invert(about) @ delta)
        # everything that is not in the hand and not this segment's object is an obstacle for the nav IK
        nav_query = self._query(state, exclude=set())
        contact_ignore = frozenset({c.object, *c.carried_in})
        feasible: list[tuple[float, dict[str, Any]]] = []
        tried: dict[str, int] = {"footprint": 0, "ik": 0, "nav_plan": 0, "visibility": 0}
        n_cand = 0
        for vi, dv in enumerate(variants):
            T_obj0 = dv @ c.T_world_obj[0]
            ref = object_relative_base(c.T_world_obj[0], c.base[0], T_obj0)
            cands = base_candidates(p_obj[:2], ref, cfg.candidates)
            ok = self.world.grid.free(cands[:, :2], self.radius)
            tried["footprint"] += int((~ok).sum())
            for cand in cands[ok]:
                n_cand += 1
                targets = {a: dv @ c.T_world_ee[a][0] for a in c.arms}
                ik = self._solve_start(cand, targets, c, state, rng)
                if ik is None or nav_query.in_collision(ik, ignore=contact_ignore):
                    tried["ik"] += 1
                    continue
                path = self._base_path(state, cand)
                if path.waypoints is None:
                    tried["nav_plan"] += 1
                    continue
                base = retime_base_path(
                    path.waypoints,
                    float(state.base[2]),
                    float(cand[2]),
                    self.source.fps,
                    cfg.base_v_max,
                    cfg.base_w_max,
                    cfg.base_a_max,
                    cfg.base_alpha_max,
                )
                p_head, d_head = self._head_model(base, state.joints, p_obj)
                vc = visibility_cost(base, p_head, d_head, p_obj, self.vis_cfg, self.world.raycaster)
                if cfg.visibility_gate and vc.rho_vis < 1.0:
                    tried["visibility"] += 1
                    continue
                feasible.append(
                    (
                        vc.cost,
                        {
                            "variant": vi,
                            "delta": dv,
                            "base_goal": cand,
                            "q_ik": ik,
                            "base_path": base,
                            "waypoints": path.waypoints,
                            "vis": vc,
                        },
                    )
                )
                if cfg.policy == "first_feasible":
                    break
            if feasible and cfg.policy == "first_feasible":
                break
        timings[f"contact{k}_candidates"] = time.perf_counter() - t
        if not feasible:
            cause = (
                "no_base_pose"
                if n_cand == 0
                else max(("ik", "nav_plan", "visibility"), key=lambda s: tried[s])
            )
            raise _Fail(cause, f"contact {k} ({c.label}): no feasible base candidate of {n_cand} ({tried})")
        first = select_candidate([f[0] for f in feasible], cfg.policy)  # type: ignore[arg-type]
        order = [0 if first is None else first]
        order += [int(i) for i in np.argsort([f[0] for f in feasible], kind="stable") if i not in order]
        last: _Fail | None = None
        for i in order[: cfg.commit_tries]:
            cand = feasible[int(i)][1]
            mark = roll.n
            saved = _copy_state(state)
            try:
                return self._commit(k, c, cand, state, roll, timings)
            except _Fail as f:
                last = f
                _truncate(roll, mark)
                state.base, state.joints, state.grippers = saved.base, saved.joints, saved.grippers
                state.objects, state.carried = saved.objects, saved.carried
        assert last is not None
        raise last

    def _base_path(self, state: _State, cand: FloatArray) -> Any:
        """RRT-Connect for a disc as large as the robot's sweep (arms held), to a point ``FINAL_APPROACH_M``
        before the goal on its heading, then straight in (the footprint alone must clear that last leg,
        which the whole-body sweep check verifies): the way an operator parks at furniture."""
        grid, cfg = self.world.grid, self.cfg
        r_swept = swept_radius(self.robot, self.data, state.joints)
        pre = cand[:2] - FINAL_APPROACH_M * np.array([np.cos(cand[2]), np.sin(cand[2])])
        if (
            grid.free(state.base[None, :2], r_swept)[0]
            and grid.free(pre[None], r_swept)[0]
            and grid.segment_free(pre, cand[:2], self.radius)
        ):
            path = plan_base_path(grid, state.base[:2], pre, r_swept, cfg.base_path)
            if path.waypoints is not None:
                path.waypoints = np.vstack([path.waypoints, cand[None, :2]])
                return path
        return plan_base_path(grid, state.base[:2], cand[:2], self.radius, cfg.base_path)

    def _solve_start(
        self,
        cand: FloatArray,
        targets: dict[str, FloatArray],
        c: SourceContact,
        state: _State,
        rng: np.random.Generator,
    ) -> FloatArray | None:
        seeds = [self._q(cand, state.joints)]
        if self.same_robot:
            seeds.append(self._q(cand, c.joints[0]))
        res = solve_ik_multiseed(self.robot, self.data, targets, seeds, self.cfg.ik, rng)
        if not res.success:
            return None
        return res.q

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
        cfg = self.cfg
        t = time.perf_counter()
        p_obj = (cand["delta"] @ c.T_world_obj[0])[:3, 3]
        base = cand["base_path"]
        base, spins = self._respin(base, cand["waypoints"], state.joints, p_obj, float(cand["base_goal"][2]))
        query = self._query(state, exclude=set())
        # the base path already keeps the footprint clear; the sweep check only guards against penetration
        # (a reconstructed table edge is a centimetre noisy, so a full margin would reject parking at it)
        sweep = self.world.collision.query(
            {n: (self.bodies[n], T) for n, T in state.objects.items() if n not in state.carried},
            {n: (arm, self.bodies[n], T) for n, (arm, T) in state.carried.items()},
            margins=(0.005, 0.005),
        )
        nav_joints = []
        joints = state.joints.copy()
        for b in base:
            q = look_at(self.robot, self.data, self._q(b, joints), self.robot.spec.head_camera, p_obj)
            joints = q[BASE_NQ:]
            if sweep.in_collision(q):
                raise _Fail(
                    "collision",
                    f"contact {k}: the navigation sweep collides at base {np.round(b, 2)}: "
                    f"{sweep.colliding_pairs(q)[:2]}",
                )
            nav_joints.append(joints.copy())
        start = roll.n
        self._emit_many(roll, state, base, np.asarray(nav_joints))
        state.base, state.joints = base[-1].copy(), nav_joints[-1].copy()
        roll.segments.append(
            TrajectorySegment("navigation", start, roll.n, f"navigate: {c.label}", object=c.object)
        )
        timings[f"contact{k}_navigation"] = time.perf_counter() - t

        # arm approach
        t = time.perf_counter()
        q_goal = look_at(self.robot, self.data, cand["q_ik"], self.robot.spec.head_camera, p_obj)
        idx = self.robot.joint_indices(
            [*self.robot.spec.torso, *(j for a in c.arms for j in self.robot.spec.arms[a].joints)]
        )
        head_idx = self.robot.joint_indices(self.robot.spec.head)
        j0 = state.joints.copy()
        goal_j = q_goal[BASE_NQ:]
        approach_ignore = frozenset(c.carried_in)

        def valid(x: FloatArray) -> bool:
            jj = j0.copy()
            jj[idx] = x
            jj[head_idx] = goal_j[head_idx]
            return not query.in_collision(self._q(state.base, jj), ignore=approach_ignore)

        lo, hi = self.robot.lower_limits[idx], self.robot.upper_limits[idx]
        j0[head_idx] = goal_j[head_idx]
        res = plan_joint_path(j0[idx], goal_j[idx], lo, hi, valid, cfg.joint_path)
        if res.path is None:
            raise _Fail("arm_plan", f"contact {k}: arm approach RRT-Connect failed ({res.reason})")
        samples = time_parameterize(res.path, self.v_max[idx], self.a_max[idx], self.source.fps)
        seq = np.repeat(j0[None], len(samples), axis=0)
        seq[:, idx] = samples
        seq[:, head_idx] = goal_j[head_idx]
        start = roll.n
        self._emit_many(roll, state, np.repeat(state.base[None], len(seq), axis=0), seq)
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
        timings[f"contact{k}_approach"] = time.perf_counter() - t

        # replay
        t = time.perf_counter()
        replay_query = self.world.collision.query(
            {n: (self.bodies[n], T) for n, T in state.objects.items() if n not in state.carried},
            {n: (arm, self.bodies[n], T) for n, (arm, T) in state.carried.items()},
            margins=(0.0, 0.0),
        )
        record = self._replay(k, c, cand["delta"], state, roll, replay_query)
        timings[f"contact{k}_replay"] = time.perf_counter() - t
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
            approach_waypoints=len(res.path),
        )
        return record

    def _respin(
        self, base: FloatArray, waypoints: FloatArray, joints: FloatArray, p_obj: FloatArray, end_yaw: float
    ) -> tuple[FloatArray, int]:
        """Insert a yaw-only spin where line of sight is first lost; the rest is retimed from the new
        heading."""
        cfg = self.cfg
        if not cfg.respin:
            return base, 0
        p_head, d_head = self._head_model(base, joints, p_obj)
        vis, _ = step_visibility(p_head, d_head, p_obj, self.vis_cfg, self.world.raycaster)
        i = first_lost_step(vis)
        if i is None or i >= len(base) - 2:
            return base, 0
        b = base[i]
        face = math.atan2(p_obj[1] - b[1], p_obj[0] - b[0])
        spin = retime_base_path(
            np.array([b[:2], b[:2]]),
            float(b[2]),
            face,
            self.source.fps,
            cfg.base_v_max,
            cfg.base_w_max,
            cfg.base_a_max,
            cfg.base_alpha_max,
        )
        # remaining waypoints: those not yet reached at step i
        d_done = np.linalg.norm(np.diff(base[: i + 1, :2], axis=0), axis=1).sum()
        seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        reached = int(np.searchsorted(np.cumsum(seg), d_done - 1e-9, side="right")) + 1
        rest = np.vstack([b[:2], waypoints[reached:]])
        tail = retime_base_path(
            rest,
            float(spin[-1, 2]),
            end_yaw,
            self.source.fps,
            cfg.base_v_max,
            cfg.base_w_max,
            cfg.base_a_max,
            cfg.base_alpha_max,
        )
        new = np.vstack([base[:i], spin, tail[1:]])
        p2, d2 = self._head_model(new, joints, p_obj)
        vis2, _ = step_visibility(p2, d2, p_obj, self.vis_cfg, self.world.raycaster)
        if vis2.mean() <= vis.mean():
            return base, 0
        return new, 1

    def _replay(
        self,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        state: _State,
        roll: _Rollout,
        query: CollisionQuery,
    ) -> dict[str, Any]:
        robot, cfg = self.robot, self.cfg
        ik_cfg = IKConfig(
            max_iters=30,
            pos_tol_m=cfg.ik_pos_tol_m * 0.25,
            rot_tol_rad=math.radians(cfg.ik_rot_tol_deg) * 0.25,
            use_torso=True,
            use_base=False,
            n_random_seeds=0,
            stall_iters=6,
        )
        obj_track = delta @ c.T_world_obj
        ignore = frozenset({c.object, *c.carried_in})
        q = self._q(state.base, state.joints)
        start = roll.n
        worst_p = worst_r = 0.0
        released_at = {o: r for o, r in c.released.items()}
        carried = dict(state.carried)
        falling: dict[str, tuple[FloatArray, float, float]] = {}  # obj -> (T at release, rest drop, t0)
        head = robot.spec.head_camera
        for i in range(c.n_frames):
            targets = {a: delta @ c.T_world_ee[a][i] for a in c.arms}
            res = solve_ik(robot, self.data, targets, q, ik_cfg)
            if not res.success:
                res = solve_ik_multiseed(
                    robot, self.data, targets, [q], self.cfg.ik, np.random.default_rng(i)
                )
            if not res.success:
                raise _Fail(
                    "replay_ik", f"contact {k} frame {i}: replay IK error {res.worst_pos_err_m * 1000:.1f} mm"
                )
            q = look_at(robot, self.data, res.q, head, obj_track[i, :3, 3])
            if query.in_collision(q, ignore=ignore):
                raise _Fail("collision", f"contact {k} frame {i}: the replayed posture collides")
            for a in c.arms:
                T = ee_pose(robot, self.data, q, a)
                dp, dr = pose_error(T, targets[a])
                worst_p, worst_r = max(worst_p, float(dp)), max(worst_r, float(dr))
            joints = q[BASE_NQ:].copy()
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
                if o != c.object:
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
        state.carried = {}
        for o, arm in c.carried_out.items():
            T_ee = ee_pose(robot, self.data, q, arm)
            state.carried[o] = (arm, invert(T_ee) @ state.objects[o])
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
            )
        )
        return {
            "label": c.label,
            "replay_max_pos_err_mm": round(worst_p * 1000, 3),
            "replay_max_rot_err_deg": round(math.degrees(worst_r), 3),
            "frames": c.n_frames,
        }

    def _drop_height(self, name: str, T_world_obj: FloatArray, objects: dict[str, FloatArray]) -> float:
        """How far a released object falls: from its lowest point straight down to the scene or an object."""
        mesh = self.source.objects[name].mesh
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
        del mesh
        return max(best, 0.0)

    # ---- frames -------------------------------------------------------------------------------------
    def _emit_many(self, roll: _Rollout, state: _State, base: FloatArray, joints: FloatArray) -> None:
        for b, j in zip(base, joints, strict=True):
            objects = dict(state.objects)
            q = None
            for o, (arm, T_ee_obj) in state.carried.items():
                if q is None:
                    q = self._q(b, j)
                objects[o] = ee_pose(self.robot, self.data, q, arm) @ T_ee_obj
            self._emit(roll, b, j, state.grippers, objects, set(state.carried))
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

    def _cameras(self, base: FloatArray, joints: FloatArray) -> dict[str, FloatArray]:
        out = {name: np.empty((len(base), 4, 4)) for name in self.robot.spec.cameras}
        for i, (b, j) in enumerate(zip(base, joints, strict=True)):
            q = self._q(b, j)
            for n, name in enumerate(out):
                out[name][i] = camera_pose(self.robot, self.data, q if n == 0 else None, name)
        return out


def _copy_state(s: _State) -> _State:
    return _State(s.base.copy(), s.joints.copy(), dict(s.grippers), dict(s.objects), dict(s.carried))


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


BoolArray = NDArray[np.bool_]
