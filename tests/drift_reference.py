"""The first arm-drift model of Robot State Expansion, kept as test helpers: one bounded Gaussian offset,
graduated shoulder to wrist (:func:`graduated_sigmas`), injected at a frame and recovered along a cubic
ease-out (:func:`arm_drift_profile`), the held object moved rigidly with the hand
(:func:`carried_object_pose`). The planner draws its drift with :mod:`services.expansion.drift`
(min-jerk onset, smooth ease-out: :func:`~services.expansion.drift.drift_frames`); these stay as the
reference the tests check the shared sampler (:func:`~services.expansion.drift.sample_drift_offset`)
against.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.expansion.drift import sample_drift_offset
from services.expansion.geometry import ExpansionError
from services.geometry.transforms import invert

FloatArray = NDArray[np.float64]


def graduated_sigmas(n_joints: int, sigma_proximal: float, sigma_distal: float) -> FloatArray:
    """Per-joint noise scales (n_joints,) graduated proximal-to-distal: a linear ramp from
    ``sigma_proximal`` at the first (shoulder) joint to ``sigma_distal`` at the last (wrist) joint.

    The paper gives the ordering (small at the shoulder, larger at the wrist) but not the profile; the
    linear ramp is our choice. ``0 <= sigma_proximal <= sigma_distal`` is required, so the result is
    non-decreasing along the chain. One joint gets ``sigma_proximal``.
    """
    if n_joints < 1:
        raise ExpansionError(f"n_joints must be >= 1, got {n_joints}")
    if not (0.0 <= sigma_proximal <= sigma_distal and np.isfinite(sigma_distal)):
        raise ExpansionError(
            "drift sigmas must satisfy 0 <= sigma_proximal <= sigma_distal (small at the shoulder, larger "
            f"at the wrist), got {sigma_proximal}, {sigma_distal}"
        )
    return np.linspace(sigma_proximal, sigma_distal, n_joints)


def ease_out_cubic(s: ArrayLike) -> FloatArray:
    """``1 - (1 - s)^3`` on s in [0, 1] (clipped): fast at first, zero velocity at s = 1."""
    x = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return np.asarray(1.0 - (1.0 - x) ** 3)


def arm_drift_profile(
    rng: np.random.Generator,
    n_frames: int,
    q_carried: ArrayLike,
    q_lower: ArrayLike,
    q_upper: ArrayLike,
    sigma: ArrayLike,
    n_recovery: int,
    n_sigma_bound: float = 2.0,
    inject_frame: int | None = None,
) -> FloatArray:
    """Joint offsets (n_frames, n_joints) to add to the carried posture over a navigation segment.

    Frames before ``f = inject_frame`` are zero; at ``f`` the arm jumps to the bounded offset ``delta``
    of :func:`sample_drift_offset`; over the next ``n_recovery`` frames it eases back,
    ``offset(f + k) = delta (1 - ease_out_cubic(k / n_recovery))``, reaching exactly zero at frame
    ``f + n_recovery`` and staying zero after. The recovery decelerates into the carried pose (its step
    shrinks every frame). Because every offset is ``delta`` scaled by a factor in [0, 1], each frame obeys
    the same bound and joint limits as ``delta``.

    ``inject_frame`` None draws ``f`` uniformly from ``[0, n_frames - 1 - n_recovery]``, so the recovery
    always ends inside the segment (the paper says "a random navigation frame"; keeping the recovery
    inside is our choice, so the arm reaches the carried pose before the arm-approach phase). The jump is
    instantaneous, as the paper describes the injection.
    """
    if n_recovery < 1:
        raise ExpansionError(f"n_recovery must be >= 1 frame, got {n_recovery}")
    if n_frames < n_recovery + 1:
        raise ExpansionError(
            f"navigation has {n_frames} frames, too few for a drift with {n_recovery} recovery frames"
        )
    last = n_frames - 1 - n_recovery
    f = int(rng.integers(0, last + 1)) if inject_frame is None else int(inject_frame)
    if not 0 <= f <= last:
        raise ExpansionError(f"inject_frame must lie in [0, {last}] so the recovery ends in the segment")
    delta = sample_drift_offset(rng, q_carried, sigma, q_lower, q_upper, n_sigma_bound)
    out = np.zeros((n_frames, delta.shape[0]))
    k = np.arange(n_recovery + 1)
    out[f : f + n_recovery + 1] = (1.0 - ease_out_cubic(k / n_recovery))[:, None] * delta
    return out


def carried_object_pose(
    T_world_obj: ArrayLike, T_world_ee_nominal: ArrayLike, T_world_ee_drifted: ArrayLike
) -> FloatArray:
    """A held object moved rigidly by the FK delta of its hand:
    ``T_world_obj' = T_world_ee_drifted (T_world_ee_nominal)^-1 T_world_obj``, so its pose in the hand
    frame is unchanged. Per-frame (N, 4, 4) stacks broadcast."""
    return np.asarray(
        np.asarray(T_world_ee_drifted, dtype=np.float64)
        @ invert(T_world_ee_nominal)
        @ np.asarray(T_world_obj, dtype=np.float64)
    )
