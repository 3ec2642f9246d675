"""Object pixels to points (:mod:`services.reconstruction.objects`' first step): a camera view's masked
depth cleaned of boundary, flying and outlier pixels, back-projected, and every view of one frame stacked
in ``odom`` and voxel-averaged with a per-point depth-noise weight.

Frames: depth along each camera's optical axis (OpenCV pinhole ``K``); ``T_odom_cam`` per view; the
stacked cloud in ``odom`` (z up, metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from services.reconstruction.icp import transform_points
from services.reconstruction.object_config import ObjectReconstructionConfig, ObjectReconstructionError
from services.robots.model import FloatArray

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


class CameraView(NamedTuple):
    """One camera's view of one part at one frame: ``keep`` (H, W) bool marks the object pixels used,
    ``depth_m`` (H, W) float32 (0 = no reading), ``rgb`` (H, W, 3) uint8 or None, ``K`` 3x3 OpenCV
    pinhole, ``T_odom_cam`` 4x4 (OpenCV optical)."""

    camera: str
    keep: BoolArray
    depth_m: NDArray[np.float32]
    rgb: NDArray[np.uint8] | None
    K: FloatArray
    T_odom_cam: FloatArray


def object_pixels(
    mask: ArrayLike | None, depth_m: ArrayLike, cfg: ObjectReconstructionConfig
) -> tuple[BoolArray, NDArray[np.float32]]:
    """The usable object pixels of one camera image and its cleaned depth.

    ``mask`` (H, W) bool (True = object) or None (no mask: nothing usable); ``depth_m`` (H, W) metres
    along the optical axis, 0 or NaN = no reading. The mask is eroded by ``cfg.mask_erode_px``; pixels
    without a reading, beyond ``cfg.max_depth_m``, on a depth edge (3x3 range > ``cfg.depth_edge_m``) or
    farther than ``max(depth_outlier_min_m, depth_outlier_mad * 1.4826 * MAD)`` from the median object
    depth are dropped. Returns ``(keep, depth)`` with depth 0 wherever there is no reading.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    depth = np.where(np.isfinite(d) & (d > 0) & (d <= cfg.max_depth_m), d, np.float32(0.0))
    if mask is None:
        return np.zeros(depth.shape, dtype=bool), depth
    m = np.asarray(mask, dtype=bool)
    if m.shape != depth.shape:
        raise ObjectReconstructionError(f"mask shape {m.shape} differs from the depth image's {depth.shape}")
    keep = np.zeros(depth.shape, dtype=bool)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if not len(rows):
        return keep, depth
    # filter only the mask's bounding box (plus the filters' reach): objects are small in the image
    r = cfg.mask_erode_px + 2
    box = (
        slice(max(rows[0] - r, 0), min(rows[-1] + r + 1, m.shape[0])),
        slice(max(cols[0] - r, 0), min(cols[-1] + r + 1, m.shape[1])),
    )
    mb, db = m[box], depth[box]
    if cfg.mask_erode_px > 0:
        mb = ndimage.binary_erosion(mb, structure=np.ones((3, 3), bool), iterations=cfg.mask_erode_px)
    kb = mb & (db > 0)
    if kb.any():
        # depth range over the valid readings of each 3x3 neighbourhood (missing readings are not edges)
        big = np.float32(1e3)
        hi = ndimage.maximum_filter(np.where(db > 0, db, -big), size=3)
        lo = ndimage.minimum_filter(np.where(db > 0, db, big), size=3)
        kb &= (hi - lo) <= np.float32(cfg.depth_edge_m)
        z = db[kb]
        if len(z):
            med = float(np.median(z))
            mad = float(np.median(np.abs(z - med)))
            limit = max(cfg.depth_outlier_min_m, cfg.depth_outlier_mad * 1.4826 * mad)
            kb &= np.abs(db - med) <= limit
    keep[box] = kb
    return keep, depth


def back_project(depth_m: ArrayLike, keep: ArrayLike, K: ArrayLike) -> FloatArray:
    """Camera-frame points (M, 3) of the ``keep`` pixels of an OpenCV z-depth image (row-major order)."""
    d = np.asarray(depth_m, dtype=np.float64)
    Km = np.asarray(K, dtype=np.float64)
    v, u = np.nonzero(np.asarray(keep, dtype=bool))
    z = d[v, u]
    return np.stack([(u - Km[0, 2]) / Km[0, 0] * z, (v - Km[1, 2]) / Km[1, 1] * z, z], axis=1)


@dataclass(frozen=True)
class FrameCloud:
    """A part's points at one frame, all cameras stacked: ``points_odom`` (M, 3), ``weights`` (M,) (inverse
    depth-noise variance, mean 1), ``viewpoints_odom`` (M, 3) (the centre of the camera that saw each
    point), ``n_pixels`` per camera."""

    points_odom: FloatArray
    weights: FloatArray
    viewpoints_odom: FloatArray
    n_pixels: dict[str, int]


def _voxel_groups(points: FloatArray, voxel_m: float) -> tuple[IntArray, IntArray]:
    """Voxel id (M,) of each point (ids 0..V-1) and the point count (V,) of each occupied voxel."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    return inverse.reshape(-1).astype(np.int64), counts.astype(np.int64)


def frame_cloud(views: Sequence[CameraView], cfg: ObjectReconstructionConfig) -> FrameCloud | None:
    """Stack the views' object points in ``odom`` and voxel-average them at ``cfg.model_voxel_m`` (one
    camera at a time, so each averaged point keeps its camera). None when fewer than ``cfg.min_points``
    points remain."""
    pts, wts, vps = [], [], []
    n_pixels: dict[str, int] = {}
    for view in views:
        n_pixels[view.camera] = int(view.keep.sum())
        if n_pixels[view.camera] == 0:
            continue
        p_cam = back_project(view.depth_m, view.keep, view.K)
        f = float(view.K[0, 0])
        sigma = cfg.depth_noise_sigma0_m + cfg.depth_noise_per_z2 * p_cam[:, 2] ** 2 / f
        p_odom = transform_points(view.T_odom_cam, p_cam)
        inverse, counts = _voxel_groups(p_odom, cfg.model_voxel_m)
        mean = np.stack([np.bincount(inverse, p_odom[:, i]) for i in range(3)], axis=1) / counts[:, None]
        # averaging n readings divides the variance by n
        var = np.bincount(inverse, sigma**2) / counts**2
        pts.append(mean)
        wts.append(1.0 / var)
        vps.append(np.broadcast_to(view.T_odom_cam[:3, 3], mean.shape))
    if not pts or sum(len(p) for p in pts) < cfg.min_points:
        return None
    w = np.concatenate(wts)
    return FrameCloud(np.concatenate(pts), w / w.mean(), np.concatenate(vps), n_pixels)
