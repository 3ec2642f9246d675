"""Metric registration of a pose-free reconstruction (MAtCha, COLMAP, ...) to the FK camera trajectory.

A pose-free reconstruction predicts camera poses in its own frame ``pred`` with unknown scale, rotation and
translation. The paper registers it by aligning the predicted camera heights with the camera heights from
forward kinematics ("camera-height" registration). Here the robot side is the FK camera trajectory
``T_fk_cam`` (recorded joints + odometry, see :mod:`services.reconstruction.camera_poses`; ``fk`` is the
odometry frame, z up, metres), and we solve the similarity ``T_fk_pred`` (scale ``s``, rotation ``R``,
translation ``t``) with ``p_fk = s R p_pred + t``.

Conventions:

* Every pose is a ``(N, 4, 4)`` float64 homogeneous matrix ``T_<to>_<from>``; ``pred_T_cam`` is
  ``T_pred_cam`` (camera to reconstruction frame) and ``fk_T_cam`` is ``T_fk_cam``. COLMAP stores
  world-to-camera poses: invert them before calling.
* Cameras are in the OpenCV optical convention (x right, y down, z forward) on both sides, so a camera's
  "up" is its ``-y`` axis. Frame ``k`` of both stacks is the same image.
* A :class:`Similarity` maps points of its source frame into its target frame; residuals are measured in
  the target frame (metres for ``T_fk_pred``).

What camera positions can and cannot determine:

* Positions spanning a plane (the usual case: a base driving at a constant camera height) determine all
  7 degrees of freedom, the up axis included: a constant-height trajectory has the floor's normal as the
  plane normal. The gravity direction in ``pred`` (plane normal, signed by the cameras' mean up vector) is
  reported as a check (``up_error_deg``), not solved for.
* Heights alone (the z of each FK camera) do not fix the scale when the camera height is constant: any
  scale maps a level trajectory onto a level trajectory. That is why the full FK positions are used.
* Positions on a (nearly) straight line leave the rotation about that line unobservable. Then the
  rotation comes from the camera orientations (the rotation ``R`` minimising ``sum ||R_fk - R R_pred||``,
  from the SVD of ``sum R_fk R_pred^T``) and only scale and translation from the positions.
* A stationary camera (all positions equal) leaves the scale unobservable: :class:`RegistrationError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# sigma_2 / sigma_1 of the centred points below this: the points are collinear (for a generic point set).
COLLINEAR_RATIO = 1e-3


class RegistrationError(ValueError):
    """The correspondences cannot determine a similarity (too few, degenerate geometry, no consensus)."""


@dataclass(frozen=True)
class Similarity:
    """``x_dst = s R x_src + t``: scale ``s > 0``, proper rotation ``R`` (3, 3), translation ``t`` (3,)."""

    s: float
    R: FloatArray
    t: FloatArray

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points ``(..., 3)`` of the source frame into the target frame."""
        p = np.asarray(points, dtype=np.float64)
        return self.s * p @ self.R.T + self.t

    def matrix(self) -> FloatArray:
        """The 4x4 homogeneous matrix ``[[s R, t], [0, 1]]`` (source to target)."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def inverse(self) -> Similarity:
        """The similarity from the target frame back to the source frame."""
        R_inv = self.R.T
        return Similarity(1.0 / self.s, R_inv, -(R_inv @ self.t) / self.s)


def _umeyama_batch(src: FloatArray, dst: FloatArray, scale: float | None) -> tuple[FloatArray, ...]:
    """Umeyama on stacks ``(K, M, 3)``: returns ``s (K,), R (K, 3, 3), t (K, 3)``.

    ``scale=None`` estimates the scale; a number fixes it (``1.0``: a rigid transform).
    """
    mu_s, mu_d = src.mean(axis=1), dst.mean(axis=1)
    a, b = src - mu_s[:, None], dst - mu_d[:, None]
    cov = np.einsum("kmi,kmj->kij", b, a) / src.shape[1]
    U, D, Vt = np.linalg.svd(cov)
    # Reflection fix: flip the weakest axis when U Vt is improper (also right for coplanar points).
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign[sign == 0] = 1.0
    S = np.ones((len(src), 3))
    S[:, 2] = sign
    R = np.einsum("kij,kj,kjl->kil", U, S, Vt)
    if scale is None:
        var_s = np.einsum("kmi,kmi->k", a, a) / src.shape[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.einsum("kj,kj->k", D, S) / var_s
    else:
        s = np.full(len(src), float(scale))
    t = mu_d - s[:, None] * np.einsum("kij,kj->ki", R, mu_s)
    return s, R, t


def _as_points(name: str, x: ArrayLike) -> FloatArray:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"{name} must be an (N, 3) array of points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise RegistrationError(f"{name} holds NaN or infinite coordinates; drop those correspondences")
    return p


def _spread(points: FloatArray) -> FloatArray:
    """Singular values (3,) of the centred points divided by sqrt(N): the RMS extent along each axis."""
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return np.pad(sv, (0, 3 - len(sv))) / np.sqrt(len(points))


def _check_geometry(src: FloatArray, dst: FloatArray) -> None:
    if src.shape != dst.shape:
        raise RegistrationError(f"src and dst must pair up point for point, got {src.shape} vs {dst.shape}")
    if len(src) < 3:
        raise RegistrationError(f"a similarity needs at least 3 correspondences, got {len(src)}")
    for name, p in (("src", src), ("dst", dst)):
        sv = _spread(p)
        if sv[0] == 0.0:
            raise RegistrationError(f"{name} points all coincide: scale and rotation are unobservable")
        if sv[1] < COLLINEAR_RATIO * sv[0]:
            raise RegistrationError(
                f"{name} points are collinear (spread ratio {sv[1] / sv[0]:.2e}): the rotation about the "
                "line is unobservable; add off-line points or register with camera orientations"
            )


def umeyama(src: ArrayLike, dst: ArrayLike, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``dst ~ s R src + t`` (Umeyama 1991, closed form).

    ``src`` and ``dst`` are (N, 3) corresponding points in the source and target frames. ``R`` is always a
    proper rotation (the SVD sign fix rules out reflections). ``with_scale=False`` gives a rigid fit
    (``s = 1``). Raises :class:`RegistrationError` for fewer than 3 points or collinear/coincident points.
    """
    a, b = _as_points("src", src), _as_points("dst", dst)
    _check_geometry(a, b)
    s, R, t = _umeyama_batch(a[None], b[None], None if with_scale else 1.0)
    return Similarity(float(s[0]), R[0], t[0])


def _fit_fixed_or_free(src: FloatArray, dst: FloatArray, scale: float | None) -> Similarity:
    s, R, t = _umeyama_batch(src[None], dst[None], scale)
    return Similarity(float(s[0]), R[0], t[0])


def robust_similarity(
    src: ArrayLike,
    dst: ArrayLike,
    *,
    inlier_m: float = 0.05,
    iterations: int = 500,
    min_inlier_ratio: float = 0.3,
    scale: float | None = None,
    seed: int = 0,
) -> tuple[Similarity, BoolArray]:
    """RANSAC similarity ``dst ~ s R src + t`` over minimal 3-point samples, refit on the inliers.

    ``inlier_m`` is the inlier threshold on the residual ``||s R src + t - dst||`` in target units (metres
    when ``dst`` is the FK frame). ``scale`` fixes ``s`` (e.g. a reconstruction already metric) instead of
    estimating it. Returns the similarity and the (N,) inlier mask. Deterministic for a given ``seed``.

    Raises :class:`RegistrationError` for fewer than 3 points, collinear/coincident points, or when no
    hypothesis gathers ``max(3, min_inlier_ratio * N)`` inliers.
    """
    a, b = _as_points("src", src), _as_points("dst", dst)
    _check_geometry(a, b)
    if inlier_m <= 0 or iterations < 1:
        raise RegistrationError("inlier_m must be > 0 and iterations >= 1")
    n = len(a)
    rng = np.random.default_rng(seed)
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :3] if n > 3 else np.tile(np.arange(3), (1, 1))
    A, B = a[idx], b[idx]
    # Skip near-collinear minimal samples: their rotation is arbitrary about the line.
    area = np.linalg.norm(np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0]), axis=1)
    edge = np.max(np.linalg.norm(A - np.roll(A, 1, axis=1), axis=2), axis=1)
    ok = area > 1e-2 * edge**2
    if not np.any(ok):
        raise RegistrationError("every minimal sample was (nearly) collinear; the geometry is degenerate")
    s, R, t = _umeyama_batch(A[ok], B[ok], scale)
    good = np.isfinite(s) & (s > 0)
    s, R, t = s[good], R[good], t[good]
    if len(s) == 0:
        raise RegistrationError("no minimal sample gave a finite positive scale; the geometry is degenerate")
    pred = s[:, None, None] * np.einsum("kij,nj->kni", R, a) + t[:, None]
    inliers = np.linalg.norm(pred - b[None], axis=2) < inlier_m
    count = inliers.sum(axis=1)
    need = max(3, int(np.ceil(min_inlier_ratio * n)))
    best = int(np.argmax(count))
    if count[best] < need:
        raise RegistrationError(
            f"no consensus: the best hypothesis has {count[best]} of {n} inliers within {inlier_m} "
            f"(need {need}); check the correspondences or raise inlier_m"
        )
    mask = inliers[best]
    for _ in range(3):  # refit on the inliers, re-select, until the set is stable
        try:
            _check_geometry(a[mask], b[mask])
        except RegistrationError as exc:
            raise RegistrationError(f"the inliers are degenerate: {exc}") from exc
        sim = _fit_fixed_or_free(a[mask], b[mask], scale)
        new = np.linalg.norm(sim.apply(a) - b, axis=1) < inlier_m
        if new.sum() < need or np.array_equal(new, mask):
            break
        mask = new
    return sim, mask


def rotation_from_orientations(R_dst: ArrayLike, R_src: ArrayLike) -> FloatArray:
    """The rotation ``R`` (3, 3) minimising ``sum_k ||R_dst[k] - R R_src[k]||_F`` (chordal mean).

    ``R_src``/``R_dst`` are (N, 3, 3) orientations of the same cameras in the source and target frames
    (e.g. ``T_pred_cam[:, :3, :3]`` and ``T_fk_cam[:, :3, :3]``), same camera convention on both sides.
    Solved in closed form from the SVD of ``sum_k R_dst[k] R_src[k]^T``, projected onto SO(3).
    """
    M = np.einsum("nij,nkj->ik", np.asarray(R_dst, dtype=np.float64), np.asarray(R_src, dtype=np.float64))
    U, _, Vt = np.linalg.svd(M)
    S = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    return U @ S @ Vt


def gravity_up_in_frame(T_frame_cam: ArrayLike, planar_ratio: float = 0.05) -> FloatArray:
    """Unit "up" (against gravity) in the poses' frame, from OpenCV camera poses ``T_frame_cam`` (N, 4, 4).

    The cameras' mean up vector (their ``-y`` axis) is biased by head pitch/roll, so when the camera
    positions are nearly planar (thinnest RMS extent below ``planar_ratio`` times the second, and the second
    not below ``planar_ratio`` times the first: not a line) the plane normal is used instead, signed to
    agree with the mean up vector. A level drive makes that plane parallel to the floor.
    """
    T = np.asarray(T_frame_cam, dtype=np.float64)
    up = -T[:, :3, 1].mean(axis=0)
    up /= np.linalg.norm(up)
    p = T[:, :3, 3]
    if len(p) >= 3:
        centred = p - p.mean(axis=0)
        _, sv, Vt = np.linalg.svd(centred, full_matrices=False)
        # A line is no plane: its "normal" would be arbitrary.
        if len(sv) == 3 and sv[1] > planar_ratio * sv[0] and sv[2] < planar_ratio * sv[1]:
            normal = Vt[2]
            return normal if normal @ up >= 0 else -normal
    return up


class RegistrationReport(TypedDict):
    """Diagnostics of :func:`camera_height_registration` (residuals in the FK frame, metres)."""

    scale: float
    rms_residual_m: float
    median_residual_m: float
    max_inlier_residual_m: float
    height_rms_m: float
    inlier_ratio: float
    n_inliers: int
    rotation_from: Literal["positions", "orientations"]
    planar: bool
    up_error_deg: float


def apply_to_poses(sim: Similarity, T_src_cam: ArrayLike) -> FloatArray:
    """Camera poses ``T_dst_cam`` (..., 4, 4) from ``T_src_cam`` under ``sim`` (source to target frame).

    The rotation composes (``R_dst_cam = R R_src_cam``, cameras stay orthonormal), the position maps as a
    point (``p_dst = s R p_src + t``): the scale moves cameras, it does not stretch them.
    """
    T = np.asarray(T_src_cam, dtype=np.float64)
    out = np.array(T, copy=True)
    out[..., :3, :3] = sim.R @ T[..., :3, :3]
    out[..., :3, 3] = sim.apply(T[..., :3, 3])
    return out


def _check_poses(name: str, T: FloatArray) -> None:
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise RegistrationError(f"{name} must be an (N, 4, 4) stack of camera poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise RegistrationError(f"{name} holds NaN or infinite entries; drop those frames")


def camera_height_registration(
    pred_T_cam: ArrayLike,
    fk_T_cam: ArrayLike,
    *,
    inlier_m: float = 0.05,
    iterations: int = 500,
    min_inlier_ratio: float = 0.5,
    min_lateral_m: float = 0.05,
    scale: float | None = None,
    seed: int = 0,
) -> tuple[Similarity, RegistrationReport]:
    """Register a reconstruction's cameras ``T_pred_cam`` to the FK cameras ``T_fk_cam``: ``T_fk_pred``.

    Both are (N, 4, 4) OpenCV camera-to-frame poses of the same N images; ``fk`` is z up, metres. The
    scale, rotation and translation are solved so the predicted camera positions (heights included) land on
    the FK camera positions, robustly (:func:`robust_similarity`, ``inlier_m`` metres). When the FK
    positions are (nearly) a line (second RMS extent below ``min_lateral_m``), the rotation comes from the
    camera orientations (:func:`rotation_from_orientations`) and only scale and translation from the
    positions. ``scale`` fixes the scale instead of estimating it.

    Returns the similarity and a :class:`RegistrationReport`: ``scale``; residuals ``||p_fk - T p_pred||``
    over the inliers (rms, median, max); ``height_rms_m`` (the z residual, the paper's camera-height
    error); inlier ratio/count; where the rotation came from; whether the trajectory is planar; and
    ``up_error_deg``, the angle between the registered gravity up of ``pred`` and that of ``fk`` (both from
    :func:`gravity_up_in_frame`: the plane normal of a level drive, which for FK is +z, else the cameras'
    mean up vector). Raises :class:`RegistrationError` for mismatched/short stacks, a stationary camera or
    no consensus.
    """
    Tp, Tf = np.asarray(pred_T_cam, dtype=np.float64), np.asarray(fk_T_cam, dtype=np.float64)
    _check_poses("pred_T_cam", Tp)
    _check_poses("fk_T_cam", Tf)
    if len(Tp) != len(Tf):
        raise RegistrationError(f"pred_T_cam has {len(Tp)} frames but fk_T_cam {len(Tf)}; pair them 1:1")
    if len(Tp) < 3:
        raise RegistrationError(f"camera-height registration needs at least 3 frames, got {len(Tp)}")
    p_pred, p_fk = Tp[:, :3, 3], Tf[:, :3, 3]
    spread_fk = _spread(p_fk)
    if spread_fk[0] < inlier_m or _spread(p_pred)[0] == 0.0:
        raise RegistrationError(
            f"the FK camera moves less than inlier_m={inlier_m} m (RMS): the scale is unobservable from "
            "camera positions; register on frames where the base or head moves the camera"
        )
    n = len(Tp)
    rotation_from: Literal["positions", "orientations"]
    if spread_fk[1] >= min_lateral_m:
        sim, mask = robust_similarity(
            p_pred,
            p_fk,
            inlier_m=inlier_m,
            iterations=iterations,
            min_inlier_ratio=min_inlier_ratio,
            scale=scale,
            seed=seed,
        )
        rotation_from = "positions"
    else:
        sim, mask = _register_with_orientations(Tp, Tf, inlier_m, min_inlier_ratio, scale, iterations, seed)
        rotation_from = "orientations"
    res = np.linalg.norm(sim.apply(p_pred) - p_fk, axis=1)[mask]
    dz = (sim.apply(p_pred)[:, 2] - p_fk[:, 2])[mask]
    # Same estimator on both sides, so head pitch biases cancel when the trajectory is not planar.
    up_fk = sim.R @ gravity_up_in_frame(Tp[mask])
    up_cos = float(up_fk @ gravity_up_in_frame(Tf[mask]))
    report: RegistrationReport = {
        "scale": sim.s,
        "rms_residual_m": float(np.sqrt(np.mean(res**2))),
        "median_residual_m": float(np.median(res)),
        "max_inlier_residual_m": float(res.max()),
        "height_rms_m": float(np.sqrt(np.mean(dz**2))),
        "inlier_ratio": float(mask.sum() / n),
        "n_inliers": int(mask.sum()),
        "rotation_from": rotation_from,
        "planar": bool(spread_fk[1] >= min_lateral_m and spread_fk[2] < 0.05 * spread_fk[1]),
        "up_error_deg": float(np.degrees(np.arccos(np.clip(up_cos, -1.0, 1.0)))),
    }
    return sim, report


def _register_with_orientations(
    Tp: FloatArray,
    Tf: FloatArray,
    inlier_m: float,
    min_inlier_ratio: float,
    scale: float | None,
    iterations: int,
    seed: int,
) -> tuple[Similarity, BoolArray]:
    """Line-like trajectory: ``R`` from orientation pairs, then scale + translation from positions.

    Scale and translation come from a 2-point RANSAC on the rotated positions (outlier frames would drag a
    plain least-squares fit), refit on the inliers; ``R`` is re-estimated from the inlier frames.
    """
    n = len(Tp)
    need = max(2, int(np.ceil(min_inlier_ratio * n)))
    p_fk = Tf[:, :3, 3]
    R = rotation_from_orientations(Tf[:, :3, :3], Tp[:, :3, :3])
    q = Tp[:, :3, 3] @ R.T
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, n, iterations), rng.integers(0, n, iterations)
    dq, dd = q[i] - q[j], p_fk[i] - p_fk[j]
    qq = np.einsum("ki,ki->k", dq, dq)
    ok = qq > 0
    if not np.any(ok):
        raise RegistrationError("the predicted cameras do not move: the scale is unobservable")
    i, dq, dd, qq = i[ok], dq[ok], dd[ok], qq[ok]
    s = np.einsum("ki,ki->k", dd, dq) / qq if scale is None else np.full(len(i), float(scale))
    t = p_fk[i] - s[:, None] * q[i]
    res = np.linalg.norm(s[:, None, None] * q[None] + t[:, None] - p_fk[None], axis=2)
    count = np.where(s > 0, (res < inlier_m).sum(axis=1), 0)
    best = int(np.argmax(count))
    mask = res[best] < inlier_m
    for _ in range(3):
        if mask.sum() < need:
            raise RegistrationError(
                f"no consensus: {int(mask.sum())} of {n} frames within {inlier_m} m after the orientation "
                f"fit (need {need}); check the frame pairing and camera convention, or raise inlier_m"
            )
        R = rotation_from_orientations(Tf[mask, :3, :3], Tp[mask, :3, :3])
        q = Tp[:, :3, 3] @ R.T
        qc, dc = q[mask] - q[mask].mean(axis=0), p_fk[mask] - p_fk[mask].mean(axis=0)
        s_fit = float(np.sum(dc * qc) / np.sum(qc * qc)) if scale is None else float(scale)
        if s_fit <= 0:
            raise RegistrationError(
                "the predicted trajectory runs against the FK one under the orientation-derived rotation; "
                "check that both stacks use the same camera convention (OpenCV) and frame order"
            )
        sim = Similarity(s_fit, R, p_fk[mask].mean(axis=0) - s_fit * q[mask].mean(axis=0))
        new = np.linalg.norm(sim.apply(Tp[:, :3, 3]) - p_fk, axis=1) < inlier_m
        if np.array_equal(new, mask):
            break
        mask = new
    return sim, mask
