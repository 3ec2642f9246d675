"""Motion profiles: time scalings (minimum jerk, trapezoids), angle wrapping, turn-drive-turn base motion and
pose interpolation. Pure functions of numbers; the simulator's scripted demos and the planner share them.

All base poses are ``(x, y, yaw)`` in the world frame; SE(3) poses are 4x4 ``T_world_*`` matrices.
Functions return per-frame samples at a fixed rate.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

FloatArray = NDArray[np.float64]


# peak speed of the minimum-jerk profile over its mean (the largest of d min_jerk / ds, at s = 1/2)
MIN_JERK_PEAK = 1.875


def min_jerk(s: ArrayLike) -> FloatArray:
    """Minimum-jerk time scaling 10s^3 - 15s^4 + 6s^5 on [0, 1] (clipped; zero velocity and acceleration at
    the ends)."""
    x = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    # this order of operations, to the last bit: what the planner's profiles (drift, cycloid, closed chain)
    # were measured with
    return np.asarray(x**3 * (10.0 - 15.0 * x + 6.0 * x * x))


def trapezoid_duration(distance: float, v_max: float, a_max: float) -> float:
    """Time of a rest-to-rest trapezoidal (or triangular) velocity profile over ``distance``."""
    d = abs(distance)
    if d < 1e-12:
        return 0.0
    if d <= v_max**2 / a_max:
        return 2.0 * math.sqrt(d / a_max)
    return d / v_max + v_max / a_max


def trapezoid_progress(t: NDArray[np.floating], distance: float, v_max: float, a_max: float) -> FloatArray:
    """Travelled fraction in [0, 1] at times ``t`` of the profile of :func:`trapezoid_duration`."""
    d = abs(distance)
    T = trapezoid_duration(d, v_max, a_max)
    if T == 0.0:
        return np.ones_like(t)
    t = np.clip(t, 0.0, T)
    if d <= v_max**2 / a_max:
        s = np.where(t < T / 2, 0.5 * a_max * t**2, d - 0.5 * a_max * (T - t) ** 2)
    else:
        ta = v_max / a_max
        s = np.where(
            t < ta,
            0.5 * a_max * t**2,
            np.where(t < T - ta, 0.5 * a_max * ta**2 + v_max * (t - ta), d - 0.5 * a_max * (T - t) ** 2),
        )
    return s / d


def wrap_angle(a: FloatArray | float) -> FloatArray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _trapezoid_samples(distance: float, v_max: float, a_max: float, dt: float) -> FloatArray:
    """Progress in [0, 1] of the rest-to-rest trapezoid over ``distance`` at the samples ``dt, 2 dt, ...``
    up to its end (the last sample at or past it); empty when there is nothing to move."""
    T = trapezoid_duration(distance, v_max, a_max)
    t = np.arange(1, int(math.ceil(T / dt)) + 1) * dt
    return trapezoid_progress(t, distance, v_max, a_max)


def turn_drive_turn(
    waypoints: list[tuple[float, float]],
    start_yaw: float,
    end_yaw: float | None,
    fps: float,
    v_max: float,
    w_max: float,
    a_max: float,
    alpha_max: float,
    pause_s: float = 0.25,
) -> FloatArray:
    """Base trajectory (N, 3) through xy ``waypoints``: turn in place, drive straight, repeat; final turn.

    Each primitive is rest-to-rest with trapezoidal velocity limits; a short pause between
    primitives mimics a teleoperator switching from rotation to translation.
    """
    dt = 1.0 / fps
    out: list[FloatArray] = []
    x, y = waypoints[0]
    yaw = start_yaw
    pause = np.zeros((int(round(pause_s * fps)), 3))

    def emit_turn(target: float) -> None:
        nonlocal yaw
        dyaw = float(wrap_angle(target - yaw))
        s = _trapezoid_samples(dyaw, w_max, alpha_max, dt)
        if len(s) == 0:
            return
        seg = np.column_stack([np.full_like(s, x), np.full_like(s, y), yaw + s * dyaw])
        out.append(seg)
        out.append(pause + seg[-1])
        yaw = float(seg[-1, 2])

    for nx, ny in waypoints[1:]:
        dist = math.hypot(nx - x, ny - y)
        if dist < 1e-6:
            continue
        emit_turn(math.atan2(ny - y, nx - x))
        s = _trapezoid_samples(dist, v_max, a_max, dt)
        seg = np.column_stack([x + s * (nx - x), y + s * (ny - y), np.full_like(s, yaw)])
        out.append(seg)
        out.append(pause + seg[-1])
        x, y = nx, ny
    if end_yaw is not None:
        emit_turn(end_yaw)
    if not out:
        return np.array([[x, y, yaw]])
    traj = np.concatenate(out)
    traj[:, 2] = np.unwrap(traj[:, 2])
    return traj


def drive_while_turning(
    waypoints: list[tuple[float, float]],
    start_yaw: float,
    end_yaw: float | None,
    fps: float,
    v_max: float,
    w_max: float,
    a_max: float,
    alpha_max: float,
) -> FloatArray:
    """Holonomic base trajectory (N, 3) through xy ``waypoints``: each edge driven straight whatever the
    heading (rest-to-rest trapezoids, as :func:`turn_drive_turn`'s drives), while one rest-to-rest turn from
    ``start_yaw`` to ``end_yaw`` (None: keep the start heading) runs during every edge but the last; the
    last edge (the straight-in leg to furniture) is driven at ``end_yaw``. Where the turn takes longer than
    those edges, the base waits at the last edge's start until it is done; a path of one edge turns while
    it drives that edge.

    Row 0 is the first sample after the start (as :func:`turn_drive_turn`); yaw is unwrapped."""
    dt = 1.0 / fps
    segments: list[FloatArray] = []
    x, y = waypoints[0]
    for nx, ny in waypoints[1:]:
        dist = math.hypot(nx - x, ny - y)
        if dist < 1e-6:
            continue
        s = _trapezoid_samples(dist, v_max, a_max, dt)
        segments.append(np.column_stack([x + s * (nx - x), y + s * (ny - y)]))
        x, y = nx, ny
    dyaw = 0.0 if end_yaw is None else float(wrap_angle(end_yaw - start_yaw))
    n_turn = len(_trapezoid_samples(dyaw, w_max, alpha_max, dt))
    before = segments[:-1] if len(segments) > 1 else segments
    after = segments[-1:] if len(segments) > 1 else []
    xy = np.concatenate(before) if before else np.empty((0, 2))
    if len(xy) < n_turn:  # wait where the turning part ends for the turn to finish
        hold = xy[-1] if len(xy) else np.array(waypoints[0], dtype=float)
        xy = np.vstack([xy, np.tile(hold, (n_turn - len(xy), 1))])
    if len(xy) == 0 and not after:
        return np.array([[x, y, start_yaw]])
    t = np.arange(1, len(xy) + 1) * dt
    yaw = start_yaw + trapezoid_progress(t, dyaw, w_max, alpha_max) * dyaw
    rows = [np.column_stack([xy, yaw])]
    if after:
        rows.append(np.column_stack([after[0], np.full(len(after[0]), start_yaw + dyaw)]))
    return np.concatenate(rows)


def interpolate_poses(T_a: FloatArray, T_b: FloatArray, s: FloatArray) -> FloatArray:
    """(N, 4, 4) poses between ``T_a`` and ``T_b``: linear translation, slerp rotation, at fractions ``s``."""
    rots = Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]]))
    slerp = Slerp([0.0, 1.0], rots)
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    out = np.tile(np.eye(4), (len(s), 1, 1))
    out[:, :3, :3] = slerp(s).as_matrix()
    out[:, :3, 3] = T_a[:3, 3] + s[:, None] * (T_b[:3, 3] - T_a[:3, 3])
    return out
