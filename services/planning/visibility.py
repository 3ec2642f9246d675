"""Navigation visibility of the target object (paper appendix, eqs. vis_step and vis_cost).

Frames and units: everything is in the world frame (z up, metres, radians). Planar base poses are
``(x, y, yaw)``; head positions ``p_head`` and head forward axes ``d_head`` are world-frame 3-vectors, one
row per retimed step of a base path; ``p_obj`` is the target object's world position.

Per step i (eq. vis_step), with ``h_i`` the unit head forward axis and ``d_i = normalize(p_obj - p_i)``:

    c_i = h_i . d_i,    vis_i = [arccos(c_i) <= theta_max] [c_i >= c_min] [ray_i clear]

Over a path of N steps (eq. vis_cost):

    C_vis = w_rho (1 - rho_vis) + (w_c / 2)(1 - c_bar) + w_f |theta_err| / pi + w_xy L_xy + w_psi Psi_yaw / pi

with rho_vis the visible ratio, c_bar the mean facing cosine, theta_err the terminal facing error of the
last base pose, L_xy the travelled base distance and Psi_yaw the cumulative wrapped yaw change. The
candidate finally committed is the first feasible one or the cheapest (eq. b*, :func:`select_candidate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from services.geometry.transforms import cumulative_yaw, path_length_xy, wrap_angle

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

SelectionPolicy = Literal["min_cost", "first_feasible"]


class VisibilityError(ValueError):
    """Bad visibility input: nonsensical thresholds, mismatched array shapes, zero-length head axes."""


@dataclass(frozen=True)
class VisibilityWeights:
    """Weights of C_vis (eq. vis_cost): w_rho, w_c, w_f, w_xy (per metre), w_psi; open in the paper."""

    w_rho: float = 1.0
    w_c: float = 1.0
    w_f: float = 0.5
    w_xy: float = 0.1
    w_psi: float = 0.1

    def __post_init__(self) -> None:
        for name in ("w_rho", "w_c", "w_f", "w_xy", "w_psi"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise VisibilityError(f"visibility weight {name} must be finite and >= 0, got {v}")


@dataclass(frozen=True)
class VisibilityConfig:
    """Thresholds of eq. vis_step and the weights of eq. vis_cost.

    ``theta_max_rad``: largest angle between head forward axis and head-to-object direction still in view;
    ``c_min``: smallest facing cosine counted as visible; ``occlusion``: ray-cast head -> object.
    """

    theta_max_rad: float
    c_min: float = 0.5
    occlusion: bool = True
    weights: VisibilityWeights = field(default_factory=VisibilityWeights)

    def __post_init__(self) -> None:
        if not (0.0 <= self.theta_max_rad <= math.pi):
            raise VisibilityError(f"theta_max_rad must lie in [0, pi], got {self.theta_max_rad}")
        if not (-1.0 <= self.c_min <= 1.0):
            raise VisibilityError(f"c_min is a cosine and must lie in [-1, 1], got {self.c_min}")

    @classmethod
    def from_camera(
        cls,
        hfov_deg: float,
        fov_margin_deg: float = 5.0,
        c_min: float = 0.5,
        occlusion: bool = True,
        weights: VisibilityWeights | None = None,
    ) -> VisibilityConfig:
        """theta_max = hfov / 2 - margin, from the head camera's horizontal field of view (deg)."""
        if not (0.0 < hfov_deg < 360.0):
            raise VisibilityError(f"camera horizontal FoV must lie in (0, 360) deg, got {hfov_deg}")
        theta_deg = hfov_deg / 2.0 - fov_margin_deg
        if theta_deg < 0.0:
            raise VisibilityError(
                f"fov_margin_deg {fov_margin_deg} exceeds half the camera FoV ({hfov_deg / 2.0} deg); "
                "lower the margin"
            )
        return cls(
            theta_max_rad=math.radians(theta_deg),
            c_min=c_min,
            occlusion=occlusion,
            weights=VisibilityWeights() if weights is None else weights,
        )


def _points(a: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise VisibilityError(f"{name} must be an (N, 3) array, got shape {arr.shape}")
    return arr


def _point(a: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (3,):
        raise VisibilityError(f"{name} must be a 3-vector, got shape {arr.shape}")
    return arr


class OcclusionRaycaster:
    """Line-of-sight tests against a static scene mesh (world frame).

    Uses trimesh's embree-backed intersector (``trimesh.ray.ray_pyembree``, needs ``embreex``) when it is
    importable, else trimesh's pure-numpy triangle intersector (same answers, much slower; needs rtree).
    The embree scene is built lazily on the first query (about 0.3 s for 100k faces), then reused.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        if len(mesh.faces) == 0:
            raise VisibilityError("occlusion mesh has no faces; pass the scene mesh or disable occlusion")
        self.mesh = mesh
        # trimesh's two intersectors share the intersects_location interface but no base class
        self.intersector: Any
        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector

            self.intersector = RayMeshIntersector(mesh)
            self.backend = "embree"
        except ImportError:
            from trimesh.ray.ray_triangle import RayMeshIntersector as TriangleIntersector

            try:
                import rtree  # noqa: F401  (the triangle intersector's broad phase)
            except ImportError as exc:
                raise VisibilityError(
                    "occlusion ray casting needs embreex (preferred) or rtree: "
                    "install one, or disable occlusion"
                ) from exc
            self.intersector = TriangleIntersector(mesh)
            self.backend = "triangle"

    def blocked(self, origins: ArrayLike, targets: ArrayLike, stop_short_m: float = 0.05) -> BoolArray:
        """(N,) bool: the segment from ``origins[i]`` towards ``targets[i]`` (or one shared (3,) target) hits
        the mesh at a distance < |target - origin| - ``stop_short_m`` (world frame, metres).

        The last ``stop_short_m`` before the target never blocks, so the object's own surface or the
        support surface it stands on does not hide it. Origins that coincide with their target are clear.
        One batched first-hit query for all rays.
        """
        o = _points(origins, "origins")
        t = np.asarray(targets, dtype=np.float64)
        if t.shape == (3,):
            t = np.broadcast_to(t, o.shape)
        if t.shape != o.shape:
            raise VisibilityError(f"targets must be (3,) or {o.shape}, got shape {t.shape}")
        if stop_short_m < 0.0:
            raise VisibilityError(f"stop_short_m must be >= 0, got {stop_short_m}")
        v = t - o
        length = np.linalg.norm(v, axis=1)
        out = np.zeros(len(o), dtype=bool)
        live = np.flatnonzero(length > stop_short_m)
        if len(live) == 0:
            return out
        dirs = v[live] / length[live, None]
        locations, index_ray, _ = self.intersector.intersects_location(o[live], dirs, multiple_hits=False)
        if len(index_ray) == 0:
            return out
        hit_dist = np.linalg.norm(np.asarray(locations) - o[live][index_ray], axis=1)
        rays = live[index_ray]
        out[rays] = hit_dist < length[rays] - stop_short_m
        return out


def planar_heading(base: ArrayLike) -> FloatArray:
    """(N, 3) planar base headings ``[cos yaw, sin yaw, 0]`` of base poses ``(x, y, yaw)`` (world frame):
    the paper's fallback head forward axis when no head camera pose is available."""
    b = _points(base, "base")
    yaw = b[:, 2]
    return np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)


def facing_cosines(p_head: ArrayLike, d_head: ArrayLike, p_obj: ArrayLike) -> FloatArray:
    """(N,) facing cosines ``c_i = normalize(d_head_i) . normalize(p_obj - p_head_i)`` (world frame).

    Planar evaluation: a row whose ``d_head`` has z exactly 0 (e.g. :func:`planar_heading`) is compared
    with the planar (xy) head-to-object direction, so an object above or below the head does not lower
    the cosine of a heading that cannot tilt. A zero-length head-to-object direction gives c = 0.
    """
    p = _points(p_head, "p_head")
    d = _points(d_head, "d_head")
    o = _point(p_obj, "p_obj")
    if d.shape != p.shape:
        raise VisibilityError(f"d_head {d.shape} and p_head {p.shape} must have the same shape")
    d_norm = np.linalg.norm(d, axis=1)
    if np.any(d_norm <= 1e-12):
        raise VisibilityError(f"d_head has zero-length rows {np.flatnonzero(d_norm <= 1e-12).tolist()}")
    h = d / d_norm[:, None]
    to_obj = o[None, :] - p
    to_obj[d[:, 2] == 0.0, 2] = 0.0
    n = np.linalg.norm(to_obj, axis=1)
    safe = np.where(n > 1e-12, n, 1.0)
    dirs = np.where((n > 1e-12)[:, None], to_obj / safe[:, None], 0.0)
    return np.asarray(np.einsum("ij,ij->i", h, dirs))


def step_visibility(
    p_head: ArrayLike,
    d_head: ArrayLike,
    p_obj: ArrayLike,
    cfg: VisibilityConfig,
    raycaster: OcclusionRaycaster | None = None,
) -> tuple[BoolArray, FloatArray]:
    """Eq. vis_step over N steps: ``(vis (N,) bool, c (N,))`` (world frame).

    ``vis_i = [arccos(c_i) <= theta_max] [c_i >= c_min] [ray_i clear]``; the ray from the 3-D head position
    to the 3-D object position is tested only when ``cfg.occlusion`` and a ``raycaster`` is given. See
    :func:`facing_cosines` for c_i and the planar evaluation of z-free head axes.
    """
    c = facing_cosines(p_head, d_head, p_obj)
    vis = (np.arccos(np.clip(c, -1.0, 1.0)) <= cfg.theta_max_rad) & (c >= cfg.c_min)
    if cfg.occlusion and raycaster is not None and np.any(vis):
        # rays only where the angular tests pass: an invisible step stays invisible
        idx = np.flatnonzero(vis)
        p = np.asarray(p_head, dtype=np.float64)
        vis[idx] = ~raycaster.blocked(p[idx], np.asarray(p_obj, dtype=np.float64))
    return vis, c


@dataclass(frozen=True)
class VisibilityCost:
    """The terms of C_vis (eq. vis_cost) of one base path and its per-step visibility and cosines."""

    rho_vis: float
    c_bar: float
    theta_err: float
    L_xy: float
    Psi_yaw: float
    cost: float
    visible: BoolArray
    c: FloatArray


def visibility_cost(
    base: ArrayLike,
    p_head: ArrayLike,
    d_head: ArrayLike,
    p_obj: ArrayLike,
    cfg: VisibilityConfig,
    raycaster: OcclusionRaycaster | None = None,
) -> VisibilityCost:
    """C_vis (eq. vis_cost) of a retimed base path of N >= 1 steps (world frame).

    ``base`` (N, 3) are the base poses ``(x, y, yaw)``, ``p_head`` / ``d_head`` (N, 3) the head positions and
    forward axes at those steps. ``theta_err = |wrap(atan2(p_oy - y_b, p_ox - x_b) - yaw_b)|`` at the last
    base pose; ``L_xy`` sums the base's planar step lengths; ``Psi_yaw`` sums ``|wrap(yaw_i - yaw_{i-1})|``.
    """
    b = _points(base, "base")
    p = _points(p_head, "p_head")
    o = _point(p_obj, "p_obj")
    if len(b) == 0:
        raise VisibilityError("a base path needs at least one step")
    if len(p) != len(b):
        raise VisibilityError(f"base has {len(b)} steps but p_head has {len(p)}")
    vis, c = step_visibility(p, d_head, o, cfg, raycaster)
    rho = float(np.mean(vis))
    c_bar = float(np.mean(c))
    xb, yb, yawb = b[-1]
    theta_err = abs(float(wrap_angle(math.atan2(o[1] - yb, o[0] - xb) - yawb)))
    L_xy = path_length_xy(b)
    Psi_yaw = cumulative_yaw(b)
    w = cfg.weights
    cost = (
        w.w_rho * (1.0 - rho)
        + 0.5 * w.w_c * (1.0 - c_bar)
        + w.w_f * theta_err / math.pi
        + w.w_xy * L_xy
        + w.w_psi * Psi_yaw / math.pi
    )
    return VisibilityCost(rho, c_bar, theta_err, L_xy, Psi_yaw, float(cost), vis, c)


def select_candidate(costs: list[float | None], policy: SelectionPolicy = "min_cost") -> int | None:
    """Eq. b*: the index of the committed candidate; ``None`` entries are infeasible candidates.

    ``first_feasible``: the first non-None index; ``min_cost``: the index of the smallest cost (ties go to
    the earliest). ``None`` when no candidate is feasible.
    """
    if policy not in ("min_cost", "first_feasible"):
        raise VisibilityError(f"unknown selection policy {policy!r}; use 'min_cost' or 'first_feasible'")
    feasible = [(i, c) for i, c in enumerate(costs) if c is not None]
    if not feasible:
        return None
    if policy == "first_feasible":
        return feasible[0][0]
    if any(math.isnan(c) for _, c in feasible):
        raise VisibilityError("a feasible candidate has a NaN cost; mark it infeasible (None) instead")
    return min(feasible, key=lambda ic: ic[1])[0]


def first_lost_step(visible: ArrayLike) -> int | None:
    """The first step i > 0 with ``visible[i-1]`` and not ``visible[i]`` (line of sight lost mid-route, where
    a re-facing spin is inserted); ``None`` if visibility is never lost after having been held."""
    v = np.asarray(visible, dtype=bool)
    if v.ndim != 1:
        raise VisibilityError(f"visible must be a 1-D array, got shape {v.shape}")
    lost = np.flatnonzero(v[:-1] & ~v[1:])
    return int(lost[0]) + 1 if len(lost) else None
