"""How good a reconstructed object is against ground truth: tracking errors of its motion, surface
distances (Chamfer), and which points of a complete true mesh the cameras observed. Pure functions, used by
the tests and ``bench/reconstruction.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from services.geometry.transforms import invert
from services.reconstruction.icp import rotation_angle_deg, transform_points
from services.robots.model import FloatArray

BoolArray = NDArray[np.bool_]


class PoseErrors(NamedTuple):
    """Per-frame tracking errors: ``translation_m`` (N,) and ``rotation_deg`` (N,)."""

    translation_m: FloatArray
    rotation_deg: FloatArray


def object_pose_errors(
    T_est: ArrayLike,
    T_gt: ArrayLike,
    points_obj_est: ArrayLike,
    symmetric_axis: ArrayLike | None = None,
) -> PoseErrors:
    """Tracking errors of an estimated object trajectory against ground truth, both ``T_world_obj``
    (N, 4, 4) in one world frame (e.g. ``T_world_odom @ T_odom_obj`` for the estimate).

    The estimated and true object frames differ by an unknown constant offset, so only the motion is
    compared, anchored at frame 0: the point ``c`` (the centroid of ``points_obj_est``, estimated object
    frame) moves along ``T_est(t) c`` by the estimate and along ``T_gt(t) inv(T_gt(0)) T_est(0) c`` by
    the truth (the true motion applied to where the estimate put ``c`` at frame 0); ``translation_m`` is
    their distance (0 at frame 0 by construction). ``rotation_deg`` is the angle between the motions
    ``R_est(t) R_est(0)^T`` and ``R_gt(t) R_gt(0)^T``; with ``symmetric_axis`` (3,) (estimated object
    frame) only the direction of that axis is compared (the spin about it is unobservable).
    """
    Te = np.asarray(T_est, dtype=np.float64).reshape(-1, 4, 4)
    Tg = np.asarray(T_gt, dtype=np.float64).reshape(-1, 4, 4)
    if Te.shape != Tg.shape or len(Te) == 0:
        raise ValueError(f"T_est {Te.shape} and T_gt {Tg.shape} must be equal-length (N, 4, 4) stacks")
    c = np.asarray(points_obj_est, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    c_h = np.append(c, 1.0)
    p_est = (Te @ c_h)[:, :3]
    p0_world = Te[0] @ c_h
    p_gt = (Tg @ (invert(Tg[0]) @ p0_world))[:, :3]
    trans = np.linalg.norm(p_est - p_gt, axis=1)
    dR_est = Te[:, :3, :3] @ Te[0, :3, :3].T
    dR_gt = Tg[:, :3, :3] @ Tg[0, :3, :3].T
    if symmetric_axis is None:
        rot = rotation_angle_deg(dR_est @ np.swapaxes(dR_gt, 1, 2))
    else:
        a = np.asarray(symmetric_axis, dtype=np.float64).reshape(3)
        a_world = Te[0, :3, :3] @ (a / np.linalg.norm(a))
        cos = np.einsum("ni,ni->n", dR_est @ a_world, dR_gt @ a_world)
        rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return PoseErrors(np.asarray(trans, dtype=np.float64), np.asarray(rot, dtype=np.float64))


def nearest_distances(a_points: ArrayLike, b_points: ArrayLike) -> FloatArray:
    """Distance (metres) from each point of ``a_points`` (N, 3) to its nearest point of ``b_points``."""
    a = np.asarray(a_points, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_points, dtype=np.float64).reshape(-1, 3)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("nearest_distances needs non-empty point sets")
    d, _ = cKDTree(b).query(a, k=1)
    return np.asarray(d, dtype=np.float64)


def chamfer_distance(a_points: ArrayLike, b_points: ArrayLike) -> float:
    """Symmetric Chamfer distance (metres): the mean of the two one-sided mean nearest-neighbour distances
    ``(mean_a d(a, B) + mean_b d(b, A)) / 2`` between point sets in one frame (e.g. surface samples)."""
    a_to_b = nearest_distances(a_points, b_points).mean()
    return 0.5 * float(a_to_b + nearest_distances(b_points, a_points).mean())


def observed_points(
    points_world: ArrayLike,
    depth_m: ArrayLike,
    K: ArrayLike,
    T_world_cam: ArrayLike,
    mask: ArrayLike | None = None,
    tol_m: float = 0.01,
) -> BoolArray:
    """Which ``points_world`` (M, 3) a camera saw: they project into the image (OpenCV pinhole ``K``, pose
    ``T_world_cam``, optical frame) onto a pixel whose depth reading (``depth_m``, 0/NaN = none) is within
    ``tol_m`` of their own depth, and inside ``mask`` when given. OR it over a demo's frames to find the
    part of a complete ground-truth mesh the cameras observed (for a fair completeness figure)."""
    d = np.asarray(depth_m, dtype=np.float64)
    h, w = d.shape
    p_cam = transform_points(invert(np.asarray(T_world_cam, dtype=np.float64)), points_world)
    Km = np.asarray(K, dtype=np.float64)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(Km[0, 0] * p_cam[:, 0] / z + Km[0, 2])
        v = np.rint(Km[1, 1] * p_cam[:, 1] / z + Km[1, 2])
    inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(p_cam), dtype=bool)
    ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
    reading = d[vi, ui]
    seen = np.isfinite(reading) & (reading > 0) & (np.abs(reading - z[inside]) <= tol_m)
    if mask is not None:
        seen &= np.asarray(mask, dtype=bool)[vi, ui]
    out[np.flatnonzero(inside)[seen]] = True
    return out
