"""Depth compositing of factorized rendering: mesh foreground over the splat background.

A foreground sample wins where it is in front of the background (its depth is smaller than the
background's expected depth, or the background has nothing there); elsewhere the background shows.
The foreground may be rendered ``factor`` x ``factor`` times larger than the output (supersampled):
each output pixel then blends the mean colour of its winning foreground samples with the background
by their coverage (the fraction of samples that won), which anti-aliases robot and object edges
without rendering the (expensive) background any larger. Depths are metres along the optical axis of
one camera; background depth ``<= 0`` or non-finite means "nothing there".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Composite:
    """``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres (0 = nothing: the format of depth
    streams); ``labels`` (H, W) uint8 foreground label where the foreground covers at least half the
    pixel, else 0; ``coverage`` (H, W) float32 in [0, 1]."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    labels: NDArray[np.uint8]
    coverage: NDArray[np.float32]


@numba.njit(cache=True, nogil=True)
def _composite_kernel(
    bg_rgb: np.ndarray,  # (H, W, 3) float32
    bg_depth: np.ndarray,  # (H, W) float32
    fg_rgb: np.ndarray,  # (fH, fW, 3) uint8
    fg_depth: np.ndarray,  # (fH, fW) float32, inf = no hit
    fg_labels: np.ndarray,  # (fH, fW) uint8 (or a dummy when has_labels is False)
    has_labels: bool,
    f: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per output pixel: the samples that beat the background's depth, their mean colour blended by
    coverage, and the nearest winning sample's depth and label where they are the majority (the first
    of equal depths in row-major sample order)."""
    h, w = bg_depth.shape
    rgb = np.empty((h, w, 3), dtype=np.float32)
    depth = np.empty((h, w), dtype=np.float32)
    labels = np.zeros((h, w), dtype=np.uint8)
    coverage = np.zeros((h, w), dtype=np.float32)
    ff = f * f
    for j in range(h):
        for i in range(w):
            d_bg = bg_depth[j, i]
            valid = math.isfinite(d_bg) and d_bg > 0
            far = d_bg if valid else np.float32(np.inf)
            n = 0
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            best = np.float32(np.inf)
            bj = 0
            bi = 0
            for sj in range(j * f, j * f + f):
                for si in range(i * f, i * f + f):
                    d = fg_depth[sj, si]
                    if d < far:  # inf (no hit) and NaN never win
                        n += 1
                        s0 += np.float32(fg_rgb[sj, si, 0])
                        s1 += np.float32(fg_rgb[sj, si, 1])
                        s2 += np.float32(fg_rgb[sj, si, 2])
                        if d < best:
                            best, bj, bi = d, sj, si
            c = np.float32(n / ff)
            coverage[j, i] = c
            r = min(max(bg_rgb[j, i, 0], np.float32(0.0)), np.float32(1.0)) * np.float32(255.0)
            g = min(max(bg_rgb[j, i, 1], np.float32(0.0)), np.float32(1.0)) * np.float32(255.0)
            b = min(max(bg_rgb[j, i, 2], np.float32(0.0)), np.float32(1.0)) * np.float32(255.0)
            depth[j, i] = d_bg if valid else np.float32(0.0)
            if n > 0:
                inv = np.float32(1.0) / np.float32(n)
                one_c = np.float32(1.0) - c
                r = c * (s0 * inv) + one_c * r
                g = c * (s1 * inv) + one_c * g
                b = c * (s2 * inv) + one_c * b
                if 2 * n >= ff:
                    depth[j, i] = best
                    if has_labels:
                        labels[j, i] = fg_labels[bj, bi]
            rgb[j, i, 0] = r
            rgb[j, i, 1] = g
            rgb[j, i, 2] = b
    return rgb, depth, labels, coverage


def composite(
    bg_rgb: NDArray[np.floating],
    bg_depth: NDArray[np.floating],
    fg_rgb: NDArray[np.uint8],
    fg_depth: NDArray[np.floating],
    fg_labels: NDArray[np.uint8] | None,
    factor: int = 1,
) -> Composite:
    """Composite one view. ``bg_rgb`` (H, W, 3) in [0, 1], ``bg_depth`` (H, W); the foreground arrays are
    (factor H, factor W, ...) with ``fg_depth`` ``inf`` where nothing was hit; ``fg_labels`` may be None
    (labels out are then 0). One compiled pass over the output pixels (numba)."""
    h, w = bg_depth.shape
    f = int(factor)
    if fg_depth.shape != (h * f, w * f) or fg_rgb.shape[:2] != fg_depth.shape:
        raise ValueError(
            f"foreground {fg_depth.shape} is not {f}x the background {(h, w)} (or rgb/depth disagree)"
        )
    rgb, depth, labels, coverage = _composite_kernel(
        np.ascontiguousarray(bg_rgb, dtype=np.float32),
        np.ascontiguousarray(bg_depth, dtype=np.float32),
        np.ascontiguousarray(fg_rgb, dtype=np.uint8),
        np.ascontiguousarray(fg_depth, dtype=np.float32),
        np.ascontiguousarray(fg_labels, dtype=np.uint8)
        if fg_labels is not None
        else np.zeros((1, 1), np.uint8),
        fg_labels is not None,
        f,
    )
    out_rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return Composite(out_rgb, depth, labels, coverage)
