"""Base candidates on SE(2) around the target object: concentric rings crossed by rays (paper appendix,
"Navigation": rings and rays radiating from the source base pose).

Frames and units: world frame (z up, metres, radians); base poses are planar ``(x, y, yaw)``; object
poses are 4x4 ``T_world_obj``. The reference base pose is the source demo's base pose carried rigidly
with the object (:func:`object_relative_base`). Every candidate keeps the object at the same bearing in
its own base frame as the reference pose does, so the arm sees the object from the familiar side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.transforms import relocation, rot_z, wrap_angle, yaw_of

FloatArray = NDArray[np.float64]


MIN_RING_RADIUS_M = 0.2  # no ring of ring_offsets_m comes closer to the object


class BaseCandidateError(ValueError):
    """Bad base-candidate configuration or input shapes."""


@dataclass(frozen=True)
class BaseCandidateConfig:
    """Rings x rays of base candidates: ``rings`` radii evenly spaced over [radius_min_m, radius_max_m]
    (planar object-to-base distance, m), ``rays`` bearings fanned over +-``ray_spread_deg`` about the
    reference pose's bearing from the object; ``include_source`` puts the reference pose itself first.
    ``ring_offsets_m``, when given, replaces the rings: radii at these offsets from the reference pose's own
    distance (a contact whose feasible bases lie close to the demo's, as two hands on one box)."""

    rings: int = 6
    radius_min_m: float = 0.45
    radius_max_m: float = 1.0
    rays: int = 16
    ray_spread_deg: float = 180.0
    include_source: bool = True
    ring_offsets_m: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.rings < 1 or self.rays < 1:
            raise BaseCandidateError(
                f"need rings >= 1 and rays >= 1, got rings={self.rings} rays={self.rays}"
            )
        if not (0.0 < self.radius_min_m <= self.radius_max_m):
            raise BaseCandidateError(
                f"need 0 < radius_min_m <= radius_max_m, got {self.radius_min_m} and {self.radius_max_m}"
            )
        if not (0.0 < self.ray_spread_deg <= 180.0):
            raise BaseCandidateError(f"ray_spread_deg must lie in (0, 180], got {self.ray_spread_deg}")


def _wrap_pi(a: ArrayLike) -> FloatArray:
    """Angles wrapped to (-pi, pi]."""
    return -np.asarray(wrap_angle(-np.asarray(a, dtype=np.float64)))


def object_relative_base(
    T_world_obj_src: ArrayLike, base_src: ArrayLike, T_world_obj_new: ArrayLike
) -> FloatArray:
    """The source base pose ``(x, y, yaw)`` (world) carried rigidly with the object's planar pose change.

    Only the object's xy translation and its yaw change about world z matter: the yaw change is the heading
    of the relocation ``T_world_obj_new (T_world_obj_src)^-1`` (exact for a rotation about z, the closest
    heading otherwise), applied about the object's source xy, which moves to its new xy.
    """
    T_src = np.asarray(T_world_obj_src, dtype=np.float64)
    T_new = np.asarray(T_world_obj_new, dtype=np.float64)
    b = np.asarray(base_src, dtype=np.float64)
    if T_src.shape != (4, 4) or T_new.shape != (4, 4) or b.shape != (3,):
        raise BaseCandidateError(
            f"need 4x4 object poses and a (3,) base pose, got {T_src.shape}, {T_new.shape}, {b.shape}"
        )
    dyaw = yaw_of(relocation(T_new, T_src))
    p = T_new[:2, 3] + rot_z(dyaw)[:2, :2] @ (b[:2] - T_src[:2, 3])
    return np.array([p[0], p[1], float(_wrap_pi(b[2] + dyaw))])


def base_candidates(
    p_obj_xy: ArrayLike, base_ref: ArrayLike, cfg: BaseCandidateConfig | None = None
) -> FloatArray:
    """(K, 3) candidate base poses ``(x, y, yaw)`` (world), yaw in (-pi, pi].

    With ``phi_src`` the bearing of ``base_ref`` from the object and ``beta`` the object's bearing in the
    ``base_ref`` frame: ``base_ref`` first (if ``include_source``), then, ray by ray in order of angular
    distance from ``phi_src`` and ring by ring in order of distance from the reference radius, the pose
    at ``p_obj + r (cos phi, sin phi)`` with yaw ``phi + pi - beta``. K = rings * rays (+ 1), rings the
    number of ``ring_offsets_m`` when given. A full fan
    (spread 180 deg) spaces the rays over the circle without repeating -180/180.
    """
    cfg = BaseCandidateConfig() if cfg is None else cfg
    o = np.asarray(p_obj_xy, dtype=np.float64)
    ref = np.asarray(base_ref, dtype=np.float64)
    if o.shape != (2,) or ref.shape != (3,):
        raise BaseCandidateError(f"need p_obj_xy (2,) and base_ref (3,), got {o.shape} and {ref.shape}")
    rel = ref[:2] - o
    phi_src = math.atan2(rel[1], rel[0])
    r_src = float(np.hypot(rel[0], rel[1]))
    beta = float(_wrap_pi(math.atan2(-rel[1], -rel[0]) - ref[2]))

    spread = math.radians(cfg.ray_spread_deg)
    offsets = np.linspace(-spread, spread, cfg.rays, endpoint=cfg.ray_spread_deg < 180.0)
    offsets = offsets[np.argsort(np.abs(offsets), kind="stable")]
    if cfg.ring_offsets_m is not None:
        radii = np.maximum(r_src + np.asarray(cfg.ring_offsets_m, dtype=np.float64), MIN_RING_RADIUS_M)
    else:
        radii = np.linspace(cfg.radius_min_m, cfg.radius_max_m, cfg.rings)
    radii = radii[np.argsort(np.abs(radii - r_src), kind="stable")]

    phi = np.repeat(phi_src + offsets, len(radii))
    r = np.tile(radii, cfg.rays)
    ring_poses = np.stack(
        [o[0] + r * np.cos(phi), o[1] + r * np.sin(phi), _wrap_pi(phi + np.pi - beta)], axis=1
    )
    if not cfg.include_source:
        return ring_poses
    source = np.array([ref[0], ref[1], float(_wrap_pi(ref[2]))])
    return np.vstack([source[None, :], ring_poses])


def in_bearing_sector(
    cands: ArrayLike, p_obj_xy: ArrayLike, base_ref: ArrayLike, half_width_rad: float
) -> NDArray[np.bool_]:
    """(K,) whether each candidate ``(x, y, yaw)`` stands within ``(-half_width, half_width]`` of
    ``base_ref``'s bearing from the object (world frame). For a rotationally symmetric object tried in
    ``V`` yaw variants, ``half_width = pi / V`` gives each variant the rays nearest its own reference
    bearing: every ray is served by the variant whose relocation puts the demo's object-relative pose
    there, and by no other."""
    c = np.asarray(cands, dtype=np.float64).reshape(-1, 3)
    o = np.asarray(p_obj_xy, dtype=np.float64).reshape(2)
    ref = np.asarray(base_ref, dtype=np.float64).reshape(3)
    phi_ref = math.atan2(ref[1] - o[1], ref[0] - o[0])
    d = _wrap_pi(np.arctan2(c[:, 1] - o[1], c[:, 0] - o[0]) - phi_ref)
    eps = 1e-9  # a ray on the boundary belongs to the sector on its clockwise side only
    return np.asarray((d > -half_width_rad + eps) & (d <= half_width_rad + eps))
