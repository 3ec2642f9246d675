"""Image-quality figures of rendered views against reference images of the same view (pure functions).

Method: a view is compared over a boolean pixel mask (e.g. every pixel that is not the robot). Colours
are uint8 RGB; depths are z-depth in metres along the camera's optical axis (0 or non-finite = none).

* PSNR over the masked pixels, and PSNR after a per-image, per-channel gain/offset fit of the render to
  the reference by least squares (splat colours carry albedo seen under the demo's lighting, a simulator
  or a real camera shades differently: the fit removes what a global exposure change explains);
* SSIM (scikit-image, on grey, 7x7 windows) averaged over the masked pixels of its map;
* relative depth error ``|d - d_ref| / d_ref`` where both have a depth.

:class:`ViewStats` pools views: PSNRs from the summed squared error of all pixels (a view with few
pixels weighs little), SSIM as the pixel-weighted mean, depth error as the median over pooled pixels.

Failure modes: an empty mask contributes nothing (figures of a camera with no compared pixel are
``None``); a flat reference channel makes the gain fit degenerate, so its gain is fixed at 1 and only
the offset is fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from skimage.metrics import structural_similarity

BoolArray = NDArray[np.bool_]


def gain_offset_fit(
    reference: NDArray[np.uint8], ours: NDArray[np.uint8], mask: BoolArray
) -> NDArray[np.float64]:
    """``ours`` (H, W, 3) with each channel replaced by ``a c + b``, ``(a, b)`` the least-squares fit of
    the masked pixels to ``reference`` (float, not clipped)."""
    out = ours.astype(np.float64)
    if not mask.any():
        return out
    for ch in range(3):
        x = out[..., ch][mask]
        y = reference[..., ch][mask].astype(np.float64)
        var = float(x.var())
        a = float(np.mean((x - x.mean()) * (y - y.mean())) / var) if var > 1e-6 else 1.0
        b = float(y.mean() - a * x.mean())
        out[..., ch] = a * out[..., ch] + b
    return out


def squared_error(
    reference: NDArray[np.uint8], ours: NDArray[np.floating[Any]] | NDArray[np.uint8], mask: BoolArray
) -> float:
    """Sum over masked pixels and channels of the squared colour difference (0..255 units)."""
    d = reference[mask].astype(np.float64) - np.asarray(ours)[mask].astype(np.float64)
    return float(np.sum(d * d))


def psnr_from_sse(sse: float, n_values: int) -> float | None:
    """PSNR (dB, peak 255) of a summed squared error over ``n_values`` colour values; None without any."""
    if n_values <= 0:
        return None
    mse = sse / n_values
    return float("inf") if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def ssim_map(reference: NDArray[np.uint8], ours: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Per-pixel SSIM (H, W) of the grey images (7x7 windows, data range 255)."""
    g_ref = reference.astype(np.float64).mean(axis=2)
    g = ours.astype(np.float64).mean(axis=2)
    _, full = structural_similarity(g_ref, g, data_range=255.0, full=True)
    return np.asarray(full, dtype=np.float64)


def relative_depth_errors(
    reference_m: NDArray[np.floating[Any]], ours_m: NDArray[np.floating[Any]], mask: BoolArray
) -> NDArray[np.float64]:
    """``|d - d_ref| / d_ref`` at masked pixels where both depths are valid (finite, > 0)."""
    r = np.asarray(reference_m, dtype=np.float64)
    o = np.asarray(ours_m, dtype=np.float64)
    ok = mask & np.isfinite(r) & (r > 0) & np.isfinite(o) & (o > 0)
    return np.asarray(np.abs(o[ok] - r[ok]) / r[ok])


@dataclass
class ViewStats:
    """Figures pooled over views of one camera (see the module docstring)."""

    pixels: int = 0
    hole_pixels: int = 0
    sse: float = 0.0
    sse_fit: float = 0.0
    ssim_sum: float = 0.0
    depth_errors: list[NDArray[np.float64]] = field(default_factory=list)
    views: int = 0
    black_pixels: int = 0  # compared pixels rendered (near) black: what a hole looks like

    def add(
        self,
        reference: NDArray[np.uint8],
        ours: NDArray[np.uint8],
        mask: BoolArray,
        holes: BoolArray | None = None,
        reference_depth_m: NDArray[np.floating[Any]] | None = None,
        ours_depth_m: NDArray[np.floating[Any]] | None = None,
        ssim: NDArray[np.float64] | None = None,
    ) -> None:
        """Pool one view: ``mask`` the compared pixels, ``holes`` the render's uncovered pixels, depths in
        metres, ``ssim`` a precomputed :func:`ssim_map` of the whole image (computed when absent)."""
        n = int(mask.sum())
        self.views += 1
        if n == 0:
            return
        self.pixels += n
        if holes is not None:
            self.hole_pixels += int((holes & mask).sum())
        self.sse += squared_error(reference, ours, mask)
        self.sse_fit += squared_error(reference, gain_offset_fit(reference, ours, mask), mask)
        self.ssim_sum += float((ssim_map(reference, ours) if ssim is None else ssim)[mask].sum())
        self.black_pixels += int((ours[mask].max(axis=1) <= 8).sum())
        if reference_depth_m is not None and ours_depth_m is not None:
            self.depth_errors.append(relative_depth_errors(reference_depth_m, ours_depth_m, mask))

    def summary(self) -> dict[str, Any]:
        """``pixels``, ``views``, ``hole_fraction``, ``black_fraction``, ``psnr_db``, ``psnr_fit_db``,
        ``ssim``, ``depth_rel_median`` (None where there was nothing to measure)."""
        n = self.pixels

        def rnd(v: float | None, digits: int) -> float | None:
            return None if v is None or not math.isfinite(v) else round(v, digits)

        errors = np.concatenate(self.depth_errors) if self.depth_errors else np.zeros(0)
        return {
            "views": self.views,
            "pixels": n,
            "hole_fraction": rnd(self.hole_pixels / n, 4) if n else None,
            "black_fraction": rnd(self.black_pixels / n, 4) if n else None,
            "psnr_db": rnd(psnr_from_sse(self.sse, 3 * n), 2),
            "psnr_fit_db": rnd(psnr_from_sse(self.sse_fit, 3 * n), 2),
            "ssim": rnd(self.ssim_sum / n, 3) if n else None,
            "depth_rel_median": rnd(float(np.median(errors)), 4) if len(errors) else None,
        }
