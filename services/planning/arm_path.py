"""Arm approach: joint-space RRT-Connect, shortcutting and rest-to-rest time parameterisation.

The paper's "Arm approach" moves the arms from the navigation posture to the
start posture of a contact segment. Everything here lives in joint space: a
state is a vector of ``n`` joint positions (radians, or metres for prismatic
joints) in the order the caller chooses; no frames are involved. Collision
(or any other constraint) enters only through ``is_valid(q) -> bool``.

Edges are straight lines in joint space. An edge counts as valid when every
state interpolated along it at most ``resolution_rad`` apart (infinity norm),
the far end included, is valid (:func:`edge_valid`); every returned path
passes that test edge by edge.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from services.geometry.motion import trapezoid_duration, trapezoid_progress

FloatArray = NDArray[np.float64]
StateValidity = Callable[[FloatArray], bool]


class JointPathError(ValueError):
    """Bad input to the joint-space planner or time parameterisation (shapes, bounds, limits)."""


@dataclass(frozen=True)
class JointPathConfig:
    # the search's budget: state checks (the same answer on a fast, a slow or a busy machine), and a
    # wall-clock cap on top (None checks: time only)
    max_checks: int | None = 15000
    time_limit_s: float = 30.0
    range_rad: float | None = None  # RRT-Connect step (L2 in joint space); None: OMPL's default
    resolution_rad: float = 0.02  # largest step (inf-norm) between two checked states on an edge
    shortcut_rounds: int = 30  # random vertex-to-vertex shortcut attempts after OMPL's simplifier
    seed: int = 0  # seeds OMPL's RNG (as seed + 1: OMPL refuses 0) and the shortcut RNG


@dataclass
class JointPathResult:
    path: FloatArray | None  # (K, n) waypoints, start first, goal last; None unless reason == "ok"
    reason: str  # "ok", "start_invalid", "goal_invalid", "no_path"
    planning_time_s: float
    checks: int  # calls of is_valid made while planning


@dataclass
class ArmBudget:
    """The arm searches' state-check budget: ``full``, or a first pass's reduced ``first_pass`` checks while
    that applies (``PlannerConfig.first_pass_arm_checks``; None: the full budget)."""

    full: JointPathConfig
    first_pass: int | None = None

    @property
    def cfg(self) -> JointPathConfig:
        """The settings an arm search runs with now."""
        jp = self.full
        if self.first_pass is None or (jp.max_checks is not None and jp.max_checks <= self.first_pass):
            return jp
        return replace(jp, max_checks=self.first_pass)

    def spent(self, res: JointPathResult) -> bool:
        """Whether a failed search stopped at a first-pass budget below the full one (worth a retry)."""
        cfg = self.cfg
        return (
            res.reason == "no_path"
            and cfg is not self.full
            and cfg.max_checks is not None
            and res.checks >= cfg.max_checks
        )


def _edge_order(n_steps: int) -> NDArray[np.int64]:
    """Indices 1..n_steps, far end first, then coarse-to-fine (bisection order): collisions in the
    middle of an edge are found after a few checks instead of n/2."""
    k = np.arange(1, n_steps + 1)
    trailing_zeros = np.log2(k & -k).astype(np.int64)
    order = np.lexsort((k, -trailing_zeros))
    out = k[order]
    return np.concatenate([[n_steps], out[out != n_steps]])


def edge_valid(a: FloatArray, b: FloatArray, is_valid: StateValidity, resolution_rad: float) -> bool:
    """True if every state on the straight joint-space edge ``a -> b`` checked at most
    ``resolution_rad`` apart (infinity norm) is valid; ``b`` is checked, ``a`` is not.

    States are ``a + (k / m) (b - a)`` for ``k = 1..m``, ``m = ceil(max|b - a| / resolution_rad)``
    (``b`` itself exactly for ``k = m``); they are checked far end first, then in bisection order.
    """
    if resolution_rad <= 0:
        raise JointPathError(f"resolution_rad must be positive, got {resolution_rad}")
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    delta = b - a
    m = max(1, math.ceil(float(np.max(np.abs(delta), initial=0.0)) / resolution_rad - 1e-12))
    for k in _edge_order(m):
        q = b.copy() if k == m else a + (k / m) * delta
        if not is_valid(q):
            return False
    return True


def _check_vector(name: str, v: FloatArray, n: int) -> FloatArray:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (n,):
        raise JointPathError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise JointPathError(f"{name} must be finite, got {arr}")
    return arr


def _shortcut(
    path: FloatArray, is_valid: StateValidity, resolution_rad: float, rounds: int, rng: np.random.Generator
) -> FloatArray:
    """Random vertex-to-vertex shortcuts: join waypoints i < j - 1 directly when that edge is valid.

    Only removes waypoints (each waypoint is a stop of the rest-to-rest time parameterisation)."""
    for _ in range(rounds):
        if len(path) < 3:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i < 2:
            continue
        if edge_valid(path[i], path[j], is_valid, resolution_rad):
            path = np.concatenate([path[: i + 1], path[j:]])
    return path


def _repair(path: FloatArray, is_valid: StateValidity, resolution_rad: float) -> FloatArray | None:
    """Make every edge pass :func:`edge_valid`: an edge that fails is replaced by its subdivision at
    OMPL's own check spacing (``ceil(L2 / resolution_rad)`` pieces), whose states OMPL's motion
    validator has already found valid. None if a piece still fails."""
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        if edge_valid(a, b, is_valid, resolution_rad):
            out.append(b)
            continue
        m = max(1, math.ceil(float(np.linalg.norm(b - a)) / resolution_rad))
        pieces = a + (np.arange(1, m + 1)[:, None] / m) * (b - a)
        pieces[-1] = b
        prev = a
        for p in pieces:
            if not edge_valid(prev, p, is_valid, resolution_rad):
                return None
            out.append(p)
            prev = p
    return np.asarray(out)


def _ompl_plan(
    q_start: FloatArray,
    q_goal: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    is_valid: StateValidity,
    cfg: JointPathConfig,
    time_limit_s: float,
    exhausted: Callable[[], bool],
) -> FloatArray | None:
    """RRT-Connect + OMPL's simplifier in a real vector space; None if no exact solution before
    ``exhausted()`` (checked every iteration) or ``time_limit_s``."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    n = len(q_start)
    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for j in range(n):
        bounds.setLow(j, float(lower[j]))
        bounds.setHigh(j, float(upper[j]))
    space.setBounds(bounds)
    # OMPL checks an edge at ceil(L2 length / (fraction * max extent)) equal steps: with the segment
    # length equal to resolution_rad every step is <= resolution_rad in L2, hence in inf-norm too.
    extent = float(space.getMaximumExtent())
    space.setLongestValidSegmentFraction(min(cfg.resolution_rad / extent, 1.0 - 1e-9))

    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda s: bool(is_valid(np.array([s[j] for j in range(n)]))))
    si.setup()

    def to_state(q: FloatArray) -> object:
        s = space.allocState()
        for j in range(n):
            s[j] = float(q[j])
        return s

    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(to_state(q_start), to_state(q_goal))

    # Every OMPL RNG draws its seed from one generator when it is constructed; reseeding it before
    # the planner (and its samplers) exist makes the search deterministic. OMPL logs an error when
    # the generator was used before ("already started") although the reseed takes effect.
    previous_level = ou.getLogLevel()
    try:
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(cfg.seed + 1)
        # per-plan Info/Debug lines would flood the logs of a data-generation run
        ou.setLogLevel(ou.LogLevel(max(previous_level.value, ou.LOG_WARN.value)))
        planner = og.RRTConnect(si)
        if cfg.range_rad is not None:
            planner.setRange(cfg.range_rad)
        planner.setProblemDefinition(pdef)
        planner.setup()
        planner.solve(
            ob.plannerOrTerminationCondition(
                ob.timedPlannerTerminationCondition(max(time_limit_s, 1e-3)),
                ob.PlannerTerminationCondition(exhausted),
            )
        )
        if not pdef.hasExactSolution():
            return None
        path = pdef.getSolutionPath()
        simplifier = og.PathSimplifier(si)
        # reduceVertices + partial shortcuts only: simplify() may also B-spline smooth, which adds
        # many waypoints (each one a stop of the rest-to-rest time parameterisation).
        simplifier.reduceVertices(path)
        simplifier.partialShortcutPath(path)
        simplifier.reduceVertices(path)
        out = np.array([[path.getState(i)[j] for j in range(n)] for i in range(path.getStateCount())])
    finally:
        ou.setLogLevel(previous_level)
    return out


def plan_joint_path(
    q_start: FloatArray,
    q_goal: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    is_valid: StateValidity,
    cfg: JointPathConfig | None = None,
    via: Sequence[FloatArray] = (),
) -> JointPathResult:
    """Joint-space path from ``q_start`` to ``q_goal`` within ``[lower, upper]`` whose edges all pass
    :func:`edge_valid` with ``cfg.resolution_rad``.

    The straight edge is tried first (most approaches are short), then two straight edges through each
    of ``via`` in turn (e.g. the arm's carried posture, up and clear of the furniture); otherwise OMPL
    RRT-Connect
    (single-threaded: ``is_valid`` is a Python callback), OMPL's vertex reduction and shortcutting,
    then our seeded random shortcutting. ``is_valid`` receives a fresh numpy copy of each state and
    need not check the bounds (start and goal outside them are rejected here; OMPL samples inside).
    """
    cfg = cfg or JointPathConfig()
    if (
        cfg.resolution_rad <= 0
        or cfg.time_limit_s <= 0
        or cfg.shortcut_rounds < 0
        or (cfg.max_checks is not None and cfg.max_checks <= 0)
    ):
        raise JointPathError(
            f"bad JointPathConfig {cfg}: resolution, time limit and check budget must be positive"
        )
    q_start = np.asarray(q_start, dtype=float)
    if q_start.ndim != 1 or len(q_start) == 0:
        raise JointPathError(f"q_start must be a non-empty vector, got shape {q_start.shape}")
    n = len(q_start)
    q_start = _check_vector("q_start", q_start, n)
    q_goal = _check_vector("q_goal", q_goal, n)
    lower = _check_vector("lower", lower, n)
    upper = _check_vector("upper", upper, n)
    if np.any(lower >= upper):
        raise JointPathError(f"lower limits must be below upper limits: lower={lower}, upper={upper}")

    t0 = time.perf_counter()
    checks = 0

    def counted(q: FloatArray) -> bool:
        nonlocal checks
        checks += 1
        return bool(is_valid(q))

    def result(path: FloatArray | None, reason: str) -> JointPathResult:
        return JointPathResult(path, reason, time.perf_counter() - t0, checks)

    tol = 1e-9
    for q, reason in ((q_start, "start_invalid"), (q_goal, "goal_invalid")):
        if np.any(q < lower - tol) or np.any(q > upper + tol) or not counted(q.copy()):
            return result(None, reason)
    if edge_valid(q_start, q_goal, counted, cfg.resolution_rad):
        return result(np.stack([q_start, q_goal]), "ok")
    for v in via:
        v = _check_vector("via", v, n)
        if np.any(v < lower - tol) or np.any(v > upper + tol) or not counted(v.copy()):
            continue
        if edge_valid(q_start, v, counted, cfg.resolution_rad) and edge_valid(
            v, q_goal, counted, cfg.resolution_rad
        ):
            return result(np.stack([q_start, v, q_goal]), "ok")

    remaining = cfg.time_limit_s - (time.perf_counter() - t0)
    budget = cfg.max_checks
    path = _ompl_plan(
        q_start,
        q_goal,
        lower,
        upper,
        counted,
        cfg,
        remaining,
        (lambda: checks >= budget) if budget is not None else (lambda: False),
    )
    if path is None:
        return result(None, "no_path")
    path[0], path[-1] = q_start, q_goal  # exact ends (OMPL copies them as given)
    path = _shortcut(path, counted, cfg.resolution_rad, cfg.shortcut_rounds, np.random.default_rng(cfg.seed))
    # final pass: every returned edge passes edge_valid (repaired where OMPL's checks differ)
    repaired = _repair(path, counted, cfg.resolution_rad)
    if repaired is None:
        return result(None, "no_path")
    return result(repaired, "ok")


def _edge_profile(delta: FloatArray, v_max: FloatArray, a_max: FloatArray) -> tuple[float, float]:
    """Limits (V, A) of the shared progress s in [0, 1] along one edge: the tightest joint's."""
    moving = np.abs(delta) > 1e-12
    d = np.abs(delta[moving])
    return float(np.min(v_max[moving] / d)), float(np.min(a_max[moving] / d))


def time_parameterize(path: FloatArray, v_max: FloatArray, a_max: FloatArray, fps: float) -> FloatArray:
    """Joint samples (N, n) at ``fps`` along the straight edges of ``path`` (K, n), rest to rest.

    Every edge is one synchronised trapezoidal profile: all joints share the progress
    ``s(t)`` in [0, 1], so the path geometry is unchanged. ``s`` uses
    :func:`trapezoid_progress` over distance 1 with velocity limit ``min_j v_max_j / |dq_j|`` and
    acceleration limit ``min_j a_max_j / |dq_j|``, so every joint keeps its own limits; its
    duration is at least ``max_j trapezoid_duration(|dq_j|, v_max_j, a_max_j)`` (equal when one
    joint is the tightest for both limits). It is stretched to a whole number of frames (slower,
    still within limits) so every waypoint is a sample: row 0 is ``path[0]``, the last row is
    exactly ``path[-1]``.
    """
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or len(path) == 0:
        raise JointPathError(f"path must be (K, n) with K >= 1, got shape {path.shape}")
    n = path.shape[1]
    v_max = _check_vector("v_max", v_max, n)
    a_max = _check_vector("a_max", a_max, n)
    if np.any(v_max <= 0) or np.any(a_max <= 0) or not fps > 0:
        raise JointPathError(
            f"v_max, a_max and fps must be positive (v_max={v_max}, a_max={a_max}, fps={fps})"
        )
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        delta = b - a
        if not np.any(np.abs(delta) > 1e-12):
            continue
        V, A = _edge_profile(delta, v_max, a_max)
        T = trapezoid_duration(1.0, V, A)
        frames = max(1, math.ceil(T * fps - 1e-9))
        stretch = T / (frames / fps)  # <= 1: profile time = stretch * sample time
        t = np.arange(1, frames + 1) / fps
        s = trapezoid_progress(stretch * t, 1.0, V, A)
        seg = a + s[:, None] * delta
        seg[-1] = b
        out.append(seg)
    return np.concatenate(out)


def joint_limits_ok(
    samples: FloatArray,
    fps: float,
    lower: FloatArray,
    upper: FloatArray,
    v_max: FloatArray,
    a_max: FloatArray,
    tol: float = 1e-6,
) -> dict[str, bool | float]:
    """Check joint samples (N, n) at ``fps`` against position, velocity and acceleration limits.

    Velocities are first differences times ``fps``, accelerations second differences times
    ``fps**2``. ``tol`` is absolute for positions and relative for the velocity/acceleration ratios
    (``|v| / v_max <= 1 + tol``). Returns ``position_ok``, ``velocity_ok``, ``acceleration_ok``,
    ``max_velocity_ratio`` and ``max_acceleration_ratio`` (0.0 when too few samples).
    """
    samples = np.asarray(samples, dtype=float)
    if samples.ndim != 2:
        raise JointPathError(f"samples must be (N, n), got shape {samples.shape}")
    n = samples.shape[1]
    lower, upper = _check_vector("lower", lower, n), _check_vector("upper", upper, n)
    v_max, a_max = _check_vector("v_max", v_max, n), _check_vector("a_max", a_max, n)
    if not fps > 0:
        raise JointPathError(f"fps must be positive, got {fps}")
    position_ok = bool(np.all(samples >= lower - tol) and np.all(samples <= upper + tol))
    vel = np.diff(samples, axis=0) * fps
    acc = np.diff(samples, n=2, axis=0) * fps**2
    v_ratio = float(np.max(np.abs(vel) / v_max, initial=0.0))
    a_ratio = float(np.max(np.abs(acc) / a_max, initial=0.0))
    return {
        "position_ok": position_ok,
        "velocity_ok": v_ratio <= 1.0 + tol,
        "acceleration_ok": a_ratio <= 1.0 + tol,
        "max_velocity_ratio": v_ratio,
        "max_acceleration_ratio": a_ratio,
    }
