"""Arm drift during navigation (Robot State Expansion, paper appendix "Corrective State Expansion").

"At a random navigation frame we inject bounded Gaussian noise into the arm joints, graduated
proximal-to-distal (small at the shoulder, larger at the wrist), followed by an ease-out recovery back to
the carried pose, with any held object moved rigidly by the corresponding forward-kinematics delta."

Joint vectors are ordered along each arm's chain, shoulder (proximal) first, wrist (distal) last; for two
arms concatenate the chains (and their sigmas). Units: radians for revolute joints (metres for a
prismatic one). Poses are 4x4 world-frame ``T_world_*``. Pure functions: the FK that turns drifted joints
into EE poses is the caller's.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.expansion.geometry import ExpansionError
from services.geometry.motion import MIN_JERK_PEAK, min_jerk

FloatArray = NDArray[np.float64]


def sample_drift_offset(
    rng: np.random.Generator,
    q_carried: ArrayLike,
    sigma: ArrayLike,
    q_lower: ArrayLike,
    q_upper: ArrayLike,
    n_sigma_bound: float = 2.0,
) -> FloatArray:
    """One bounded Gaussian joint offset ``delta`` (n,): ``delta_j ~ N(0, sigma_j^2)`` clipped to
    ``+-n_sigma_bound sigma_j`` (the bound, so it scales with the graduation too), then clipped so that
    ``q_carried + delta`` stays inside ``[q_lower, q_upper]`` (the joint limits).

    ``q_carried`` is the carried posture (must lie within the limits).
    """
    q = np.asarray(q_carried, dtype=np.float64)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), q.shape)
    lo = np.broadcast_to(np.asarray(q_lower, dtype=np.float64), q.shape)
    hi = np.broadcast_to(np.asarray(q_upper, dtype=np.float64), q.shape)
    if q.ndim != 1 or np.any(sig < 0) or not n_sigma_bound >= 0:
        raise ExpansionError("q_carried must be (n,), sigma >= 0 and n_sigma_bound >= 0")
    if np.any(q < lo) or np.any(q > hi):
        raise ExpansionError("q_carried lies outside [q_lower, q_upper]; fix the carried posture or limits")
    bound = n_sigma_bound * sig
    delta = np.clip(rng.normal(0.0, 1.0, q.shape) * sig, -bound, bound)
    return np.asarray(np.clip(q + delta, lo, hi) - q)


# --------------------------------------------------------------------------------------------------
# A drift the joints can follow: the planner's trajectories are held to joint velocity and acceleration
# limits (and the independent checker verifies them), which an instantaneous jump breaks. These give the
# same offset ``delta`` a short onset and a recovery that both start and end at rest.
# --------------------------------------------------------------------------------------------------

# peak |w'| and |w''| of the unit profiles below, per unit amplitude and unit duration
_MIN_JERK_PEAK_V, _MIN_JERK_PEAK_A = MIN_JERK_PEAK, 10.0 / math.sqrt(3.0)
_EASE_OUT_PEAK_V, _EASE_OUT_PEAK_A = 16.0 / 9.0, 12.0


def smooth_ease_out(s: ArrayLike) -> FloatArray:
    """``1 - (1 - s)^3 (1 + 3 s)`` on s in [0, 1] (clipped): an ease-out that starts at rest.

    Its velocity ``12 s (1 - s)^2`` is zero at both ends and peaks early (s = 1/3): a quick start and a
    long deceleration into 1, like :func:`ease_out_cubic`, without that one's velocity jump at s = 0."""
    x = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return np.asarray(1.0 - (1.0 - x) ** 3 * (1.0 + 3.0 * x))


def drift_frames(
    delta: ArrayLike, v_max: ArrayLike, a_max: ArrayLike, fps: float, recovery_s: float
) -> tuple[int, int]:
    """Frames ``(n_onset, n_recovery)`` for an offset ``delta`` (n,) so that the min-jerk onset and the
    :func:`smooth_ease_out` recovery of :func:`drift_envelope` keep every joint within ``v_max`` (n,) and
    ``a_max`` (n,) (rad/s, rad/s^2); the recovery lasts at least ``recovery_s``. At least 1 frame each."""
    d = np.abs(np.asarray(delta, dtype=np.float64))
    v = np.broadcast_to(np.asarray(v_max, dtype=np.float64), d.shape)
    a = np.broadcast_to(np.asarray(a_max, dtype=np.float64), d.shape)
    if np.any(v <= 0) or np.any(a <= 0) or not fps > 0:
        raise ExpansionError("v_max, a_max and fps must be positive")
    t_on = float(np.max(np.maximum(_MIN_JERK_PEAK_V * d / v, np.sqrt(_MIN_JERK_PEAK_A * d / a)), initial=0.0))
    t_rec = float(
        np.max(np.maximum(_EASE_OUT_PEAK_V * d / v, np.sqrt(_EASE_OUT_PEAK_A * d / a)), initial=0.0)
    )
    n_on = max(1, math.ceil(t_on * fps - 1e-9))
    n_rec = max(1, math.ceil(max(t_rec, recovery_s) * fps - 1e-9))
    return n_on, n_rec


def drift_envelope(n_frames: int, inject_frame: int, n_onset: int, n_recovery: int) -> FloatArray:
    """Weights (n_frames,) of the drift offset: 0 before ``inject_frame``; a min-jerk rise to 1 over
    ``n_onset`` frames (1 at ``inject_frame + n_onset``); then ``1 - smooth_ease_out(k / n_recovery)``
    back to exactly 0 at ``inject_frame + n_onset + n_recovery``; 0 after. Every weight is in [0, 1], so
    each frame keeps the bound and the joint limits of the offset it scales."""
    if n_onset < 1 or n_recovery < 1:
        raise ExpansionError(f"n_onset and n_recovery must be >= 1, got {n_onset}, {n_recovery}")
    end = inject_frame + n_onset + n_recovery
    if inject_frame < 0 or end > n_frames - 1:
        raise ExpansionError(
            f"a drift from frame {inject_frame} with {n_onset} + {n_recovery} frames does not end inside "
            f"{n_frames} frames"
        )
    w = np.zeros(n_frames)
    k_on = np.arange(n_onset + 1)
    w[inject_frame : inject_frame + n_onset + 1] = min_jerk(k_on / n_onset)
    k_rec = np.arange(n_recovery + 1)
    w[inject_frame + n_onset : end + 1] = 1.0 - smooth_ease_out(k_rec / n_recovery)
    return w
