"""Imperfections of real sensors, applied to ideal simulated measurements. Pure functions, seeded.

* Depth (structured-light/stereo RGB-D): disparity quantisation (depth steps grow with z^2),
  distance-dependent Gaussian noise (sigma = a + b (z - z0)^2, after Nguyen et al. 2012 for
  Kinect-class sensors), dropouts at depth discontinuities and a few random ones, range limits.
  Output is uint16 millimetres with 0 = no reading.
* RGB: slowly varying exposure and white-balance gains (auto-exposure hunting), shot noise.
* Odometry: wheel odometry integrated from the true body-frame motion with scale errors,
  per-step noise and a yaw bias, so the pose drifts with distance travelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from services.demo.sim.motion import smooth_noise
from services.geometry.motion import wrap_angle

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DepthNoise:
    baseline_m: float = 0.075
    subpixel: float = 1.0 / 8.0
    sigma_a_m: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0_m: float = 0.4
    edge_jump_m: float = 0.06
    edge_dropout_p: float = 0.5
    random_dropout_p: float = 0.002


@dataclass(frozen=True)
class RGBNoise:
    exposure_sigma: float = 0.06
    white_balance_sigma: float = 0.025
    drift_frames: float = 25.0
    read_noise: float = 1.5  # digital numbers (0..255)


@dataclass(frozen=True)
class OdometryNoise:
    linear_scale_sigma: float = 0.015
    angular_scale_sigma: float = 0.02
    linear_step_sigma_m: float = 0.0004
    angular_step_sigma_rad: float = 0.0006
    yaw_bias_rad_per_m: float = 0.004


def depth_in_range(depth_m: NDArray[np.floating], min_m: float, max_m: float) -> NDArray[np.bool_]:
    """Pixels a sensor with range ``[min_m, max_m]`` reads (inf = nothing hit)."""
    z = np.asarray(depth_m)
    return np.isfinite(z) & (z >= min_m) & (z <= max_m)


def ideal_depth_mm(depth_m: NDArray[np.floating], min_m: float, max_m: float) -> NDArray[np.uint16]:
    """Noise-free depth as uint16 millimetres, 0 outside the sensor range."""
    ok = depth_in_range(depth_m, min_m, max_m)
    return np.where(
        ok, np.round(np.nan_to_num(np.asarray(depth_m, dtype=np.float64), posinf=0.0) * 1000), 0
    ).astype(np.uint16)


def simulate_depth(
    depth_m: NDArray[np.floating],
    fx: float,
    min_m: float,
    max_m: float,
    rng: np.random.Generator,
    cfg: DepthNoise = DepthNoise(),
) -> NDArray[np.uint16]:
    """Realistic depth (uint16 mm, 0 = invalid) from ideal z-depth ``depth_m`` (inf = nothing hit)."""
    z = np.asarray(depth_m, dtype=np.float64).copy()
    valid = depth_in_range(z, min_m, max_m)
    zc = np.where(valid, z, 1.0)  # placeholder where there is no reading (masked out below)
    # stereo disparity quantisation: d = f b / z quantised to 1/8 px
    disp = fx * cfg.baseline_m / zc
    disp = np.round(disp / cfg.subpixel) * cfg.subpixel
    zq = fx * cfg.baseline_m / np.maximum(disp, 1e-6)
    sigma = cfg.sigma_a_m + cfg.sigma_b * (zc - cfg.sigma_z0_m) ** 2
    zn = zq + rng.normal(size=z.shape) * sigma
    # dropouts at depth discontinuities (occlusion shadows, flying pixels removed)
    # no-reading pixels count as far away, so borders with them are depth edges too
    zedge = np.where(valid, z, max_m + 1.0)
    zmax = ndimage.maximum_filter(zedge, size=3)
    zmin = ndimage.minimum_filter(zedge, size=3)
    edge = (zmax - zmin) > cfg.edge_jump_m
    drop = (edge & (rng.random(z.shape) < cfg.edge_dropout_p)) | (rng.random(z.shape) < cfg.random_dropout_p)
    out = np.where(valid & ~drop, np.round(zn * 1000.0), 0.0)
    return np.clip(out, 0, 65535).astype(np.uint16)


def camera_gains(n_frames: int, rng: np.random.Generator, cfg: RGBNoise = RGBNoise()) -> FloatArray:
    """(n_frames, 3) per-channel multiplicative gains: exposure (common) times white balance (per channel)."""
    exposure = smooth_noise(rng, n_frames, 1, cfg.exposure_sigma, cfg.drift_frames)
    wb = smooth_noise(rng, n_frames, 3, cfg.white_balance_sigma, cfg.drift_frames * 2)
    return np.exp(exposure + wb)


def simulate_rgb(
    rgb: NDArray[np.uint8], gains: FloatArray, rng: np.random.Generator, cfg: RGBNoise = RGBNoise()
) -> NDArray[np.uint8]:
    """Apply per-channel gains in linear light (sRGB approximated by gamma 2.2) and sensor read noise.

    The tone change is a 256-entry lookup table per channel (exact for 8-bit input).
    """
    levels = np.arange(256, dtype=np.float64) / 255.0
    lut = 255.0 * np.clip(levels[:, None] ** 2.2 * np.asarray(gains)[None, :], 0.0, 1.0) ** (1 / 2.2)
    out = np.empty(rgb.shape, dtype=np.float32)
    for c in range(3):
        out[..., c] = lut[:, c].astype(np.float32)[rgb[..., c]]
    out += rng.standard_normal(size=rgb.shape, dtype=np.float32) * np.float32(cfg.read_noise)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def simulate_odometry(
    base_world: FloatArray, rng: np.random.Generator, cfg: OdometryNoise = OdometryNoise()
) -> FloatArray:
    """Odometry poses (N, 3) in the odometry frame (= the true start pose) from true world poses (N, 3).

    The body-frame increments between frames are perturbed (scale error per run, noise per step,
    yaw bias proportional to distance) and integrated, as wheel odometry does.
    """
    n = len(base_world)
    s_lin = 1.0 + rng.normal() * cfg.linear_scale_sigma
    s_ang = 1.0 + rng.normal() * cfg.angular_scale_sigma
    out = np.zeros((n, 3))
    for k in range(1, n):
        dxw, dyw = base_world[k, 0] - base_world[k - 1, 0], base_world[k, 1] - base_world[k - 1, 1]
        th_prev = base_world[k - 1, 2]
        c, s = math.cos(th_prev), math.sin(th_prev)
        dx_b, dy_b = c * dxw + s * dyw, -s * dxw + c * dyw
        dth = float(wrap_angle(base_world[k, 2] - th_prev))
        dist = math.hypot(dx_b, dy_b)
        moving = dist > 1e-6 or abs(dth) > 1e-6
        dx_b = dx_b * s_lin + (rng.normal() * cfg.linear_step_sigma_m if moving else 0.0)
        dy_b = dy_b * s_lin
        dth = (
            dth * s_ang
            + (rng.normal() * cfg.angular_step_sigma_rad if moving else 0.0)
            + dist * cfg.yaw_bias_rad_per_m
        )
        th = out[k - 1, 2]
        out[k, 0] = out[k - 1, 0] + math.cos(th) * dx_b - math.sin(th) * dy_b
        out[k, 1] = out[k - 1, 1] + math.sin(th) * dx_b + math.cos(th) * dy_b
        out[k, 2] = th + dth
    return out


def world_to_odom(base_world: FloatArray, start: FloatArray) -> FloatArray:
    """Express world base poses (N, 3) in the frame of the start pose ``start`` (x, y, yaw)."""
    c, s = math.cos(start[2]), math.sin(start[2])
    d = base_world[:, :2] - start[:2]
    return np.column_stack(
        [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], base_world[:, 2] - start[2]]
    )
