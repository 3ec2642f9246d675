"""Odometry-drift correction of head-camera poses by frame-to-model point-to-plane ICP in SE(2).

Wheel odometry drifts in the base's planar pose only (x, y, yaw; the base cannot tilt or leave the floor),
and the arm/head kinematics ``T_base_cam`` are exact up to encoder noise. So each fused frame ``k`` gets a
planar correction ``C(k)`` applied in the odometry frame::

    T_odom_base_refined(k) = C(k) @ T_odom_base(k)   =>   T_odom_cam_refined(k) = C(k) @ T_odom_cam(k)

``C`` is a rotation about odom ``z`` plus a translation in odom ``x, y`` (4x4, 3 DoF): well conditioned
where a free 6-DoF pose is not, and unable to tilt the scene.

The model is the scene fused so far: a :class:`TSDFSurface` over the
:class:`services.reconstruction.tsdf.TSDFVolume` being fused gives, at any odom point near an observed
surface, the signed distance to it and its normal, i.e. the point-to-plane residual of SDF tracking
(Bylow et al. 2013) without a raycast, and the model stays bounded by construction. The first fused frame
(frame 0 of a demo, where odometry is exact) seeds it; every later frame is registered to it starting from
the previous frame's correction (the drift changes slowly), then fused with its corrected pose.

Frames and units: ``odom`` is z up, metres (see :mod:`services.reconstruction.camera_poses`); cameras are
OpenCV optical (x right, y down, z forward); depth is z-depth in metres, 0 or NaN = no reading.

What planar point-to-plane ICP can observe: a point on a surface with normal ``n`` constrains the planar
motion along ``(n_x, n_y)`` and the yaw through its lever arm. Horizontal surfaces (floor, table tops)
constrain nothing and are skipped; a single wall leaves the motion along it free, and a distant scene seen
through a narrow lens hardly tells a yaw about the camera from a sideways shift. Noisy normals (stereo
depth, quantised in steps growing with z^2) fake some information in every direction, so a direction
counts as constrained only when its eigenvalue of the normalised information matrix reaches
``min_eigenvalue`` (0.03, tuned on the recorded demos: at 0.02 noise-made information biased drop_trash's
poses by ~1 cm, at 0.04 too much was frozen; clean synthetic depth allows ~0.01). The update is taken
along constrained directions only, the others keep the previous correction (held about the camera:
odometry's yaw error turns the world about the robot), and a frame with no constrained direction is
refused. On the recorded demos most frames are refined along two of the three directions.

Measured on the recorded demos (320x200 head depth, every 4th navigation frame, see
tests/test_reconstruction_pose_refine.py): head-camera position error against ground truth drops from
5.8 / 9.9 / 13.9 cm (median / p90 / max) to 0.5 / 1.4 / 2.0 cm on drop_trash and from 8.4 / 16.7 / 18.8 cm
to 3.3 / 7.0 / 8.1 cm on bimanual_box (where the carried box hides most of the view during a turn); the
ICP takes 10-20 ms per frame on one core.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.reconstruction.tsdf import TSDFVolume

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "DriftCorrector",
    "PlanarFit",
    "PoseRefineConfig",
    "PoseRefineError",
    "SurfaceModel",
    "TSDFSurface",
    "depth_points",
    "register_planar",
    "se2_matrix",
    "se2_params",
]


class PoseRefineError(ValueError):
    """Inputs the refinement cannot work with (wrong shapes, non-planar correction); the message says why."""


@dataclass(frozen=True)
class PoseRefineConfig:
    """Knobs of the planar ICP (lengths in metres, angles in degrees)."""

    pixel_stride: int = 4  # every n-th depth pixel in u and v is registered
    max_depth_m: float = 4.0
    # depth noise (quantisation included) of a stereo/structured-light sensor: sigma = a + b z^2 metres
    depth_sigma_a_m: float = 0.003
    depth_sigma_b: float = 0.002
    min_normal_xy: float = 0.5  # skip points whose surface normal is closer to vertical (floor, table tops)
    max_iterations: int = 15
    tolerance_m: float = 1e-4  # stop when an increment moves the points less than this
    reassociate_m: float = 0.02  # re-take the model's tangent planes after the estimate moved this far
    huber: float = 1.345  # standardised residuals (residual / sigma) beyond this are down-weighted
    max_sigmas: float = 3.0  # and beyond this, or beyond max_residual_m, dropped (trimmed)
    max_residual_m: float = 0.05
    min_points: int = 200  # informative points with a model correspondence
    min_fitness: float = 0.7  # fraction of those within max_sigmas and max_residual_m
    max_rms_sigmas: float = 1.5  # RMS standardised residual of the inliers
    min_eigenvalue: float = 0.03  # directions with a smaller normalised eigenvalue are not updated
    max_step_m: float = 0.05  # change of the camera's correction versus the previous frame's
    max_step_deg: float = 2.0
    min_weight: float = 1.0  # TSDF voxels with less weight are unobserved

    def __post_init__(self) -> None:
        if self.pixel_stride < 1 or self.max_iterations < 1 or self.min_points < 3:
            raise PoseRefineError("pixel_stride and max_iterations must be >= 1 and min_points >= 3")
        if not 0.0 < self.huber <= self.max_sigmas or self.max_residual_m <= 0:
            raise PoseRefineError("need 0 < huber <= max_sigmas and max_residual_m > 0")

    def depth_sigma(self, z_m: ArrayLike) -> FloatArray:
        """Depth noise (metres) at z-depths ``z_m`` (metres)."""
        return self.depth_sigma_a_m + self.depth_sigma_b * np.asarray(z_m, dtype=np.float64) ** 2


def se2_matrix(dx: float, dy: float, dyaw: float) -> FloatArray:
    """The 4x4 planar transform: rotation ``dyaw`` (radians) about ``z``, then translation ``(dx, dy, 0)``."""
    c, s = np.cos(dyaw), np.sin(dyaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = dx, dy
    return T


def se2_params(C: ArrayLike) -> tuple[float, float, float]:
    """``(dx, dy, dyaw)`` of a planar 4x4 transform (inverse of :func:`se2_matrix`).

    Raises :class:`PoseRefineError` when ``C`` moves ``z`` or tilts (it is not an SE(2) correction).
    """
    M = np.asarray(C, dtype=np.float64)
    if (
        M.shape != (4, 4)
        or not np.allclose(M[2], [0, 0, 1, 0], atol=1e-9)
        or not np.allclose(M[:2, 2], 0, atol=1e-9)
    ):
        raise PoseRefineError("a planar correction must keep z: rows/columns of z must be those of identity")
    return float(M[0, 3]), float(M[1, 3]), float(np.arctan2(M[1, 0], M[0, 0]))


def depth_points(
    depth: ArrayLike,
    K: ArrayLike,
    ignore: ArrayLike | None = None,
    stride: int = 1,
    max_depth_m: float = np.inf,
) -> FloatArray:
    """Camera-frame points ``(N, 3)`` (OpenCV optical, metres) of every ``stride``-th pixel with a valid
    z-depth (finite, ``> 0``, ``<= max_depth_m``) that ``ignore`` (HxW bool, True = drop) keeps."""
    d = np.asarray(depth, dtype=np.float64)
    Km = np.asarray(K, dtype=np.float64)
    if d.ndim != 2 or Km.shape != (3, 3):
        raise PoseRefineError(f"depth must be HxW and K 3x3, got {d.shape} and {Km.shape}")
    if ignore is not None and np.shape(ignore) != d.shape:
        raise PoseRefineError(f"ignore must be {d.shape} like depth, got {np.shape(ignore)}")
    sub = d[::stride, ::stride]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(sub) & (sub > 0) & (sub <= max_depth_m)
    if ignore is not None:
        ok &= ~np.asarray(ignore, dtype=bool)[::stride, ::stride]
    v, u = np.nonzero(ok)
    z = sub[v, u]
    u, v = u * stride, v * stride
    return np.stack([(u - Km[0, 2]) / Km[0, 0] * z, (v - Km[1, 2]) / Km[1, 1] * z, z], axis=1)


class SurfaceModel(Protocol):
    """A scene surface as a signed distance field in odom (positive in free space, metres)."""

    def signed_distance(self, p_odom: FloatArray) -> tuple[FloatArray, BoolArray]:
        """``(D (N,), valid (N,))`` at odom points; ``valid`` False where the model knows no surface."""
        ...

    def tangent_planes(self, p_odom: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
        """``(D (N,), normal (N, 3), slope (N,), valid (N,))``: the field, its unit gradient direction
        (towards free space) and gradient magnitude ``slope``; ``D / slope`` is the point-to-plane
        distance to the surface."""
        ...


_CORNERS = np.array(list(np.ndindex(2, 2, 2)), dtype=np.intp)  # (8, 3), i-major like the lerps below


class TSDFSurface:
    """The surface of a :class:`TSDFVolume` (odom/world frame) as a :class:`SurfaceModel`.

    ``D`` is the trilinear TSDF times ``trunc_m``. Gradients are central differences of ``D`` over
    ``+-normal_step_voxels``: the trilinear gradient inside one cell is far too noisy on stereo-depth
    TSDFs (median normal error ~25 deg against ~7 deg at two voxels on the recorded demos), and the
    nearest voxel's stencil, uninterpolated, biased the drop_trash registration (1.5 cm against 0.5 cm
    median camera error). Dividing by the gradient magnitude turns projective TSDF values, which are not
    Euclidean, into point-to-plane distances. A sample is valid when the voxels it reads are observed
    (weight ``>= min_weight``) and inside the truncation band (``|tsdf| < 0.99``: truncated free space
    has no gradient). Reads the live grids, so frames integrated after construction are part of the model.
    """

    def __init__(self, volume: TSDFVolume, min_weight: float = 1.0, normal_step_voxels: int = 2):
        if normal_step_voxels < 1:
            raise PoseRefineError(f"normal_step_voxels must be >= 1, got {normal_step_voxels}")
        self.volume = volume
        self.min_weight = np.float32(min_weight)
        self.step = int(normal_step_voxels)
        nx, ny, nz = volume.dims
        self._strides = np.array([ny * nz, nz, 1], dtype=np.intp)
        self._cube = (_CORNERS @ self._strides)[:, None]  # (8, 1) flat offsets of a cell's corners
        self._dims = np.array(volume.dims, dtype=np.intp)

    def signed_distance(self, p_odom: FloatArray) -> tuple[FloatArray, BoolArray]:
        """See :meth:`SurfaceModel.signed_distance`."""
        vol = self.volume
        x = (np.asarray(p_odom, dtype=np.float64).reshape(-1, 3) - vol.origin) / vol.voxel_m
        base = np.floor(x)
        f = (x - base).astype(np.float32)
        ib = base.astype(np.intp)
        valid = np.all((ib >= 0) & (ib < self._dims - 1), axis=1)
        ib[~valid] = 0
        index = ib @ self._strides + self._cube  # (8, N)
        t = vol.tsdf.reshape(-1).take(index)
        valid &= np.all(vol.weight.reshape(-1).take(index) >= self.min_weight, axis=0)
        valid &= np.all(np.abs(t) < np.float32(0.99), axis=0)
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        tz = t[0::2] + (t[1::2] - t[0::2]) * fz  # corners (i, j, k): lerp along z, then y, then x
        ty = tz[0::2] + (tz[1::2] - tz[0::2]) * fy
        D = ty[0] + (ty[1] - ty[0]) * fx
        return D.astype(np.float64) * vol.trunc_m, valid

    def tangent_planes(self, p_odom: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
        """See :meth:`SurfaceModel.tangent_planes`."""
        p = np.asarray(p_odom, dtype=np.float64).reshape(-1, 3)
        n, h = len(p), self.step * self.volume.voxel_m
        offsets = np.concatenate([np.zeros((1, 3)), h * np.eye(3), -h * np.eye(3)])  # (7, 3)
        D7, valid7 = self.signed_distance((p[None] + offsets[:, None]).reshape(-1, 3))
        D, valid = D7.reshape(7, n), np.all(valid7.reshape(7, n), axis=0)
        grad = (D[1:4] - D[4:7]).T / (2.0 * h)
        slope = np.linalg.norm(grad, axis=1)
        valid &= slope > 0.3  # a flat field is no surface (or the stencil straddles two)
        normal = grad / np.where(valid, slope, 1.0)[:, None]
        return D[0], normal, slope, valid


@dataclass(frozen=True)
class PlanarFit:
    """Result of :func:`register_planar`. ``C`` maps odom to corrected odom (4x4, planar)."""

    C: FloatArray
    accepted: bool
    reason: str  # "" when accepted, else "too_few_points", "ill_conditioned", "low_fitness" or "high_rms"
    detail: str  # the reason in words, with the numbers
    constrained: int  # how many of the 3 planar directions the geometry fixed (0..3)
    iterations: int
    n_points: int  # informative points with a model correspondence
    fitness: float  # fraction of those that are inliers
    rms_sigmas: float  # RMS standardised residual (residual / sigma) of the inliers
    eigenvalues: tuple[float, float, float]  # of the normalised information matrix (dimensionless)


def _increment(dx: float, dy: float, dyaw: float, pivot: FloatArray) -> FloatArray:
    """``T(pivot) Rz(dyaw) T(-pivot)`` followed by ``(dx, dy)``: a yaw about ``pivot`` (odom xy)."""
    D = se2_matrix(dx, dy, dyaw)
    D[:2, 3] += pivot - D[:2, :2] @ pivot
    return D


def _motion(D: FloatArray, p: FloatArray) -> float:
    """Largest displacement (metres) of the points ``p`` (N, 3) under the planar transform ``D``."""
    return float(np.max(np.linalg.norm(p[:, :2] @ (D[:2, :2] - np.eye(2)).T + D[:2, 3], axis=1), initial=0.0))


def register_planar(
    p_odom: ArrayLike,
    model: SurfaceModel,
    C_init: ArrayLike | None = None,
    cfg: PoseRefineConfig | None = None,
    sigma_m: ArrayLike | None = None,
    pivot_xy: ArrayLike | None = None,
) -> PlanarFit:
    """Point-to-plane ICP of points ``p_odom`` (N, 3; odom frame, before correction) against ``model``,
    solving a planar correction ``C`` (odom z rotation + x, y translation) that puts ``C @ p`` on the
    model surface.

    ``sigma_m`` (N,) is each point's noise (metres; default 1 cm): residuals are standardised by it, so
    near points count more than far ones. Tangent planes come from the model at the points' positions
    under ``C_init`` (re-taken when the estimate moves by more than ``reassociate_m``); points on
    surfaces within ``acos(min_normal_xy)`` of horizontal constrain nothing planar and are skipped.
    Gauss-Newton with Huber weights, trimmed beyond ``max_sigmas`` / ``max_residual_m``; each increment
    yaws about ``pivot_xy`` (odom x, y before correction; default: the points' centroid). Pass the
    sensor's position: odometry's yaw error turns the world about the robot, and what is held fixed
    along unconstrained directions (below) is the pivot's position.

    Degenerate geometry (one wall: the motion along it is free) is not allowed to drift: the update is
    taken only along eigen-directions of the normalised information matrix (yaw scaled to metres by the
    RMS lever arm) whose eigenvalue reaches ``min_eigenvalue``; along the others ``C`` keeps
    ``C_init``'s value (``constrained`` counts the fixed directions). The fit is refused (``C_init``
    returned) when no direction is constrained, too few informative points correspond, or the fitness
    or inlier RMS miss their bounds; ``reason`` says which. The step bound versus a previous frame is
    the caller's (:class:`DriftCorrector`).
    """
    cfg = cfg or PoseRefineConfig()
    p_all = np.asarray(p_odom, dtype=np.float64).reshape(-1, 3)
    sigma_all = np.full(len(p_all), 0.01) if sigma_m is None else np.asarray(sigma_m, dtype=np.float64)
    if sigma_all.shape != (len(p_all),) or not np.all(sigma_all > 0):
        raise PoseRefineError(
            f"sigma_m must hold one positive noise (metres) per point ({len(p_all)}), got {sigma_all.shape}"
        )
    C0 = np.eye(4) if C_init is None else np.array(C_init, dtype=np.float64)
    se2_params(C0)  # validates planarity
    C = C0.copy()
    pivot0 = None if pivot_xy is None else np.asarray(pivot_xy, dtype=np.float64).reshape(2)
    no_eig = (0.0, 0.0, 0.0)

    def refuse(reason: str, detail: str, *stats: object) -> PlanarFit:
        return PlanarFit(C0, False, reason, detail, *stats)  # type: ignore[arg-type]

    C_assoc = None
    stats: tuple[int, int, float, float, tuple[float, float, float]] = (0, 0, 0.0, np.inf, no_eig)
    iterations = 0
    for iterations in range(1, cfg.max_iterations + 1):
        if C_assoc is None or _motion(C @ np.linalg.inv(C_assoc), p_all[::16]) > cfg.reassociate_m:
            C_assoc = C.copy()
            q0 = p_all @ C[:3, :3].T + C[:3, 3]
            _, n0, slope0, ok0 = model.tangent_planes(q0)
            keep = ok0 & (np.hypot(n0[:, 0], n0[:, 1]) >= cfg.min_normal_xy)
            p, n_assoc, slope, sigma = p_all[keep], n0[keep], slope0[keep], sigma_all[keep]
        q = p @ C[:3, :3].T + C[:3, 3]
        D, valid = model.signed_distance(q)
        r = D / slope
        m = n_assoc @ (C @ np.linalg.inv(C_assoc))[:3, :3].T  # the normals turn with the estimate
        n_match = int(valid.sum())
        e = r / sigma
        use = valid & (np.abs(e) <= cfg.max_sigmas) & (np.abs(r) <= cfg.max_residual_m)
        n_use = int(use.sum())
        if n_use < cfg.min_points:
            detail = f"only {n_use} informative points match the model (min_points {cfg.min_points})"
            return refuse("too_few_points", detail, 0, iterations, n_match, 0.0, np.inf, no_eig)
        e, m, q, s = e[use], m[use], q[use], sigma[use]
        pivot = q[:, :2].mean(axis=0) if pivot0 is None else C[:2, :2] @ pivot0 + C[:2, 3]
        lever = q[:, :2] - pivot
        arm = float(np.sqrt(np.mean(np.sum(lever**2, axis=1)))) or 1.0
        J = np.stack([m[:, 0], m[:, 1], (m[:, 1] * lever[:, 0] - m[:, 0] * lever[:, 1]) / arm], axis=1)
        a = np.abs(e)
        w = np.where(a <= cfg.huber, 1.0, cfg.huber / np.maximum(a, 1e-12)) / s**2
        Jw = J * w[:, None]
        lam, V = np.linalg.eigh(Jw.T @ J / w.sum())
        strong = lam >= cfg.min_eigenvalue
        eig = (float(lam[0]), float(lam[1]), float(lam[2]))
        stats = (int(strong.sum()), n_match, n_use / n_match, float(np.sqrt(np.mean(e**2))), eig)
        if not strong.any():
            weakest = np.round(lam, 4).tolist()
            detail = f"no direction constrained: eigenvalues {weakest} < min_eigenvalue {cfg.min_eigenvalue}"
            return refuse("ill_conditioned", detail, 0, iterations, *stats[1:])
        g = V.T @ (Jw.T @ (e * s)) / w.sum()
        delta = -V[:, strong] @ (g[strong] / lam[strong])
        C = _increment(delta[0], delta[1], delta[2] / arm, pivot) @ C
        if np.linalg.norm(delta) < cfg.tolerance_m:
            break
    constrained, n, fitness, rms, eig = stats
    if fitness < cfg.min_fitness:
        detail = f"fitness {fitness:.2f} < min_fitness {cfg.min_fitness}"
        return refuse("low_fitness", detail, constrained, iterations, n, fitness, rms, eig)
    if rms > cfg.max_rms_sigmas:
        detail = f"inlier RMS {rms:.2f} sigma > max_rms_sigmas {cfg.max_rms_sigmas}"
        return refuse("high_rms", detail, constrained, iterations, n, fitness, rms, eig)
    return PlanarFit(C, True, "", "", constrained, iterations, n, fitness, rms, eig)


def correction_at(C: ArrayLike, p_odom: ArrayLike) -> tuple[float, float]:
    """How far the planar correction ``C`` moves the odom point ``p_odom`` (metres) and its yaw (degrees)."""
    M = np.asarray(C, dtype=np.float64)
    p = np.asarray(p_odom, dtype=np.float64).reshape(3)
    return float(np.linalg.norm(M[:3, :3] @ p + M[:3, 3] - p)), float(np.degrees(abs(se2_params(M)[2])))


class DriftCorrector:
    """Frame-by-frame drift correction: each call registers one frame's points to the model from the
    previous frame's correction and returns the correction to use (the previous one when refused).

    A fit is kept when :func:`register_planar` accepts it and it moves the camera by at most
    ``max_step_m`` / ``max_step_deg`` relative to the previous correction (else ``"large_step"``).
    ``refined`` counts kept fits (``partial`` those that fixed only some directions), ``rejected`` the
    others by reason in ``reasons``; ``corrections`` records ``(metres, degrees)`` of the correction at
    each camera, ``fits`` every :class:`PlanarFit`.
    """

    def __init__(self, cfg: PoseRefineConfig | None = None):
        self.cfg = cfg or PoseRefineConfig()
        self.C = np.eye(4)
        self.refined = 0
        self.partial = 0
        self.rejected = 0
        self.reasons: dict[str, int] = {}
        self.corrections: list[tuple[float, float]] = []
        self.fits: list[PlanarFit] = []
        self.icp_s = 0.0

    def correct(
        self,
        depth: ArrayLike,
        K: ArrayLike,
        T_odom_cam: ArrayLike,
        model: SurfaceModel,
        ignore: ArrayLike | None = None,
    ) -> FloatArray:
        """The planar correction ``C`` (4x4, odom) for a frame with z-depth ``depth`` (HxW metres),
        pinhole ``K`` (OpenCV), odometry+FK pose ``T_odom_cam`` (camera to odom, OpenCV optical) and
        ``ignore`` pixels (HxW bool: robot, objects); the frame's refined pose is ``C @ T_odom_cam``."""
        t0 = time.perf_counter()
        cfg = self.cfg
        T = np.asarray(T_odom_cam, dtype=np.float64)
        p_cam = depth_points(depth, K, ignore, cfg.pixel_stride, cfg.max_depth_m)
        p_odom = p_cam @ T[:3, :3].T + T[:3, 3]
        fit = register_planar(p_odom, model, self.C, cfg, cfg.depth_sigma(p_cam[:, 2]), T[:2, 3])
        self.fits.append(fit)
        reason = fit.reason
        if fit.accepted:
            # how far the corrected camera moves relative to the previous frame's correction
            cam_prev = self.C[:3, :3] @ T[:3, 3] + self.C[:3, 3]
            step_m, step_deg = correction_at(fit.C @ np.linalg.inv(self.C), cam_prev)
            if step_m > cfg.max_step_m or step_deg > cfg.max_step_deg:
                reason = "large_step"
        if reason:
            self.rejected += 1
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
        else:
            self.refined += 1
            self.partial += fit.constrained < 3
            self.C = fit.C
        self.corrections.append(correction_at(self.C, T[:3, 3]))
        self.icp_s += time.perf_counter() - t0
        return self.C.copy()

    def report(self) -> dict[str, object]:
        """Counts, mean/max correction at the cameras (cm, deg) and ICP time (s), for a JSON report."""
        c = np.array(self.corrections).reshape(-1, 2)
        stat = (lambda f, col, k: round(float(f(c[:, col])) * k, 2 if k > 1 else 3)) if len(c) else None
        return {
            "frames_refined": self.refined,
            "frames_refined_partially": self.partial,
            "frames_rejected": self.rejected,
            "rejected_because": dict(self.reasons),
            "correction_cm_mean": stat(np.mean, 0, 100.0) if stat else 0.0,
            "correction_cm_max": stat(np.max, 0, 100.0) if stat else 0.0,
            "correction_deg_mean": stat(np.mean, 1, 1.0) if stat else 0.0,
            "correction_deg_max": stat(np.max, 1, 1.0) if stat else 0.0,
            "icp_s": round(self.icp_s, 2),
        }
