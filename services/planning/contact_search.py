"""The search for one contact segment's base: candidates, their gates in commit order, and the commit.

Paper appendix "Whole-Body Motion Planning", navigation. Base candidates on SE(2) around the relocated
target (rings x rays about the demo's object-relative base pose; for a rotationally symmetric target
also rotations of its relocation about its axis) pass two kinds of gate:

* the cheap ones (:meth:`ContactSearch.drivable`): the footprint is free, the driving robot parks at the
  goal, a base path's retimed whole-body sweep is free, and its visibility cost C_vis (and gate);
* the expensive ones (:meth:`ContactSearch.reaches`): whole-body IK to the segment's first targets, IK at
  a few keyframes of it, the held object's bridge where two hands hold it, and the whole replay.

Candidates are taken in commit order: by cost for ``min_cost`` (the first to pass every gate is the
argmin over the feasible set, eq. b*; :meth:`ContactSearch.by_cost`), in generation order for
``first_feasible``; the expensive gates run lazily in that order. A candidate whose commit fails gives way
to the next feasible one; one whose arm search ran out of the first pass's reduced budget is retried with
the full one after every other failed. Where none is feasible, the contact fails with the cause of the
gate most candidates stopped at (:class:`Rejections`).

Frames: world frame (z up); candidates ``(x, y, yaw)``; ``delta`` the world-frame relocation of the
contact (eq. contact_transform). The search owns the contact's state: its two occupancy grids, its base
RRT-Connect answers from where the navigation starts, its arm-search budget and its rejections.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from services.geometry.transforms import invert, rot_z
from services.planning.arm_path import ArmBudget
from services.planning.base_candidates import base_candidates, in_bearing_sector, object_relative_base
from services.planning.body_path import poses_clear
from services.planning.candidate import Candidate, Route
from services.planning.commit import commit_candidate
from services.planning.context import PlannerContext
from services.planning.cse_step import expand_candidate
from services.planning.navigation import base_paths
from services.planning.replay import chain_bridge, replay_joints, segment_reachable, solve_start
from services.planning.rollout import PlanError, PlanState, Rollout, truncate
from services.planning.source_task import SourceContact
from services.planning.visibility import visibility_cost
from services.planning.world import SWEEP_MARGIN_M, sweep_clear_slack
from services.robots.ik import look_at
from services.robots.model import FloatArray
from services.robots.reach import out_of_reach

# candidate paths are swept every 0.1 s of their retimed motion (every 3rd frame at 30 fps, every frame at
# 10 fps), the committed one on every frame. Sparser sweeps miss a hand's pass through furniture that the
# committed path's check then finds, failing the commit (0.2-0.3 s did, at 30 fps)
SWEEP_PERIOD_S = 0.1
# beyond an arm's reach bound by this much a start target is skipped (IK converges within 1 mm)
REACH_SLACK_M = 0.005

# the gate a candidate stopped at -> the contact's failure cause when no candidate was feasible
_CAUSE_OF_GATE = {
    "reach": "ik",
    "replay_limits": "replay_ik",  # tracked, but too fast or jumping for the joint limits
    "replay_collision": "collision",
    "goal_collision": "no_base_pose",
    "path_collision": "collision",
    "footprint": "no_base_pose",
    "chain": "arm_plan",  # the held object's bridge stands in for the arm approach
}


@dataclass
class Rejections:
    """How many base candidates each gate stopped."""

    counts: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            (
                "footprint",
                "goal_collision",
                "path_collision",
                "nav_plan",
                "ik",
                "reach",
                "replay_ik",
                "replay_limits",
                "replay_collision",
                "visibility",
                "chain",
            ),
            0,
        )
    )

    def add(self, gate: str, n: int = 1) -> None:
        self.counts[gate] += n

    def cause(self, n_candidates: int) -> str:
        """The contact's failure cause: no base pose without candidates, else the gate that stopped most
        (the footprint only when nothing else stopped any), as :class:`PlanFailure` names causes."""
        if n_candidates == 0:
            return "no_base_pose"
        gate = max(self.counts, key=lambda s: (s != "footprint", self.counts[s]))
        return _CAUSE_OF_GATE.get(gate, gate)


class ContactSearch:
    """Plans contact ``k`` (relocated by ``delta``) from ``state``, emitting into ``roll``: :meth:`run`."""

    def __init__(
        self,
        ctx: PlannerContext,
        k: int,
        c: SourceContact,
        delta: FloatArray,
        state: PlanState,
        roll: Rollout,
        rng: np.random.Generator,
        timings: dict[str, float],
    ):
        self.ctx, self.k, self.c, self.delta = ctx, k, c, delta
        self.state, self.roll, self.rng, self.timings = state, roll, rng, timings
        cfg = ctx.cfg
        self.t0 = time.perf_counter()
        self.s0 = ctx.windows[k][0]
        self.p_obj = (delta @ c.T_world_obj[self.s0])[:3, 3]
        self.variants = self._variants()
        self.contact_ignore = frozenset({c.object, *c.carried_in})
        self.rejections = Rejections()
        self.n_candidates = 0
        self.budget = ArmBudget(cfg.joint_path)
        self.sweep = ctx.sweep_query(state)
        # along a candidate's path only the base moves: the goal test (parks) covers self-collision
        self.drive = ctx.query(state, SWEEP_MARGIN_M, self_collision=False)
        # the replayed contact is the demo's own: no clearance from the objects, a small one from the scene
        # (CollisionConfig.replay_scene_margin_m: a reconstructed board is a centimetre or two off)
        self.replay_query = ctx.query(state, 0.0, scene_margin_m=cfg.collision.replay_scene_margin_m)
        # a base pose where every disc of the driving body (arms held, carried objects in hand) clears the
        # grid's obstacle band cannot touch anything there: its exact whole-body test is skipped while
        # ranking candidate paths (the committed path is still checked on every frame).
        # The scene's grid plus the objects standing where this contact's robot drives (the relocated bin):
        # base paths avoid them and the clearance shortcut stays exact. Base goals and the last straight
        # leg use the grid without this contact's target: the demo parked a few cm from it, the grid's
        # cell-conservative outline would push every base out of reach (the exact 3-D gates decide)
        self.grid = ctx.grid_with_objects(state)
        self.goal_grid = ctx.grid_with_objects(state, exclude=c.object)
        # base RRT-Connect answers from where this contact's navigation starts (plan_base_path reuses)
        self.base_rrt_paths: dict[tuple[str, float], list[FloatArray]] = {}
        self.drive_discs = ctx.drive_discs(state)
        self.clear_slack = sweep_clear_slack(self.grid)
        self.sweep_stride = max(1, round(SWEEP_PERIOD_S * ctx.fps))

    def _variants(self) -> list[FloatArray]:
        """The target's relocations tried: ``delta``, and for a rotationally symmetric target (the can) its
        rotations about the object's axis, approached from any side with the demo's object-relative pose.
        Not a target the robot holds (carried in: rotating it would turn the hand's grasp)."""
        cfg, c = self.ctx.cfg, self.c
        variants = [self.delta]
        if (
            self.ctx.source.objects[c.object].symmetric
            and cfg.symmetric_yaw_variants > 1
            and c.object not in c.carried_in
        ):
            for j in range(1, cfg.symmetric_yaw_variants):
                R = np.eye(4)
                R[:3, :3] = rot_z(2 * math.pi * j / cfg.symmetric_yaw_variants)
                about = np.eye(4)
                about[:3, 3] = self.p_obj
                variants.append(about @ R @ invert(about) @ self.delta)
        return variants

    # ---- the cheap gates ---------------------------------------------------------------------------
    def routes_to(self, state: PlanState, cand: FloatArray) -> Iterator[FloatArray]:
        """Base paths (waypoints) from ``state`` to ``cand`` on this contact's grids
        (:func:`~services.planning.navigation.base_paths`)."""
        return base_paths(self.ctx, self.grid, self.goal_grid, self.base_rrt_paths, state, cand)

    def parks(self, cand: FloatArray) -> bool:
        """The robot as it drives (arms held) fits at the goal."""
        if self.sweep.in_collision(self.ctx.q(cand, self.state.joints)):
            self.rejections.add("goal_collision")
            return False
        return True

    def routes(self, cand: FloatArray) -> Iterator[Route]:
        """Each base path to ``cand`` (:meth:`routes_to`' order), retimed, not yet swept."""
        for wp in self.routes_to(self.state, cand):
            retimed = self.ctx.retime(wp, float(self.state.base[2]), float(cand[2]))
            yield Route(cand, retimed, wp)

    def costed(self, route: Route) -> Route:
        ctx = self.ctx
        p_head, d_head = ctx.head_model(route.base_path, self.state.joints, self.p_obj)
        vc = visibility_cost(route.base_path, p_head, d_head, self.p_obj, ctx.vis_cfg, ctx.world.raycaster)
        return replace(route, vis=vc)

    def swept_free(self, route: Route) -> bool:
        """The whole driving robot misses everything along the retimed path, every ``sweep_stride``-th
        pose, where the grid alone does not already clear it."""
        swept = route.base_path[:: self.sweep_stride]
        near = ~poses_clear(self.grid, self.drive_discs, swept, self.clear_slack)
        return not any(self.drive.in_collision(self.ctx.q(b, self.state.joints)) for b in swept[near])

    def gated(self, route: Route) -> bool:
        assert route.vis is not None
        if self.ctx.cfg.visibility_gate and route.vis.rho_vis < 1.0:
            self.rejections.add("visibility")
            return False
        return True

    def drivable(self, cand: FloatArray) -> Route | None:
        """The cheap gates: the robot fits at the goal and along the first retimed path whose sweep is
        free, and that path's visibility cost (and gate)."""
        if not self.parks(cand):
            return None
        n_paths = 0
        for route in self.routes(cand):
            n_paths += 1
            if self.swept_free(route):
                full = self.costed(route)
                return full if self.gated(full) else None
        self.rejections.add("nav_plan" if n_paths == 0 else "path_collision")
        return None

    # ---- the expensive gates -----------------------------------------------------------------------
    def reaches(self, vi: int, dv: FloatArray, route: Route) -> Candidate | None:
        """The expensive gates: whole-body IK to the segment's first targets, then the whole contact
        segment replayed frame by frame, collision-checked."""
        ctx, c, k, state = self.ctx, self.c, self.k, self.state
        cand = route.base_goal
        targets = {a: dv @ c.T_world_ee[a][self.s0] for a in c.arms}
        replay_query, ignore = self.replay_query, self.contact_ignore
        ik = solve_start(
            ctx, cand, targets, c, state, self.rng, lambda q: not replay_query.in_collision(q, ignore=ignore)
        )
        if ik is None or replay_query.in_collision(ik, ignore=ignore):
            self.rejections.add("ik")
            return None
        if not segment_reachable(ctx, ik, dv, c, ctx.windows[k]):
            self.rejections.add("reach")
            return None
        q_goal = look_at(ctx.robot, ctx.data, ik, ctx.robot.spec.head_camera, ctx.gaze(k, dv)[0])
        bridge = None
        if c.two_handed_in:  # the held object moves to the replay's start with both hands on it
            try:
                bridge = chain_bridge(ctx, k, c, dv, cand, state, ik, replay_query)
            except PlanError:
                self.rejections.add("chain")
                return None
            q_goal = ctx.q(cand, bridge[-1])
        try:
            replayed = replay_joints(ctx, k, c, dv, cand, q_goal, replay_query)
        except PlanError as f:
            self.rejections.add(f.cause if f.cause in ("replay_ik", "replay_limits") else "replay_collision")
            return None
        assert route.vis is not None
        return Candidate(
            route.base_goal, route.base_path, route.waypoints, route.vis, vi, dv, q_goal, replayed, bridge
        )

    # ---- commit order ------------------------------------------------------------------------------
    # Candidates passing the cheap gates, then the expensive ones lazily in commit order: by cost for
    # min_cost (the first to pass them all is the argmin over the feasible set, eq. b*; by_cost), in
    # generation order for first_feasible. The same choice as evaluating every candidate fully
    # (select_candidate; under min_cost but for by_cost's one difference), at a fraction of the IK and
    # sweeps. A candidate whose commit fails (its arm approach, say) gives way to the next feasible one
    # in the same order, under either policy.
    def in_generation_order(self) -> Iterator[tuple[int, FloatArray, FloatArray]]:
        """Base candidates (variant, its Delta, base pose) past the footprint and reach tests."""
        ctx, c, cfg = self.ctx, self.c, self.ctx.cfg
        for vi, dv in enumerate(self.variants):
            p_targets = [(ctx.reach[a], (dv @ c.T_world_ee[a][self.s0])[:3, 3]) for a in c.arms]
            T_obj0 = dv @ c.T_world_obj[0]
            ref = object_relative_base(c.T_world_obj[0], c.base[0], T_obj0)
            ring_cfg = cfg.two_hand_candidates if c.two_handed else cfg.candidates
            cands = base_candidates(self.p_obj[:2], ref, ring_cfg)
            if len(self.variants) > 1:  # each ray from the variant that puts the demo's relative pose nearest
                cands = cands[in_bearing_sector(cands, self.p_obj[:2], ref, math.pi / len(self.variants))]
            ok = self.goal_grid.free(cands[:, :2], ctx.radius)
            self.rejections.add("footprint", int((~ok).sum()))
            for cand in cands[ok]:
                self.n_candidates += 1
                # a first target no posture reaches from here: the start IK (reaches) would fail on
                # every seed, so the candidate never commits; skipping its base path changes nothing
                if any(r is not None and out_of_reach(r, cand, p, REACH_SLACK_M) for r, p in p_targets):
                    self.rejections.add("reach")
                    continue
                yield vi, dv, cand

    def by_cost(self) -> Iterator[tuple[int, FloatArray, Route]]:
        """Drivable candidates by the cost of their path (ties in generation order, as select_candidate
        breaks them). Every candidate's first path is planned and costed up front; a path is swept only
        when it comes first in line, and one whose sweep fails gives way to its candidate's next path,
        back in line at that path's cost. The sweep is most of a candidate's price, and the min-cost
        order reaches a feasible candidate after a few of them. The one difference from sweeping every
        candidate first: a candidate whose first path fails its sweep while a later one costs less (a
        detour that sees more) is queued at the first path's cost until that path is swept."""
        line: list[tuple[float, int, int]] = []
        held: dict[int, tuple[int, FloatArray, Iterator[Route], Route, int]] = {}

        def enqueue(order: int, vi: int, dv: FloatArray, paths: Iterator[Route], n: int) -> None:
            route = next(paths, None)
            if route is None:
                self.rejections.add("nav_plan" if n == 0 else "path_collision")
                return
            route = self.costed(route)
            assert route.vis is not None
            held[order] = (vi, dv, paths, route, n + 1)
            heapq.heappush(line, (float(route.vis.cost), order, n))

        for order, (vi, dv, cand) in enumerate(self.in_generation_order()):
            if self.parks(cand):
                enqueue(order, vi, dv, self.routes(cand), 0)
        self.timings[f"contact{self.k}_candidates"] = time.perf_counter() - self.t0  # every first path costed
        while line:
            _, order, _ = heapq.heappop(line)
            vi, dv, paths, route, n = held.pop(order)
            if not self.swept_free(route):
                enqueue(order, vi, dv, paths, n)
            elif self.gated(route):
                yield vi, dv, route

    def feasible_in_order(self) -> Iterator[Candidate]:
        if self.ctx.cfg.policy == "first_feasible":
            source: Iterator[tuple[int, FloatArray, Route]] = (
                (vi, dv, route)
                for vi, dv, cand in self.in_generation_order()
                if (route := self.drivable(cand)) is not None
            )
            self.timings[f"contact{self.k}_candidates"] = time.perf_counter() - self.t0
        else:
            source = self.by_cost()
        for vi, dv, route in source:
            full = self.reaches(vi, dv, route)
            if full is not None:
                yield full

    # ---- commit ------------------------------------------------------------------------------------
    def commit(self, cand: Candidate) -> dict[str, Any]:
        """Commit ``cand`` (:func:`~services.planning.commit.commit_candidate`): the contact's record, or
        :class:`PlanError` with every frame it emitted undone."""
        roll, state, cse = self.roll, self.state, self.ctx.cse
        mark = roll.n
        saved = state.copy()
        try:
            record = commit_candidate(self, cand)
        except PlanError:
            truncate(roll, mark)
            state.restore(saved)
            raise
        if cand.moved is not None:  # the object was static since frame 0: it was always there
            name, T_moved = cand.moved
            roll.objects[name][:mark] = [T_moved.copy() for _ in range(mark)]
        if cse is not None:
            cse.applied(record["cse"])
        return record

    def run(self) -> dict[str, Any]:
        """The contact planned and emitted: its record; raises :class:`PlanError` with the cause of the
        candidate that got furthest (or of the gate most candidates stopped at, when none was feasible)."""
        cfg, cse = self.ctx.cfg, self.ctx.cse
        last: PlanError | None = None
        # arm searches first get a reduced budget: a candidate whose approach (or retreat) needs more is
        # retried with the full one only after every other feasible candidate failed
        deferred: list[Candidate] = []

        def attempt(cand: Candidate, expanded: Candidate | None) -> dict[str, Any] | None:
            nonlocal last
            try:
                return self.commit(cand)
            except PlanError as f:
                last = f
                if cand is expanded and cse is not None:
                    for e in expanded.cse_events:
                        cse.reject(e["kind"], f"commit_{f.cause}")
                if f.budget_spent:
                    deferred.append(cand)
                return None

        n_feasible = 0
        self.budget.first_pass = cfg.first_pass_arm_checks
        try:
            for nominal in self.feasible_in_order():
                n_feasible += 1
                if n_feasible > cfg.commit_tries:
                    break
                expanded = None
                if cse is not None:
                    t = time.perf_counter()
                    expanded = expand_candidate(
                        self.ctx,
                        self.goal_grid,
                        self.routes_to,
                        self.k,
                        self.c,
                        nominal,
                        self.state,
                        self.roll,
                        self.replay_query,
                    )
                    self.timings["cse"] = self.timings.get("cse", 0.0) + time.perf_counter() - t
                # a failed expanded commit falls back to the un-expanded candidate
                for cand in [expanded, nominal] if expanded is not None else [nominal]:
                    record = attempt(cand, expanded)
                    if record is not None:
                        return record
        finally:
            self.budget.first_pass = None
        for cand in deferred:  # the hard searches, now with the full budget
            record = attempt(cand, None)
            if record is not None:
                return record
        if n_feasible == 0:
            raise PlanError(
                self.rejections.cause(self.n_candidates),
                f"contact {self.k} ({self.c.label}): no feasible base candidate of {self.n_candidates} "
                f"({self.rejections.counts})",
            )
        assert last is not None
        raise last
