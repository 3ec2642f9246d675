"""Base navigation: SE(2) RRT-Connect on an occupancy grid, shortcutting, turn-drive-turn retiming.

World frame: z up, metres; a planar base pose is ``(x, y, yaw)`` with yaw in radians about +z.
The base is modelled by its circumscribed disc of radius ``radius_m`` (round bases such as
TIAGo's), so yaw never changes the footprint: a state is valid when its xy has clearance
>= ``radius_m`` on the grid, and the planned path is a polyline in xy. Headings are assigned by
the retiming: the robot turns in place to face each edge, drives straight, and turns to the goal
yaw (paper appendix, Whole-Body Motion Planning, Navigation).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.geometry.motion import drive_while_turning, turn_drive_turn
from services.planning.occupancy import OccupancyGrid2D, PlanningInputError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BasePathConfig:
    """RRT-Connect settings. ``range_m`` None keeps OMPL's default step (a fraction of the extent)."""

    time_limit_s: float = 1.0
    range_m: float | None = None
    simplify: bool = True  # OMPL simplifyMax before the straight-line shortcut pass
    seed: int = 0  # seeds OMPL's RNG (as seed + 1: OMPL ignores 0) for reproducible paths


@dataclass
class BasePathResult:
    """``waypoints``: (K, 2) world xy, start first and goal last, or None when ``reason`` != "ok".

    ``reason`` is one of "ok", "start_in_collision", "goal_in_collision", "no_path".
    """

    waypoints: FloatArray | None
    reason: str
    planning_time_s: float


def _as_xy(p: NDArray[np.floating] | tuple[float, float], name: str) -> FloatArray:
    a = np.asarray(p, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise PlanningInputError(f"{name} must be a finite world (x, y), got {p!r}")
    return a


def _edges_free(grid: OccupancyGrid2D, pts: FloatArray, radius_m: float) -> bool:
    return all(grid.segment_free(pts[i], pts[i + 1], radius_m) for i in range(len(pts) - 1))


def _shortcut(grid: OccupancyGrid2D, pts: FloatArray, radius_m: float) -> FloatArray | None:
    """Greedy straight-line shortcut: from each kept vertex jump to the farthest visible later one.

    Returns None if some vertex cannot even reach its successor (the input polyline collides).
    """
    keep = [0]
    i = 0
    while i < len(pts) - 1:
        j = next((j for j in range(len(pts) - 1, i, -1) if grid.segment_free(pts[i], pts[j], radius_m)), None)
        if j is None:
            return None
        keep.append(j)
        i = j
    return pts[keep]


def _densify(pts: FloatArray, step: float) -> FloatArray:
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        s = np.arange(1, n)[:, None] / n
        out.append(a + s * (b - a))
        out.append(b[None])  # the vertex itself, bit-exact
    return np.concatenate(out)


def _shortcut_forward(grid: OccupancyGrid2D, pts: FloatArray, radius_m: float) -> FloatArray | None:
    """Greedy shortcut for long dense polylines: extend each edge while it stays free (linear cost)."""
    keep = [0]
    i = 0
    while i < len(pts) - 1:
        j = i + 1
        if not grid.segment_free(pts[i], pts[j], radius_m):
            return None
        while j + 1 < len(pts) and grid.segment_free(pts[i], pts[j + 1], radius_m):
            j += 1
        keep.append(j)
        i = j
    return pts[keep]


def _ompl_solve(
    grid: OccupancyGrid2D, start: FloatArray, goal: FloatArray, radius_m: float, cfg: BasePathConfig
) -> tuple[FloatArray, FloatArray] | None:
    """RRT-Connect in SE(2) over the grid bounds; returns the (raw, simplified) xy paths or None."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    xmin, ymin, xmax, ymax = grid.bounds
    res = grid.resolution_m
    ox, oy = grid.origin_xy
    h, w = grid.shape
    # Same cell arithmetic as OccupancyGrid2D.cell_of / free, on Python lists: the checker is hot.
    free_rows = (grid.clearance_m >= radius_m).tolist()

    def valid(state: ob.State) -> bool:
        col = math.floor((state.getX() - ox) / res)
        row = math.floor((state.getY() - oy) / res)
        return 0 <= row < h and 0 <= col < w and bool(free_rows[row][col])

    # Every OMPL RNG draws its seed from one global generator when constructed: reseed it before the
    # planner and simplifier exist. OMPL logs an error when reseeding after the first RNG; silence it.
    previous_level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(cfg.seed + 1)
        space = ob.SE2StateSpace()
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, xmin)
        bounds.setHigh(0, xmax)
        bounds.setLow(1, ymin)
        bounds.setHigh(1, ymax)
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        # Motion checks step a fraction of the space's extent; make the xy step at most resolution / 2.
        si.setStateValidityCheckingResolution(min(0.5, 0.5 * res / space.getMaximumExtent()))
        s = space.allocState()
        s.setXY(float(start[0]), float(start[1]))
        s.setYaw(0.0)
        g = space.allocState()
        g.setXY(float(goal[0]), float(goal[1]))
        g.setYaw(0.0)
        ss.setStartAndGoalStates(s, g)
        planner = og.RRTConnect(si)
        if cfg.range_m is not None:
            planner.setRange(cfg.range_m)
        ss.setPlanner(planner)
        ss.solve(cfg.time_limit_s)
        if not ss.haveExactSolutionPath():
            return None

        def xy_of(path: og.PathGeometric) -> FloatArray:
            return np.array(
                [[path.getState(i).getX(), path.getState(i).getY()] for i in range(path.getStateCount())]
            )

        raw = xy_of(ss.getSolutionPath())
        simplified = raw
        if cfg.simplify:
            ss.simplifySolution(0.0)  # 0: simplifyMax, runs to convergence (no time-dependent result)
            simplified = xy_of(ss.getSolutionPath())
        return raw, simplified
    finally:
        ou.setLogLevel(previous_level)


def reuse_path(
    grid: OccupancyGrid2D, previous: Sequence[FloatArray], goal: FloatArray, radius_m: float
) -> FloatArray | None:
    """A path to ``goal`` grown from earlier answers from the same start (each (K, 2), edges free at
    ``radius_m``): the first whose points (one every 2 cells) reach the goal by one free straight edge,
    from the point farthest along it, shortcut greedily; None if none does."""
    for path in previous:
        dense = _densify(path, 2.0 * grid.resolution_m)
        for i in range(len(dense) - 1, -1, -1):
            if grid.segment_free(dense[i], goal, radius_m):
                out = _shortcut(grid, np.vstack([dense[: i + 1], goal[None]]), radius_m)
                if out is not None and _edges_free(grid, out, radius_m):
                    return out
                break
    return None


def plan_base_path(
    grid: OccupancyGrid2D,
    start_xy: NDArray[np.floating] | tuple[float, float],
    goal_xy: NDArray[np.floating] | tuple[float, float],
    radius_m: float,
    cfg: BasePathConfig = BasePathConfig(),
    previous: list[FloatArray] | None = None,
) -> BasePathResult:
    """Collision-free xy polyline for a round base of ``radius_m`` from ``start_xy`` to ``goal_xy``.

    World frame xy, metres. RRT-Connect (OMPL) in SE(2) bounded by the grid; yaw is free because
    the footprint is the base's circumscribed disc. The solution is simplified by OMPL, then
    shortcut greedily with straight lines; every returned edge passes
    :meth:`OccupancyGrid2D.segment_free` (a path is never returned otherwise).

    ``previous``: RRT-Connect answers from this start on this grid at this radius (the planner's goals
    around one object share most of their way): a goal one straight edge away from one of them reuses
    it (:func:`reuse_path`) instead of a new search; a new search's answer is appended.
    """
    t0 = time.perf_counter()
    start = _as_xy(start_xy, "start_xy")
    goal = _as_xy(goal_xy, "goal_xy")
    if not radius_m >= 0:
        raise PlanningInputError(f"radius_m must be >= 0, got {radius_m}")
    if not cfg.time_limit_s > 0:
        raise PlanningInputError(f"time_limit_s must be > 0, got {cfg.time_limit_s}")

    def done(waypoints: FloatArray | None, reason: str) -> BasePathResult:
        return BasePathResult(waypoints, reason, time.perf_counter() - t0)

    if not grid.free(start[None], radius_m)[0]:
        return done(None, "start_in_collision")
    if not grid.free(goal[None], radius_m)[0]:
        return done(None, "goal_in_collision")
    if np.linalg.norm(goal - start) <= 1e-3:
        return done(np.stack([start, goal]), "ok")
    if grid.segment_free(start, goal, radius_m):
        return done(np.stack([start, goal]), "ok")
    if previous:
        reused = reuse_path(grid, [p for p in previous if np.array_equal(p[0], start)], goal, radius_m)
        if reused is not None:
            return done(reused, "ok")

    if not grid.connected(start, goal, radius_m):  # no search could join them: skip its time limit
        return done(None, "no_path")
    solved = _ompl_solve(grid, start, goal, radius_m, cfg)
    if solved is None:
        return done(None, "no_path")
    raw, simplified = solved
    # OMPL's endpoints are the given start and goal; pin them bit-exact.
    raw[0], raw[-1] = start, goal
    simplified[0], simplified[-1] = start, goal
    for candidate in (simplified, raw):
        # Shortcut to any point along the path, not only its vertices: a point every 2 cells.
        dense = _densify(candidate, 2.0 * grid.resolution_m)
        path = _shortcut(grid, dense, radius_m) if np.all(grid.free(dense, radius_m)) else None
        if path is None:
            path = _shortcut(grid, candidate, radius_m)
        if path is not None and _edges_free(grid, path, radius_m):
            if previous is not None:
                previous.append(path)
            return done(path, "ok")
    # OMPL's motion checks sample other points than segment_free: a corner of a blocked cell clipped
    # between its samples can split the two. Densify the raw path and shortcut that instead.
    dense = _densify(raw, 0.5 * grid.resolution_m)
    if np.all(grid.free(dense, radius_m)):
        path = _shortcut_forward(grid, dense, radius_m)
        if path is not None and _edges_free(grid, path, radius_m):
            if previous is not None:
                previous.append(path)
            return done(path, "ok")
    return done(None, "no_path")


def retime_base_path(
    waypoints: NDArray[np.floating],
    start_yaw: float,
    end_yaw: float | None,
    fps: float,
    v_max: float,
    w_max: float,
    a_max: float,
    alpha_max: float,
    holonomic: bool = False,
) -> FloatArray:
    """Base trajectory (N, 3) of world ``(x, y, yaw)`` samples at ``fps`` along xy ``waypoints`` (K, 2).

    Turn in place to face each edge, drive it straight, and finally turn to ``end_yaw`` (None: keep
    the last heading). ``holonomic`` (a base that moves sideways): drive each edge straight at whatever
    heading while turning from ``start_yaw`` to ``end_yaw`` at the same time, the last edge at ``end_yaw``
    (:func:`~services.geometry.motion.drive_while_turning`), no turn in place. Each primitive is
    rest-to-rest with trapezoidal limits (v_max, a_max for translation; w_max, alpha_max for rotation).
    Row 0 is the start pose ``(waypoints[0], start_yaw)``, the last row is exactly the goal position;
    yaw is unwrapped (continuous).
    """
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) == 0:
        raise PlanningInputError(f"waypoints must be a non-empty (K, 2) array, got shape {wp.shape}")
    if not min(fps, v_max, w_max, a_max, alpha_max) > 0:
        raise PlanningInputError(
            "fps, v_max, w_max, a_max, alpha_max must all be > 0, got "
            f"{fps}, {v_max}, {w_max}, {a_max}, {alpha_max}"
        )
    pts = [(float(x), float(y)) for x, y in wp]
    if holonomic:
        traj = drive_while_turning(pts, start_yaw, end_yaw, fps, v_max, w_max, a_max, alpha_max)
    else:
        traj = turn_drive_turn(pts, start_yaw, end_yaw, fps, v_max, w_max, a_max, alpha_max, pause_s=0.0)
    start = np.array([wp[0, 0], wp[0, 1], start_yaw])
    if not np.allclose(traj[0], start, rtol=0.0, atol=1e-12):
        traj = np.vstack([start, traj])
    traj[-1, :2] = wp[-1]
    traj[:, 2] = np.unwrap(traj[:, 2])
    return traj
