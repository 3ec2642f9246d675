"""Pure geometry of Corrective State Expansion (paper appendix "Corrective State Expansion").

Frames and units: the world frame ``W`` is z up, metres, radians. Poses are 4x4 homogeneous matrices
``T_<to>_<from>`` (``T_world_obj`` maps object coordinates into the world, the paper's ``T^o_W``); stacks
are (..., 4, 4) and broadcast. Planar points ``p_world_*`` are world ``(x, y)`` (a third entry, if given,
is ignored); planar base poses ``b_world_*`` are ``(x, y, psi)``. A yaw is a rotation about world z.

Two forms of the paper's expansion live here; nothing here touches a robot, a scene or a file:

* Object State Expansion (eqs. perturb_sample, perturb_delta, perturb_ee, perturb_feas):
  :func:`group_pivot`, :func:`sample_object_perturbation`, :func:`perturbation_transform`,
  :func:`perturb_targets`, :func:`ose_accepted`, :func:`select_ose_candidate`.
* Robot State Expansion, navigation phase (eqs. cone_sample, corotate and the start-yaw rule):
  :func:`sample_cone_start`, :func:`stratified_cone_starts`, :func:`co_rotation_yaw`,
  :func:`rotate_about`, :func:`rotate_base_about`, :func:`co_rotate`, :func:`head_target_angle`,
  :func:`start_yaw`.

The arm drift and the cone-cycloid approach are in :mod:`services.expansion.drift` and
:mod:`services.expansion.cycloid`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.transforms import invert, pose, rot_z, wrap_angle

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Below this a distance (m) is treated as zero: a heading or a bearing is undefined there.
_TINY_M = 1e-9


class ExpansionError(ValueError):
    """Bad Corrective State Expansion configuration or input shapes; the message says what to fix."""


def _planar(p: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] not in (2, 3):
        raise ExpansionError(f"{name} must be a planar point (x, y) or (x, y, z), got shape {a.shape}")
    return a[:2].copy()


def _range(r: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(r, dtype=np.float64)
    if a.shape[-1:] != (2,) or not np.all(np.isfinite(a)) or np.any(a[..., 0] > a[..., 1]):
        raise ExpansionError(f"{name} must be finite (low, high) pairs with low <= high, got {a.tolist()}")
    return a


# --------------------------------------------------------------------------------------------------
# Object State Expansion
# --------------------------------------------------------------------------------------------------


def group_pivot(T_world_objs: ArrayLike) -> FloatArray:
    """``p_piv``: the centroid of the grouped objects' world positions, (3,).

    ``T_world_objs`` is one object pose (4, 4) or the group's poses (M, 4, 4), all in the world frame.
    """
    T = np.asarray(T_world_objs, dtype=np.float64)
    if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3) or (T.ndim == 3 and len(T) == 0):
        raise ExpansionError(f"T_world_objs must be (4, 4) or a non-empty (M, 4, 4), got {T.shape}")
    return np.asarray(T.reshape(-1, 4, 4)[:, :3, 3].mean(axis=0))


def sample_object_perturbation(
    rng: np.random.Generator, translation_range: ArrayLike, yaw_range: ArrayLike
) -> tuple[FloatArray, float]:
    """Eq. (perturb_sample): ``(dx, dy, dz) ~ U(R_t)``, ``dpsi ~ U(R_psi)``.

    ``translation_range`` is ``R_t`` as three (low, high) pairs, metres, one per axis (x, y, z) of the
    frame the perturbation is applied in (see :func:`perturbation_transform`); the ranges may be
    asymmetric (e.g. ``(-0.05, 0.15)``) and a degenerate pair ``(a, a)`` fixes that axis. ``yaw_range``
    is ``R_psi`` as one (low, high) pair, radians. Returns ``(dp, dpsi)`` with ``dp`` of shape (3,).
    """
    t = _range(translation_range, "translation_range")
    y = _range(yaw_range, "yaw_range")
    if t.shape != (3, 2) or y.shape != (2,):
        raise ExpansionError(
            f"translation_range must be (3, 2) and yaw_range (2,), got {t.shape} and {y.shape}"
        )
    dp = rng.uniform(t[:, 0], t[:, 1])
    dpsi = float(rng.uniform(y[0], y[1]))
    return np.asarray(dp, dtype=np.float64), dpsi


def perturbation_transform(
    dp: ArrayLike,
    dpsi: float,
    p_world_pivot: ArrayLike,
    frame: Literal["world", "base"] = "world",
    T_world_base: ArrayLike | None = None,
) -> FloatArray:
    """Eq. (perturb_delta): the rigid world-frame transform ``Delta`` (4, 4) about the pivot.

    ``frame="world"`` (the paper's default): ``Delta = [[R_z(dpsi), p_piv + dp - R_z(dpsi) p_piv],
    [0, 1]]`` with ``dp`` and ``p_piv`` (``p_world_pivot``) in world coordinates: ``Delta`` turns
    everything by ``dpsi`` about the vertical axis through the pivot, then shifts it by ``dp`` (the
    pivot lands on ``p_piv + dp``, distances to the pivot are kept).

    ``frame="base"``: the same equation written in the parked base frame ``T_world_base`` (required):
    ``dp`` is a base-frame offset (x forward, y left of the robot) and the yaw is about the base z
    axis; the result is returned as the world-frame ``Delta = T_world_base Delta_base T_world_base^-1``.
    The paper only says "optionally the base frame"; reading it as the equation expressed in base
    coordinates is our choice. For a planar base (z up) this equals the world form with
    ``dp_world = R_world_base dp``.
    """
    d = np.asarray(dp, dtype=np.float64)
    p_piv = np.asarray(p_world_pivot, dtype=np.float64)
    if d.shape != (3,) or p_piv.shape != (3,):
        raise ExpansionError(f"dp and p_world_pivot must be (3,), got {d.shape} and {p_piv.shape}")
    if frame == "world":
        R = rot_z(float(dpsi))
        return pose(R, p_piv + d - R @ p_piv)
    if frame == "base":
        if T_world_base is None:
            raise ExpansionError("frame='base' needs T_world_base (the parked base pose)")
        T_wb = np.asarray(T_world_base, dtype=np.float64)
        if T_wb.shape != (4, 4):
            raise ExpansionError(f"T_world_base must be (4, 4), got {T_wb.shape}")
        T_bw = invert(T_wb)
        p_base_pivot = T_bw[:3, :3] @ p_piv + T_bw[:3, 3]
        Delta_base = perturbation_transform(d, dpsi, p_base_pivot, "world")
        return np.asarray(T_wb @ Delta_base @ T_bw)
    raise ExpansionError(f"frame must be 'world' or 'base', got {frame!r}")


def perturb_targets(
    Delta_world: ArrayLike, T_world_obj: ArrayLike, T_world_ee: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Eq. (perturb_ee): ``T~^o_W = Delta T^o_W`` and ``T^{E_k}_W = T~^o_W T^{E_k}_o``.

    ``T^{E_k}_o = (T^o_W)^-1 T^{E_k}_W`` is the constant object-relative grasp, read from the given
    (unperturbed) ``T_world_obj`` and ``T_world_ee``; so every end-effector target keeps its pose in the
    object frame and equals ``Delta T_world_ee``. Shapes broadcast: one object pose (4, 4) with several
    EE targets (K, 4, 4) (the arms), or per-frame stacks (N, 4, 4) of both (a replay segment). Other
    objects of the group move by ``Delta`` too: ``Delta @ T_world_other``.

    Returns ``(T_world_obj_new, T_world_ee_new)``.
    """
    D = np.asarray(Delta_world, dtype=np.float64)
    T_o = np.asarray(T_world_obj, dtype=np.float64)
    T_e = np.asarray(T_world_ee, dtype=np.float64)
    if D.shape != (4, 4) or T_o.shape[-2:] != (4, 4) or T_e.shape[-2:] != (4, 4):
        raise ExpansionError(
            f"Delta_world must be (4, 4), T_world_obj and T_world_ee (..., 4, 4); got "
            f"{D.shape}, {T_o.shape}, {T_e.shape}"
        )
    T_obj_ee = invert(T_o) @ T_e
    T_world_obj_new = D @ T_o
    return np.asarray(T_world_obj_new), np.asarray(T_world_obj_new @ T_obj_ee)


def ose_accepted(
    position_errors: ArrayLike,
    rotation_errors: ArrayLike,
    collision_free: ArrayLike,
    eps_p: ArrayLike,
    eps_R: ArrayLike,
) -> BoolArray:
    """Eq. (perturb_feas): ``1_feas = prod_{k in K} 1[e_p,k <= eps_p] 1[e_R,k <= eps_R] 1[collision-free]``.

    ``position_errors`` (..., K) are ``||p^{E_k,*}_W - p^{E_k}_W||`` (m) and ``rotation_errors`` (..., K)
    the angles ``arccos((tr(R^{E_k,*T}_W R^{E_k}_W) - 1) / 2)`` (rad) of the IK-achieved versus target
    EE poses, one column per tracked arm ``k in K`` (compute both with
    :func:`services.geometry.transforms.pose_error`); leading axes index candidates. ``collision_free``
    (...) is the collision flag. ``eps_p``/``eps_R`` are scalars or per-arm (K,) thresholds. A NaN error
    (IK gave nothing) rejects; an empty arm set ``K`` leaves only the collision test (an empty product
    is 1). Returns a bool array of the leading shape.
    """
    e_p = np.asarray(position_errors, dtype=np.float64)
    e_R = np.asarray(rotation_errors, dtype=np.float64)
    if e_p.shape != e_R.shape or e_p.ndim < 1:
        raise ExpansionError(
            f"position_errors and rotation_errors must share a shape (..., K), got {e_p.shape}, {e_R.shape}"
        )
    within = (e_p <= np.asarray(eps_p, dtype=np.float64)) & (e_R <= np.asarray(eps_R, dtype=np.float64))
    return np.asarray(np.all(within, axis=-1) & np.asarray(collision_free, dtype=bool))


def select_ose_candidate(
    position_errors: ArrayLike,
    rotation_errors: ArrayLike,
    collision_free: ArrayLike,
    eps_p: ArrayLike,
    eps_R: ArrayLike,
) -> int | None:
    """Index of the accepted candidate (eq. perturb_feas) with the smallest worst-arm position error
    ``max_k ||p^{E_k,*}_W - p^{E_k}_W||``, or None when no candidate is accepted.

    Arguments as :func:`ose_accepted` with shapes (M, K), (M, K), (M,); ties go to the lower index (the
    earlier sample), which keeps the choice deterministic for a seeded sampler.
    """
    e_p = np.asarray(position_errors, dtype=np.float64)
    if e_p.ndim != 2:
        raise ExpansionError(f"position_errors must be (M candidates, K arms), got {e_p.shape}")
    ok = ose_accepted(e_p, rotation_errors, collision_free, eps_p, eps_R)
    if not np.any(ok):
        return None
    worst = np.max(e_p, axis=1, initial=0.0)
    return int(np.argmin(np.where(ok, worst, np.inf)))


# --------------------------------------------------------------------------------------------------
# Robot State Expansion, navigation phase
# --------------------------------------------------------------------------------------------------


def _cone_axis_angle(d_world_app: ArrayLike) -> float:
    d = _planar(d_world_app, "d_world_app")
    if float(np.hypot(d[0], d[1])) < _TINY_M:
        raise ExpansionError("d_world_app (the approach direction) must be a non-zero planar vector")
    # the cone opens backward: its axis is -d_app
    return math.atan2(-d[1], -d[0])


def _check_cone(R: float, alpha: float) -> None:
    if not (R > 0.0 and math.isfinite(R)):
        raise ExpansionError(f"cone radius R must be positive and finite, got {R}")
    if not (0.0 <= alpha <= math.pi):
        raise ExpansionError(f"cone half-angle alpha must lie in [0, pi] rad, got {alpha}")


def _cone_points(p_e: FloatArray, phi0: float, R: float, u: FloatArray, dtheta: FloatArray) -> FloatArray:
    phi = phi0 + dtheta
    rho = R * np.sqrt(u)
    return np.asarray(p_e + rho[..., None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1))


def sample_cone_start(
    rng: np.random.Generator,
    p_world_end: ArrayLike,
    d_world_app: ArrayLike,
    R: float,
    alpha: float,
    size: int | None = None,
) -> FloatArray:
    """Eq. (cone_sample): a new navigation start ``p_s`` area-uniform in the planar cone (circular
    sector) of radius ``R`` (m) and half-angle ``alpha`` (rad) with apex the navigation endpoint
    ``p_e = p_world_end`` and axis ``-d_app`` (behind the approach direction ``d_world_app``):

        p_s = p_e + R sqrt(u) [cos phi, sin phi],  u ~ U(0, 1),
        phi = atan2(-d_app,y, -d_app,x) + dtheta,  dtheta ~ U(-alpha, alpha).

    ``sqrt(u)`` makes the density uniform in area (the sector's area within radius rho grows as
    rho^2). ``d_world_app`` is the planar direction the base travels in on arrival (usually the
    endpoint heading ``[cos psi_e, sin psi_e]``); it need not be unit length. Returns (2,) world xy, or
    (size, 2) when ``size`` is given.
    """
    _check_cone(R, alpha)
    p_e = _planar(p_world_end, "p_world_end")
    phi0 = _cone_axis_angle(d_world_app)
    u = np.asarray(rng.uniform(0.0, 1.0, size), dtype=np.float64)
    dtheta = np.asarray(rng.uniform(-alpha, alpha, size), dtype=np.float64)
    return _cone_points(p_e, phi0, R, u, dtheta)


def stratified_cone_starts(
    rng: np.random.Generator,
    p_world_end: ArrayLike,
    d_world_app: ArrayLike,
    R: float,
    alpha: float,
    n_radial: int,
    n_angular: int,
) -> FloatArray:
    """The "stratified cone" of the method section: ``n_radial * n_angular`` starts, one drawn per
    cell of an even grid over ``(u, dtheta)`` of eq. (cone_sample) (jittered stratification).

    Each cell is an equal-area piece of the sector (area is linear in ``u`` and ``dtheta``), so the set is
    area-uniform like :func:`sample_cone_start` but covers the cone evenly for small counts. The paper
    names the stratification without its layout; the (u, dtheta) grid is our choice. Returns
    (n_radial * n_angular, 2) world xy, radial-major order.
    """
    _check_cone(R, alpha)
    if n_radial < 1 or n_angular < 1:
        raise ExpansionError(f"n_radial and n_angular must be >= 1, got {n_radial}, {n_angular}")
    p_e = _planar(p_world_end, "p_world_end")
    phi0 = _cone_axis_angle(d_world_app)
    i, j = np.meshgrid(np.arange(n_radial), np.arange(n_angular), indexing="ij")
    u = (i.ravel() + rng.uniform(0.0, 1.0, i.size)) / n_radial
    frac = (j.ravel() + rng.uniform(0.0, 1.0, j.size)) / n_angular
    return _cone_points(p_e, phi0, R, np.asarray(u), np.asarray(-alpha + 2.0 * alpha * frac))


def co_rotation_yaw(
    p_world_start: ArrayLike, p_world_obj: ArrayLike, p_world_end: ArrayLike, psi_end: float
) -> float | None:
    """Eq. (corotate): the yaw ``dpsi`` (rad, in [-pi, pi)) that co-rotates the object, the navigation
    endpoint ``(p_e, psi_e)`` and the EE targets about ``p_o`` so that, driving straight from ``p_s``,
    the base arrives at the rotated endpoint heading along its path.

    With ``D = ||p_s - p_o||``, ``r = ||p_e - p_o||``, ``alpha0 = atan2(p_e - p_o)``, ``C = psi_e - alpha0``
    and ``varphi = atan2(p_o,y - p_s,y, p_s,x - p_o,x)``, the orbit angle ``alpha*`` of the rotated
    endpoint solves ``sin(alpha* + C + varphi) = r sin C / D`` and ``dpsi = wrap(alpha* - alpha0)``. The
    rotated endpoint ``p_o + r [cos alpha*, sin alpha*]`` with yaw ``alpha* + C`` then lies on the ray
    from ``p_s`` along that yaw (the object-relative endpoint pose is unchanged by the co-rotation).

    Of the two roots ``asin(.)`` and ``pi - asin(.)``, the forward-facing one is the one whose rotated
    endpoint lies ahead of ``p_s`` along the arrival heading (the other makes the robot drive in
    reverse). For ``D > r`` exactly one root is forward; for ``D < r`` both can be, and we take the
    smaller ``|dpsi|`` (the object moves least from its validated placement) -- the paper does not
    cover that case. Returns None when no forward root exists (``|r sin C / D| > 1``, ``p_s`` on
    ``p_o``, or ``p_s`` on the rotated endpoint): reject that start.

    Inputs: world ``(x, y)`` of the start ``p_s``, the object ``p_o`` and the endpoint ``p_e``, and the
    endpoint's base yaw ``psi_end`` (rad).
    """
    p_s = _planar(p_world_start, "p_world_start")
    p_o = _planar(p_world_obj, "p_world_obj")
    p_e = _planar(p_world_end, "p_world_end")
    D = float(np.linalg.norm(p_s - p_o))
    r = float(np.linalg.norm(p_e - p_o))
    if D < _TINY_M:
        return None
    alpha0 = math.atan2(p_e[1] - p_o[1], p_e[0] - p_o[0])
    C = float(psi_end) - alpha0
    varphi = math.atan2(p_o[1] - p_s[1], p_s[0] - p_o[0])
    s = r * math.sin(C) / D
    if abs(s) > 1.0 + 1e-12:
        return None
    base = math.asin(max(-1.0, min(1.0, s)))
    best: tuple[float, float] | None = None
    for x in (base, math.pi - base):
        alpha_star = x - C - varphi
        p_end_rot = p_o + r * np.array([math.cos(alpha_star), math.sin(alpha_star)])
        heading = np.array([math.cos(alpha_star + C), math.sin(alpha_star + C)])
        ahead = float(heading @ (p_end_rot - p_s))
        if ahead <= _TINY_M:
            continue
        dpsi = float(wrap_angle(alpha_star - alpha0))
        if best is None or abs(dpsi) < abs(best[0]):
            best = (dpsi, ahead)
    return None if best is None else best[0]


def rotate_about(T_world_x: ArrayLike, p_world_pivot: ArrayLike, yaw: float) -> FloatArray:
    """``R_z(yaw)`` about the vertical axis through ``p_world_pivot``, applied on the left of world
    poses ``T_world_x`` (4, 4) or (..., 4, 4): ``[[R_z, p - R_z p], [0, 1]] T_world_x``. Heights are
    unchanged, so only the pivot's xy matters (a 2- or 3-vector)."""
    p = _planar(p_world_pivot, "p_world_pivot")
    R = rot_z(float(yaw))
    p3 = np.array([p[0], p[1], 0.0])
    A = pose(R, p3 - R @ p3)
    T = np.asarray(T_world_x, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ExpansionError(f"T_world_x must be (..., 4, 4), got {T.shape}")
    return np.asarray(A @ T)


def rotate_base_about(b_world: ArrayLike, p_world_pivot: ArrayLike, yaw: float) -> FloatArray:
    """The planar counterpart of :func:`rotate_about` for a base pose ``(x, y, psi)``: the position turns
    about the pivot and ``psi`` gains ``yaw`` (wrapped to [-pi, pi))."""
    b = np.asarray(b_world, dtype=np.float64)
    if b.shape != (3,):
        raise ExpansionError(f"b_world must be (x, y, psi), got shape {b.shape}")
    p = _planar(p_world_pivot, "p_world_pivot")
    xy = p + rot_z(float(yaw))[:2, :2] @ (b[:2] - p)
    return np.array([xy[0], xy[1], float(wrap_angle(b[2] + yaw))])


def co_rotate(
    dpsi: float, p_world_obj: ArrayLike, T_world_obj: ArrayLike, b_world_end: ArrayLike, T_world_ee: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Advance the object, the navigation endpoint and the EE targets by ``R_z(dpsi)`` about ``p_o``
    (``p_world_obj``), as eq. (corotate) prescribes; their poses relative to one another are unchanged.

    ``T_world_obj`` (4, 4) or stack, ``b_world_end`` ``(x, y, psi)``, ``T_world_ee`` (..., 4, 4) (both arms,
    and any per-frame replay targets). Returns ``(T_world_obj, b_world_end, T_world_ee)`` rotated.
    """
    return (
        rotate_about(T_world_obj, p_world_obj, dpsi),
        rotate_base_about(b_world_end, p_world_obj, dpsi),
        rotate_about(T_world_ee, p_world_obj, dpsi),
    )


def head_target_angle(
    p_world_start: ArrayLike,
    psi: ArrayLike,
    p_world_obj: ArrayLike,
    p_base_head: ArrayLike = (0.0, 0.0, 0.0),
    d_base_head: ArrayLike = (1.0, 0.0, 0.0),
) -> tuple[FloatArray, FloatArray]:
    """``arccos(d_head^T d_{H->o})`` (rad) for the base at ``p_world_start`` (xy, on the floor) with yaws
    ``psi`` (scalar or (N,)), and the head positions ``p_world_head`` (N, 3).

    The head camera sits at ``p_base_head`` with forward axis ``d_base_head`` in the base frame (the
    carried head posture; the defaults make the planar base heading the head axis, the paper's
    fallback). ``d_head = R_z(psi) d_base_head``, ``d_{H->o} = normalize(p_o - p_head)``, with
    ``p_world_obj`` a 3-vector (its height matters for a tilted head).
    """
    p_s = _planar(p_world_start, "p_world_start")
    p_o = np.asarray(p_world_obj, dtype=np.float64)
    h = np.asarray(p_base_head, dtype=np.float64)
    d = np.asarray(d_base_head, dtype=np.float64)
    if p_o.shape != (3,) or h.shape != (3,) or d.shape != (3,) or float(np.linalg.norm(d)) < _TINY_M:
        raise ExpansionError("p_world_obj, p_base_head and a non-zero d_base_head must be 3-vectors")
    yaw = np.atleast_1d(np.asarray(psi, dtype=np.float64))
    c, s = np.cos(yaw), np.sin(yaw)
    p_head = np.stack([p_s[0] + c * h[0] - s * h[1], p_s[1] + s * h[0] + c * h[1], np.full_like(c, h[2])], -1)
    d_head = np.stack([c * d[0] - s * d[1], s * d[0] + c * d[1], np.full_like(c, d[2])], -1)
    d_head /= np.linalg.norm(d)
    to_obj = p_o - p_head
    dist = np.linalg.norm(to_obj, axis=-1)
    cos = np.einsum("ni,ni->n", d_head, to_obj) / np.maximum(dist, _TINY_M)
    return np.asarray(np.arccos(np.clip(cos, -1.0, 1.0))), np.asarray(p_head)


def start_yaw(
    p_world_start: ArrayLike,
    p_world_obj: ArrayLike,
    psi_candidates: ArrayLike,
    theta_max: float,
    p_base_head: ArrayLike = (0.0, 0.0, 0.0),
    d_base_head: ArrayLike = (1.0, 0.0, 0.0),
    ray_clear: Callable[[FloatArray, FloatArray], bool] | None = None,
) -> tuple[float, bool]:
    """The start yaw rule: the first candidate (in the given order) with
    ``1[arccos(d_head^T d_{H->o}) <= theta_max] 1[ray clear] = 1``, returned as ``(psi, True)``.

    ``psi_candidates`` (N,) world yaws (rad); their order is the caller's preference (e.g. the drive
    heading toward the rotated endpoint first, so no turn is needed, or a random permutation for
    diversity). ``ray_clear(p_world_head, p_world_obj) -> bool`` is the occlusion test (a ray cast in
    the scene); None treats every ray as clear. It is only called for candidates that pass the angle
    test. Head geometry as :func:`head_target_angle`.

    Fallback when none qualifies (the paper leaves it open; our choice): the candidate that minimises the
    head-to-object angle, ignoring occlusion, returned as ``(psi, False)``.
    """
    psi = np.atleast_1d(np.asarray(psi_candidates, dtype=np.float64))
    if psi.ndim != 1 or len(psi) == 0:
        raise ExpansionError(f"psi_candidates must be a non-empty (N,) array, got shape {psi.shape}")
    angle, p_head = head_target_angle(p_world_start, psi, p_world_obj, p_base_head, d_base_head)
    p_o = np.asarray(p_world_obj, dtype=np.float64)
    for i in np.flatnonzero(angle <= theta_max):
        if ray_clear is None or ray_clear(p_head[i], p_o):
            return float(psi[i]), True
    return float(psi[int(np.argmin(angle))]), False
