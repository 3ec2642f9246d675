"""Robust point-to-plane ICP and the small point-cloud helpers it needs (pure numpy/scipy, no I/O).

Frames: :func:`point_to_plane_icp` estimates ``T_target_source`` (4x4, maps source coordinates into the
target frame) aligning ``source`` points onto a ``target`` surface given by points with unit normals. The
update is applied on the target side, ``T <- exp(xi) T`` with ``xi = (omega, v)`` expressed in the target
frame, so rotations are about the target frame's origin (put it at the object's centre for good
conditioning). Lengths are metres, angles radians.

Robustness: nearest-neighbour correspondences (``scipy.spatial.cKDTree``) are gated by a distance that
shrinks over the iterations, the plane residuals get Huber weights, and directions of ``xi`` the data do
not constrain (a plane's in-plane slide, a cylinder's spin) are left at the initial guess instead of
being solved from noise: the 6x6 normal matrix is eigen-decomposed in units where a rotation is scaled by
the target's radius, and eigen-directions below ``degenerate_eigenvalue`` (per unit weight) get no
update. ``locked_rotation_axes`` removes rotations about given target-frame axes outright (a rotationally
symmetric object's unobservable spin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class ICPError(ValueError):
    """ICP inputs are malformed (shapes, too few points); the message says what to pass instead."""


def skew(w: ArrayLike) -> FloatArray:
    """The 3x3 cross-product matrix ``[w]_x`` of a 3-vector (``[w]_x p = w x p``)."""
    x, y, z = np.asarray(w, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_from_rotvec(w: ArrayLike) -> FloatArray:
    """Rotation matrix of the axis-angle vector ``w`` (radians; Rodrigues' formula)."""
    v = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(v))
    if theta < 1e-12:
        return np.eye(3) + skew(v)
    k = skew(v / theta)
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def rotation_angle_deg(R: ArrayLike) -> FloatArray:
    """Rotation angle(s) in degrees of rotation matrices ``(..., 3, 3)``."""
    M = np.asarray(R, dtype=np.float64)
    c = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.asarray(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))), dtype=np.float64)


def increment_matrix(xi: ArrayLike) -> FloatArray:
    """4x4 ``[[R(omega), v], [0, 1]]`` of an update ``xi = (omega (rad), v (m))``."""
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec(x[:3])
    T[:3, 3] = x[3:]
    return T


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """``T @ p`` for points ``(N, 3)`` and a 4x4 ``T`` (frames as the caller names them)."""
    M = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(p @ M[:3, :3].T + M[:3, 3], dtype=np.float64)


def voxel_downsample(points: ArrayLike, voxel_m: float) -> IntArray:
    """Indices of one point per occupied ``voxel_m`` cube (the first in input order), sorted."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(p / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def estimate_normals(
    points: ArrayLike, k: int = 16, viewpoints: ArrayLike | None = None, tree: cKDTree | None = None
) -> FloatArray:
    """Unit normals ``(N, 3)`` of a point cloud from the PCA of each point's ``k`` nearest neighbours
    (the eigenvector of the smallest covariance eigenvalue), in the points' frame.

    ``viewpoints`` (``(3,)`` or ``(N, 3)``, same frame: the camera centre(s) that saw the points) orients
    each normal towards its viewpoint; without it the sign is arbitrary.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise ICPError(f"normals need at least 3 points, got {len(p)}")
    kk = int(min(max(k, 3), len(p)))
    t = tree if tree is not None else cKDTree(p)
    _, idx = t.query(p, k=kk)
    nb = p[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    if viewpoints is not None:
        view = np.broadcast_to(np.asarray(viewpoints, dtype=np.float64), p.shape) - p
        flip = np.einsum("ni,ni->n", normals, view) < 0
        normals[flip] *= -1.0
    return np.asarray(normals, dtype=np.float64)


@dataclass(frozen=True)
class ICPResult:
    """Outcome of :func:`point_to_plane_icp`.

    ``T_target_source``: the estimate; ``rms_m``: RMS point-to-plane residual over the inliers;
    ``fitness``: fraction of source points within ``inlier_m`` of the target at the estimate;
    ``n_inliers`` of ``n_source``; ``iterations`` run; ``converged``; ``degenerate_directions``: how many
    of the free directions got no update (ill-conditioned); ``min_eigenvalue``: the smallest normalised
    eigenvalue among the free directions (per unit weight; 1 is ideal, 0 unconstrained).
    """

    T_target_source: FloatArray
    rms_m: float
    fitness: float
    n_inliers: int
    n_source: int
    iterations: int
    converged: bool
    degenerate_directions: int
    min_eigenvalue: float


def _free_basis(locked_rotation_axes: ArrayLike | None) -> FloatArray:
    """Orthonormal basis ``(6, m)`` of the update directions left free by the locked rotation axes."""
    if locked_rotation_axes is None:
        return np.eye(6)
    axes = np.asarray(locked_rotation_axes, dtype=np.float64).reshape(-1, 3)
    if len(axes) == 0:
        return np.eye(6)
    locked = np.zeros((len(axes), 6))
    locked[:, :3] = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    # null space of the locked directions: the last right-singular vectors of the stacked constraints
    _, s, Vt = np.linalg.svd(locked)
    rank = int(np.sum(s > 1e-9))
    return np.asarray(Vt[rank:].T, dtype=np.float64)


def point_to_plane_icp(
    source: ArrayLike,
    target: ArrayLike,
    target_normals: ArrayLike,
    T_target_source_init: ArrayLike | None = None,
    *,
    target_tree: cKDTree | None = None,
    source_weights: ArrayLike | None = None,
    max_iterations: int = 30,
    max_correspondence_m: float = 0.03,
    min_correspondence_m: float = 0.008,
    gate_decay: float = 0.7,
    huber_m: float = 0.004,
    inlier_m: float = 0.01,
    degenerate_eigenvalue: float = 0.005,
    locked_rotation_axes: ArrayLike | None = None,
    rotation_scale_m: float | None = None,
    tolerance_m: float = 1e-4,
) -> ICPResult:
    """Robust point-to-plane ICP: ``T_target_source`` minimising ``sum w_i huber(n_j . (T s_i - t_j))``.

    ``source`` (N, 3) points in the source frame; ``target`` (M, 3) points with unit ``target_normals``
    (M, 3) in the target frame (``target_tree``: a prebuilt ``cKDTree(target)`` to reuse); the start is
    ``T_target_source_init`` (identity by default). Correspondences are nearest neighbours within a gate
    that starts at ``max_correspondence_m`` and shrinks by ``gate_decay`` per iteration down to
    ``min_correspondence_m``; residuals beyond ``huber_m`` are down-weighted (Huber); ``source_weights``
    (N,) scale each point (e.g. inverse depth-noise variance). Update directions whose normalised
    eigenvalue is below ``degenerate_eigenvalue`` keep the initial guess; ``locked_rotation_axes`` (k, 3)
    are target-frame axes about which no rotation is estimated. ``rotation_scale_m`` (default: the RMS
    radius of ``target`` about its origin) converts rotations to metres for that test. Stops when the
    update moves points less than ``tolerance_m``. Raises :class:`ICPError` on malformed inputs.
    """
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    tgt = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)
    if len(src) < 6 or len(tgt) < 6:
        raise ICPError(f"ICP needs at least 6 source and target points, got {len(src)} and {len(tgt)}")
    if nrm.shape != tgt.shape:
        raise ICPError(f"target_normals must match target's shape {tgt.shape}, got {nrm.shape}")
    w_src = np.ones(len(src)) if source_weights is None else np.asarray(source_weights, dtype=np.float64)
    if w_src.shape != (len(src),):
        raise ICPError(f"source_weights must have shape ({len(src)},), got {w_src.shape}")
    T = np.eye(4) if T_target_source_init is None else np.array(T_target_source_init, dtype=np.float64)
    tree = target_tree if target_tree is not None else cKDTree(tgt)
    rho = float(rotation_scale_m) if rotation_scale_m else float(np.sqrt(np.mean(np.sum(tgt**2, axis=1))))
    rho = max(rho, 1e-3)
    B = _free_basis(locked_rotation_axes)
    converged = False
    degenerate = 0
    min_eig = 0.0
    iterations = 0
    gate = max_correspondence_m
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (reported after the loop)
        p = transform_points(T, src)
        dist, j = tree.query(p, k=1, distance_upper_bound=gate)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        pj, nj, wj = p[ok], nrm[j[ok]], w_src[ok]
        r = np.einsum("ni,ni->n", pj - tgt[j[ok]], nj)
        a = np.abs(r)
        w = wj * np.where(a <= huber_m, 1.0, huber_m / np.maximum(a, 1e-12))
        J = np.concatenate([np.cross(pj, nj) / rho, nj], axis=1) @ B  # d r / d (rho omega, v), free dirs
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        evals, evecs = np.linalg.eigh(H / max(float(w.sum()), 1e-12))
        good = evals > degenerate_eigenvalue
        degenerate = int((~good).sum())
        min_eig = float(evals[0])
        if not np.any(good):
            break
        gv = evecs.T @ (g / max(float(w.sum()), 1e-12))
        step = -(evecs[:, good] @ (gv[good] / evals[good]))
        xi_scaled = B @ step  # (rho * omega, v)
        xi = np.concatenate([xi_scaled[:3] / rho, xi_scaled[3:]])
        T = increment_matrix(xi) @ T
        gate = max(min_correspondence_m, gate * gate_decay)
        if float(np.linalg.norm(step)) < tolerance_m and gate <= min_correspondence_m:
            converged = True
            break
    p = transform_points(T, src)
    dist, j = tree.query(p, k=1, distance_upper_bound=inlier_m)
    inl = np.isfinite(dist)
    n_in = int(inl.sum())
    if n_in:
        r = np.einsum("ni,ni->n", p[inl] - tgt[j[inl]], nrm[j[inl]])
        rms = float(np.sqrt(np.mean(r**2)))
    else:
        rms = float("inf")
    return ICPResult(
        T_target_source=T,
        rms_m=rms,
        fitness=n_in / len(src),
        n_inliers=n_in,
        n_source=len(src),
        iterations=iterations,
        converged=converged,
        degenerate_directions=degenerate,
        min_eigenvalue=min_eig,
    )
