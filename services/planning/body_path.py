"""Base paths for the real driving body: RRT-Connect whose edges are turn-drive-turn motions of a robot
modelled by several discs (its arms out to the sides), not one circumscribed disc.

Why. :mod:`services.planning.base_path` plans for a round base: a disc of the whole robot's sweep
(arms held, turning in place) is safe everywhere but cannot pass a doorway narrower than its
diameter (TIAGo++ carrying: 1.0-1.5 m), and the footprint's disc passes but lets the arms graze the
walls, most of all where the path turns in place next to them. A differential-drive robot executes a
polyline as *turn in place, drive straight, turn* (``retime_base_path``); so a polyline is valid for the
body when (a) every straight edge is free for the body at that edge's heading and (b) every turn (at
the start, at each vertex, and to the goal yaw) is free for the body rotated through the turn. This
module plans such polylines directly.

Body model (base frame, metres): :class:`BodyDiscs`, the horizontal bounding discs of the robot's
collision geometries in the driving posture (:func:`body_discs`), each kept free of the occupancy
grid's obstacle band by the grid's clearance map (a disc at world xy ``c`` with radius ``r`` is free
when ``clearance(c) >= r``, as :meth:`OccupancyGrid2D.free`).

Checks (world frame, yaw about +z, shortest-angle turns as the retiming does):

* pose: every disc's world centre ``p + R(yaw) c_i`` has clearance ``>= r_i``;
* drive ``a -> b`` at heading ``yaw``: poses every ``resolution / 2`` along the edge;
* turn at ``p`` from ``yaw0`` to ``yaw1``: poses every ``turn_step`` of the shortest rotation, the radii
  grown by ``|c_i| sin(turn_step / 2)`` (a disc centre between two samples lies within half a chord of
  one of them), so the whole rotation is covered;
* near the start and the goal (``BodyPathConfig.near_ends_m``) only the footprint disc: the robot leaves
  and reaches furniture there with its arms over a table top, free in 3-D but not in the grid's 2-D
  shadow of everything 5 cm - 1.8 m up; the caller's exact whole-body check decides those poses.

Planner: bidirectional RRT over xy (uniform samples in the grid's bounds, goal bias, steps of at most
``step_m``), each tree node holding the heading the robot has there: a start-tree edge ``n -> m`` is
valid when the turn at ``n`` (from the heading it arrived with) to the edge heading and the drive are
free; goal-tree edges are the same motions driven toward the goal (the turn at the parent is into its
own outgoing heading, the goal yaw at the root). Trees connect with the same tests, then a greedy
shortcut keeps the polyline valid (a jump ``i -> j`` is taken only with the turn at ``j`` into its
next edge free). Deterministic for a seed. Numpy and one compiled motion test (numba), no OMPL: the
edge test depends on the path's own headings, which a state validity checker cannot see.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from services.planning.base_path import BasePathResult, _densify
from services.planning.occupancy import OccupancyGrid2D, PlanningInputError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BodyDiscs:
    """The driving robot's horizontal extent as discs in the base frame: ``centres`` (K, 2) m, ``radii``
    (K,) m."""

    centres: FloatArray
    radii: FloatArray
    footprint_m: float = 0.0  # the base's own disc (about the base origin), for the end zones

    def __post_init__(self) -> None:
        c, r = np.asarray(self.centres, float), np.asarray(self.radii, float)
        if c.ndim != 2 or c.shape[1] != 2 or r.shape != (len(c),) or len(c) == 0 or np.any(r < 0):
            raise PlanningInputError(
                f"body discs need centres (K, 2) and radii (K,) >= 0, got {c.shape} and {r.shape}"
            )

    @property
    def turning_radius_m(self) -> float:
        """Radius of the disc the body sweeps turning in place."""
        return float(np.max(np.linalg.norm(self.centres, axis=1) + self.radii))


def body_discs(
    robot: Any,
    data: Any,
    joints: FloatArray,
    footprint_m: float,
    margin_m: float = 0.02,
    turning: tuple[str, ...] = (),
) -> BodyDiscs:
    """:class:`BodyDiscs` of ``robot`` (a :class:`services.robots.model.Robot`) with ``joints`` held: one
    disc per collision geometry (its bounding sphere's centre projected to the floor, radius + ``margin_m``),
    dropping discs inside another one; ``footprint_m`` the base's disc radius.

    ``turning``: revolute joints left free (the head while it tracks a target). A geometry they move gets
    the disc that holds it at any of their angles: about the first such joint's origin, its radius the
    distances from joint origin to joint origin to the sphere's centre, summed, plus the sphere's radius
    (a rotation keeps every distance to a point on its axis, and a joint's origin lies on its axis)."""
    import pinocchio as pin

    model = robot.model
    gm = robot.collision_model
    gd = pin.GeometryData(gm)
    pin.updateGeometryPlacements(model, data, gm, gd, robot.q((0.0, 0.0, 0.0), joints))
    turn_ids: set[int] = set()
    for n in turning:
        j = model.getJointId(n)
        if j >= model.njoints or not model.joints[j].shortname().startswith("JointModelR"):
            raise PlanningInputError(f"body_discs turning: {n!r} is not a revolute joint of {robot.id}")
        turn_ids.add(j)
    centres, radii = [], []
    for g, M in zip(gm.geometryObjects, gd.oMg, strict=True):
        geom = g.geometry
        geom.computeLocalAABB()
        c = M.act(np.asarray(geom.aabb_center, dtype=float))
        chain = [j for j in model.supports[g.parentJoint] if j in turn_ids]  # root first
        if chain:
            points = [np.asarray(data.oMi[j].translation, float) for j in chain] + [c]
            reach = sum(float(np.linalg.norm(b - a)) for a, b in zip(points[:-1], points[1:], strict=True))
            centres.append(points[0][:2])
            radii.append(reach + float(geom.aabb_radius) + margin_m)
            continue
        centres.append(c[:2])
        radii.append(float(geom.aabb_radius) + margin_m)
    C, R = np.asarray(centres), np.asarray(radii)
    order = np.argsort(-R)
    keep: list[int] = []
    for i in order:  # largest first: a disc inside a kept one adds nothing
        if not any(np.linalg.norm(C[i] - C[k]) + R[i] <= R[k] for k in keep):
            keep.append(int(i))
    return BodyDiscs(C[keep], R[keep], float(footprint_m))


def disc_clearance(grid: OccupancyGrid2D, centres: FloatArray, xy: FloatArray, yaw: FloatArray) -> FloatArray:
    """(N, K) grid clearance at the world centres of discs ``centres`` (K, 2, base frame) with the base at
    ``xy`` (N, 2) and heading ``yaw`` (N,)."""
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = xy[:, :1] + cos * centres[None, :, 0] - sin * centres[None, :, 1]
    wy = xy[:, 1:2] + sin * centres[None, :, 0] + cos * centres[None, :, 1]
    return grid.clearance_at(np.column_stack([wx.ravel(), wy.ravel()])).reshape(wx.shape)


def poses_clear(
    grid: OccupancyGrid2D, body: BodyDiscs, poses: FloatArray, slack_m: float
) -> NDArray[np.bool_]:
    """(N,) whether at each base pose ``(x, y, yaw)`` (N, 3, world frame) every disc of ``body`` has grid
    clearance of at least its radius plus ``slack_m``."""
    p = np.asarray(poses, float).reshape(-1, 3)
    clearance = disc_clearance(grid, np.asarray(body.centres, float), p[:, :2], p[:, 2])
    return np.asarray(np.all(clearance >= body.radii[None] + slack_m, axis=1))


@dataclass(frozen=True)
class BodyPathConfig:
    """RRT settings: ``step_m`` the longest tree edge, ``goal_bias`` the chance a sample is the other tree's
    root, ``turn_step_rad`` the rotation between sampled poses of a turn."""

    max_iters: int = 2000
    time_limit_s: float = 1.0
    step_m: float = 0.5
    goal_bias: float = 0.1
    turn_step_rad: float = math.radians(6.0)
    near_ends_m: float = 0.0  # footprint-only zone around the start and the goal (module docstring)
    seed: int = 0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@numba.njit(cache=True, nogil=True)
def _motion_free(
    clearance: FloatArray,
    x0: float,
    y0: float,
    cell: float,
    cx: FloatArray,
    cy: FloatArray,
    radii: FloatArray,
    ends: FloatArray,
    near_ends: float,
    footprint: float,
    ax: float,
    ay: float,
    bx: float,
    by: float,
    yaw0: float,
    dyaw: float,
    n: int,
) -> bool:
    """Whether ``n`` poses from ``(ax, ay, yaw0)`` to ``(bx, by, yaw0 + dyaw)``, spaced as ``np.linspace``
    spaces them (the last one exact), are free: a pose within ``near_ends`` of an end needs only the
    footprint's clearance at the base, any other every disc's (world centre ``p + R(yaw) c_k``) clearance
    of at least ``radii[k]``. Outside the grid the clearance is 0. The planners' innermost loop, compiled:
    one motion test of a few dozen poses and discs, which numpy spends on array overhead."""
    h, w = clearance.shape
    dx, dy = bx - ax, by - ay
    step = 1.0 / (n - 1) if n > 1 else 0.0
    ystep = dyaw / (n - 1) if n > 1 else 0.0
    for i in range(n):
        if i == n - 1 and n > 1:
            x, y, yaw = ax + dx, ay + dy, yaw0 + dyaw
        else:
            x, y, yaw = ax + (i * step) * dx, ay + (i * step) * dy, yaw0 + i * ystep
        near = False
        if near_ends > 0.0:
            for e in range(ends.shape[0]):
                if math.sqrt((x - ends[e, 0]) ** 2 + (y - ends[e, 1]) ** 2) <= near_ends:
                    near = True
                    break
        if near:
            col = int(math.floor((x - x0) / cell))
            row = int(math.floor((y - y0) / cell))
            c = clearance[row, col] if 0 <= row < h and 0 <= col < w else 0.0
            if c < footprint:
                return False
            continue
        cos, sin = math.cos(yaw), math.sin(yaw)
        for k in range(cx.shape[0]):
            col = int(math.floor((x + cos * cx[k] - sin * cy[k] - x0) / cell))
            row = int(math.floor((y + sin * cx[k] + cos * cy[k] - y0) / cell))
            c = clearance[row, col] if 0 <= row < h and 0 <= col < w else 0.0
            if c < radii[k]:
                return False
    return True


class BodyChecker:
    """Pose, drive and turn tests of one body on one grid (module docstring)."""

    def __init__(
        self,
        grid: OccupancyGrid2D,
        body: BodyDiscs,
        turn_step_rad: float,
        ends: tuple[FloatArray, ...] = (),
        near_ends_m: float = 0.0,
    ):
        self.grid = grid
        self.c = np.asarray(body.centres, float)
        self.r = np.asarray(body.radii, float)
        self.footprint = float(body.footprint_m)
        self.turn_step = float(turn_step_rad)
        self.r_turn = self.r + np.linalg.norm(self.c, axis=1) * math.sin(0.5 * self.turn_step)
        self.ends = np.asarray(ends, float).reshape(-1, 2)
        self.near_ends = float(near_ends_m)
        self._clearance = np.ascontiguousarray(grid.clearance_m, dtype=np.float64)
        self._x0, self._y0 = (float(v) for v in grid.origin_xy)
        self._cell = float(grid.resolution_m)
        self._cx, self._cy = np.ascontiguousarray(self.c[:, 0]), np.ascontiguousarray(self.c[:, 1])

    def _motion(
        self, a: FloatArray, b: FloatArray, yaw0: float, dyaw: float, n: int, radii: FloatArray
    ) -> bool:
        return bool(
            _motion_free(
                self._clearance,
                self._x0,
                self._y0,
                self._cell,
                self._cx,
                self._cy,
                radii,
                self.ends,
                self.near_ends,
                self.footprint,
                float(a[0]),
                float(a[1]),
                float(b[0]),
                float(b[1]),
                float(yaw0),
                float(dyaw),
                int(n),
            )
        )

    def pose_free(self, xy: FloatArray, yaw: float) -> bool:
        p = np.asarray(xy, float).reshape(2)
        return self._motion(p, p, yaw, 0.0, 1, self.r)

    def drive_free(self, a: FloatArray, b: FloatArray) -> bool:
        """The drive ``a -> b`` at its own heading (``a`` and ``b`` included)."""
        d = b - a
        length = float(np.hypot(d[0], d[1]))
        if length < 1e-9:
            return True
        n = max(2, math.ceil(length / (0.5 * self.grid.resolution_m)) + 1)
        return self._motion(a, b, math.atan2(d[1], d[0]), 0.0, n, self.r)

    def turn_free(self, xy: FloatArray, yaw0: float, yaw1: float) -> bool:
        """The shortest rotation from ``yaw0`` to ``yaw1`` in place at ``xy``."""
        dyaw = _wrap(yaw1 - yaw0)
        n = max(2, math.ceil(abs(dyaw) / self.turn_step) + 1)
        p = np.asarray(xy, float).reshape(2)
        return self._motion(p, p, yaw0, dyaw, n, self.r_turn)


def _heading(a: FloatArray, b: FloatArray, fallback: float) -> float:
    d = b - a
    return math.atan2(d[1], d[0]) if float(np.hypot(d[0], d[1])) > 1e-9 else fallback


class _Tree:
    """Nodes (xy) with parents and the heading of the robot there (``out``: the heading it leaves with,
    for the goal tree; ``in``: the one it arrived with, for the start tree)."""

    def __init__(self, root: FloatArray, heading: float):
        # node i's xy is row i (rows past the node count are unused capacity, grown by doubling)
        self.xy = np.empty((64, 2))
        self.xy[0] = root
        self.parent = [-1]
        self.heading = [float(heading)]

    def nearest(self, p: FloatArray) -> int:
        d = self.xy[: len(self.parent)] - p[None]
        return int(np.argmin(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]))

    def add(self, xy: FloatArray, parent: int, heading: float) -> int:
        n = len(self.parent)
        if n == len(self.xy):
            self.xy = np.concatenate([self.xy, np.empty_like(self.xy)])
        self.xy[n] = xy
        self.parent.append(parent)
        self.heading.append(float(heading))
        return n

    def branch(self, i: int) -> list[FloatArray]:
        out = []
        while i >= 0:
            out.append(self.xy[i].copy())
            i = self.parent[i]
        return out


def _polyline_valid(
    chk: BodyChecker, pts: list[FloatArray], start_yaw: float, goal_yaw: float | None
) -> bool:
    yaw = start_yaw
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        h = _heading(a, b, yaw)
        if not (chk.turn_free(a, yaw, h) and chk.drive_free(a, b)):
            return False
        yaw = h
    return goal_yaw is None or chk.turn_free(pts[-1], yaw, goal_yaw)


def _shortcut(
    chk: BodyChecker, pts: list[FloatArray], start_yaw: float, goal_yaw: float | None
) -> list[FloatArray]:
    """Greedy: from each kept vertex the farthest later one whose jump (turn here, drive, turn into the
    next edge or the goal yaw there) is free; the input polyline is valid, so a jump always exists."""
    out = [pts[0]]
    i, yaw = 0, start_yaw
    while i < len(pts) - 1:
        for j in range(len(pts) - 1, i, -1):
            h = _heading(pts[i], pts[j], yaw)
            if not (chk.turn_free(pts[i], yaw, h) and chk.drive_free(pts[i], pts[j])):
                continue
            nxt = goal_yaw if j == len(pts) - 1 else _heading(pts[j], pts[j + 1], h)
            if nxt is None or chk.turn_free(pts[j], h, nxt):
                break
        else:  # pragma: no cover - the valid input's own next vertex always qualifies
            raise AssertionError("shortcut found no valid jump on a valid polyline")
        out.append(pts[j])
        i, yaw = j, h
    return out


def plan_body_path(
    grid: OccupancyGrid2D,
    body: BodyDiscs,
    start_xy: NDArray[np.floating],
    start_yaw: float,
    goal_xy: NDArray[np.floating],
    goal_yaw: float | None,
    cfg: BodyPathConfig = BodyPathConfig(),
    previous: list[FloatArray] | None = None,
) -> BasePathResult:
    """A polyline (world xy, start first, goal last) that the robot drives turn-drive-turn from
    ``(start_xy, start_yaw)`` to ``goal_xy`` (then turning to ``goal_yaw`` unless None) with every pose of
    ``body`` free on ``grid`` (module docstring). ``reason`` as :func:`base_path.plan_base_path`'s.

    ``previous``: earlier searches' answers for this body on this grid from this start and start yaw (the
    planner's goals around one object share most of their way): a goal one straight drive away from one of
    them reuses it (:func:`reuse_body_path`) instead of a new search; a new search's answer is appended."""
    t0 = time.perf_counter()
    start = np.asarray(start_xy, float).reshape(2)
    goal = np.asarray(goal_xy, float).reshape(2)
    chk = BodyChecker(grid, body, cfg.turn_step_rad, (start, goal), cfg.near_ends_m)

    def done(waypoints: FloatArray | None, reason: str) -> BasePathResult:
        return BasePathResult(waypoints, reason, time.perf_counter() - t0)

    if not chk.pose_free(start, start_yaw):
        return done(None, "start_in_collision")
    if not chk.pose_free(goal, start_yaw if goal_yaw is None else goal_yaw):
        return done(None, "goal_in_collision")
    direct = [start, goal]
    if _polyline_valid(chk, direct, start_yaw, goal_yaw):
        return done(np.asarray(direct), "ok")
    if previous:
        same_start = [w for w in previous if np.array_equal(w[0], start)]
        reused = reuse_body_path(chk, same_start, goal, start_yaw, goal_yaw, grid.resolution_m)
        if reused is not None:
            return done(reused, "ok")
    rng = np.random.default_rng(cfg.seed)
    xmin, ymin, xmax, ymax = grid.bounds
    # start tree: heading = how the robot arrived; goal tree: heading = how it leaves toward the goal
    trees = (_Tree(start, start_yaw), _Tree(goal, start_yaw if goal_yaw is None else goal_yaw))
    goal_free_turn = goal_yaw is None

    def extend(ti: int, target: FloatArray) -> int | None:
        """One step of tree ``ti`` toward ``target``; the new node or None."""
        tree = trees[ti]
        n = tree.nearest(target)
        p = tree.xy[n]
        d = target - p
        dist = float(np.hypot(d[0], d[1]))
        if dist < 1e-6:
            return None
        q = p + d * min(1.0, cfg.step_m / dist)
        if ti == 0:  # the robot at p (arrived with heading[n]) turns to face q and drives there
            h = math.atan2(d[1], d[0])
            if not (chk.turn_free(p, tree.heading[n], h) and chk.drive_free(p, q)):
                return None
            return tree.add(q, n, h)
        # goal tree: the robot drives q -> p, then turns at p into p's outgoing heading (free at the
        # root when the goal yaw is free)
        h = math.atan2(-d[1], -d[0])
        if not chk.drive_free(q, p):
            return None
        if not (n == 0 and goal_free_turn) and not chk.turn_free(p, h, tree.heading[n]):
            return None
        return tree.add(q, n, h)

    def joined(a: int, b: int) -> list[FloatArray] | None:
        """Start-tree node ``a`` driven straight into goal-tree node ``b``, when free."""
        s, g = trees
        pa, pb = s.xy[a], g.xy[b]
        h = _heading(pa, pb, s.heading[a])
        if not (chk.turn_free(pa, s.heading[a], h) and chk.drive_free(pa, pb)):
            return None
        if not (b == 0 and goal_free_turn) and not chk.turn_free(pb, h, g.heading[b]):
            return None
        return s.branch(a)[::-1] + g.branch(b)

    for it in range(cfg.max_iters):
        if time.perf_counter() - t0 > cfg.time_limit_s:
            break
        ti = it % 2
        other = trees[1 - ti]
        target = (
            other.xy[0]
            if rng.random() < cfg.goal_bias
            else np.array([rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)])
        )
        new = extend(ti, target)
        if new is None:
            continue
        # connect: the other tree's nearest node to the new one, joined by one straight drive
        m = other.nearest(trees[ti].xy[new])
        path = joined(new, m) if ti == 0 else joined(m, new)
        if path is not None:
            if not _polyline_valid(chk, path, start_yaw, goal_yaw):  # pragma: no cover - by construction
                raise AssertionError("joined body path failed its own validity check")
            answer = np.asarray(_shortcut(chk, path, start_yaw, goal_yaw))
            if previous is not None:
                previous.append(answer)
            return done(answer, "ok")
    return done(None, "no_path")


def reuse_body_path(
    chk: BodyChecker,
    previous: list[FloatArray],
    goal: FloatArray,
    start_yaw: float,
    goal_yaw: float | None,
    cell_m: float,
) -> FloatArray | None:
    """A polyline to ``goal`` grown from earlier answers from the same start: the first whose points (one
    every 2 cells) reach the goal by one free straight drive, from the point farthest along it, kept when
    the whole polyline (its turns included) is valid for ``chk`` (built for this goal), shortcut greedily;
    None if none does."""
    for path in previous:
        dense = _densify(np.asarray(path, dtype=float), 2.0 * cell_m)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        for i in range(len(dense) - 1, -1, -1):
            if not chk.drive_free(dense[i], goal):
                continue
            # the earlier path's vertices up to this point, then the point, then the goal
            kept = [np.asarray(v, dtype=float) for v in path[: int(np.searchsorted(cum, along[i] + 1e-9))]]
            pts = [*kept, dense[i]] if np.linalg.norm(kept[-1] - dense[i]) > 1e-9 else kept
            pts = [*pts, np.asarray(goal, dtype=float)]
            if _polyline_valid(chk, pts, start_yaw, goal_yaw):
                return np.asarray(_shortcut(chk, pts, start_yaw, goal_yaw))
            break
    return None
