"""Domain randomisation of the render stage: one draw of lighting and colour per trajectory (episode).

The paper applies "minimal light brightness domain randomization" to the foreground render; here a
:class:`DomainRandomization` carries a key-light direction and ambient level for the foreground renderer and
four colour jitters that :func:`color_jitter` applies to the composited frames, with torchvision's
``ColorJitter`` semantics (the reference most users know), applied in a fixed order:

1. brightness ``b``: ``x * b``;
2. contrast ``c``: blend with the image's mean grey, ``c * x + (1 - c) * mean(luma(x))``;
3. saturation ``s``: blend with the pixel's grey, ``s * x + (1 - s) * luma(x)``;
4. hue: rotate the HSV hue by ``hue_shift_deg`` (value and saturation kept), as torchvision's
   ``adjust_hue`` (``hue_factor = hue_shift_deg / 360``); not a YIQ rotation, which would keep luma instead.

``luma`` is ITU-R BT.601: ``0.299 R + 0.587 G + 0.114 B``. Each step works on floats in [0, 255] and clips
to that range, as torchvision clamps after each adjustment; the result is rounded to uint8 once. A neutral
step (factor 1, hue shift a multiple of 360 deg) is skipped, so neutral parameters return the input exactly.

Frames: the light direction is in the ``world`` frame (z up), a unit vector from the scene towards the light;
azimuth is measured in the world xy plane from +x towards +y, elevation up from that plane (as in
``services.spec``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

# The light when randomisation is off: the foreground renderer's default light
# (services.rendering.foreground.DEFAULT_LIGHT: direction (0.35, 0.25, 0.90), ambient 0.5), as azimuth and
# elevation. Written out, not imported: colour jitter must not pull in pybullet; a test keeps them equal.
DEFAULT_LIGHT_AZIMUTH_DEG = math.degrees(math.atan2(0.25, 0.35))  # 35.5 deg
DEFAULT_LIGHT_ELEVATION_DEG = math.degrees(math.atan2(0.90, math.hypot(0.35, 0.25)))  # 64.4 deg
DEFAULT_AMBIENT = 0.5

LUMA_601 = np.array([0.299, 0.587, 0.114], dtype=np.float32)


class RangeLike(Protocol):
    """A closed interval (``services.spec.Range``)."""

    @property
    def min(self) -> float: ...
    @property
    def max(self) -> float: ...


class DomainRandomizationSpecLike(Protocol):
    """The fields of ``services.spec.DomainRandomizationSpec`` read here."""

    @property
    def enabled(self) -> bool: ...
    @property
    def light_azimuth_deg(self) -> RangeLike: ...
    @property
    def light_elevation_deg(self) -> RangeLike: ...
    @property
    def ambient(self) -> RangeLike: ...
    @property
    def brightness(self) -> RangeLike: ...
    @property
    def contrast(self) -> RangeLike: ...
    @property
    def saturation(self) -> RangeLike: ...
    @property
    def hue_shift_deg(self) -> RangeLike: ...


def light_direction_world(azimuth_deg: float, elevation_deg: float) -> tuple[float, float, float]:
    """Unit vector in the world frame (z up) from the scene towards a light at ``azimuth_deg`` (in the xy
    plane, from +x towards +y) and ``elevation_deg`` (up from the xy plane)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


@dataclass(frozen=True)
class DomainRandomization:
    """One episode's draw of lighting and colour randomisation (see the module docstring for the maths).

    ``light_direction`` is the unit vector from the scene towards the key light, world frame (z up);
    ``ambient`` is the ambient light level as a fraction of full intensity; the colour factors are
    dimensionless (1 = unchanged), ``hue_shift_deg`` is degrees on the HSV colour wheel.
    """

    light_azimuth_deg: float = DEFAULT_LIGHT_AZIMUTH_DEG
    light_elevation_deg: float = DEFAULT_LIGHT_ELEVATION_DEG
    ambient: float = DEFAULT_AMBIENT
    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue_shift_deg: float = 0.0

    @property
    def light_direction(self) -> tuple[float, float, float]:
        """Unit vector, world frame (z up), from the scene towards the key light."""
        return light_direction_world(self.light_azimuth_deg, self.light_elevation_deg)

    @property
    def is_color_identity(self) -> bool:
        """True when :func:`color_jitter` returns its input unchanged."""
        return (
            self.brightness == 1.0
            and self.contrast == 1.0
            and self.saturation == 1.0
            and self.hue_shift_deg % 360.0 == 0.0
        )

    def to_json(self) -> dict[str, Any]:
        """The draw as a JSON-ready dict (for the render record), with the derived light direction."""
        out: dict[str, Any] = dataclasses.asdict(self)
        out["light_direction"] = list(self.light_direction)
        return out


def sample_domain_randomization(
    spec: DomainRandomizationSpecLike, rng: np.random.Generator
) -> DomainRandomization:
    """Draw one episode's randomisation, each value uniform on its spec range, in a fixed order (azimuth,
    elevation, ambient, brightness, contrast, saturation, hue), so a generator seeded per episode gives the
    same draw wherever the episode is rendered.

    A disabled spec returns the identity (colour factors 1, hue 0, the default light) and draws nothing.
    Elevation is uniform in degrees (not uniform over the sphere's cap), as the spec's ranges say.
    """
    if not spec.enabled:
        return DomainRandomization()

    def draw(r: RangeLike) -> float:
        return float(rng.uniform(r.min, r.max))

    return DomainRandomization(
        light_azimuth_deg=draw(spec.light_azimuth_deg),
        light_elevation_deg=draw(spec.light_elevation_deg),
        ambient=draw(spec.ambient),
        brightness=draw(spec.brightness),
        contrast=draw(spec.contrast),
        saturation=draw(spec.saturation),
        hue_shift_deg=draw(spec.hue_shift_deg),
    )


def rotate_hue(x: NDArray[np.float32], shift_deg: float) -> NDArray[np.float32]:
    """Rotate the HSV hue of float32 RGB ``(..., H, W, 3)`` in [0, 255] by ``shift_deg``, keeping HSV value
    and saturation (torchvision's ``adjust_hue``).

    The RGB <-> HSV conversions are OpenCV's float32 ones (hue in degrees [0, 360), value in the input's
    range): ~15x faster than the same formulas in numpy, which spends its time on per-channel strided passes.
    """
    shape = x.shape
    rows = np.ascontiguousarray(x, dtype=np.float32).reshape(-1, shape[-2], 3)  # cv2 takes 2-D images
    hsv: NDArray[np.float32] = np.asarray(cv2.cvtColor(rows, cv2.COLOR_RGB2HSV), dtype=np.float32)
    hue = hsv[..., 0]
    hue += np.float32(shift_deg % 360.0)
    hue[hue >= 360.0] -= 360.0
    return np.asarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), dtype=np.float32).reshape(shape)


def color_jitter(rgb: NDArray[np.uint8], dr: DomainRandomization) -> NDArray[np.uint8]:
    """Apply ``dr``'s brightness, contrast, saturation and hue (in that order) to RGB uint8 images, shaped
    ``(H, W, 3)`` or ``(N, H, W, 3)``; the contrast mean is per image. Returns uint8 of the same shape,
    equal to the input when ``dr.is_color_identity``. Colour is RGB order (not OpenCV's BGR)."""
    if rgb.dtype != np.uint8 or rgb.ndim not in (3, 4) or rgb.shape[-1] != 3:
        raise ValueError(
            f"color_jitter expects uint8 (H, W, 3) or (N, H, W, 3) RGB, got {rgb.dtype} {rgb.shape}"
        )
    if dr.is_color_identity:
        return rgb.copy()
    flat = np.ascontiguousarray(rgb).reshape(-1 if rgb.ndim == 4 else 1, rgb.shape[-3] * rgb.shape[-2], 3)
    x: NDArray[Any] = _brightness_contrast_saturation(
        flat, np.float32(dr.brightness), np.float32(dr.contrast), np.float32(dr.saturation), LUMA_601
    ).reshape(rgb.shape)
    if dr.hue_shift_deg % 360.0 != 0.0:
        x = rotate_hue(x, dr.hue_shift_deg)
    return np.rint(x).astype(np.uint8)


@numba.njit(cache=True, nogil=True)
def _brightness_contrast_saturation(
    rgb: np.ndarray, brightness: np.float32, contrast: np.float32, saturation: np.float32, luma: np.ndarray
) -> np.ndarray:
    """float32 (N, P, 3) in [0, 255] of uint8 images (N, P, 3): ``clip(brightness x)``, then contrast about
    each image's mean luma, then saturation about each pixel's luma, each clipped to [0, 255] (a factor of
    1 is skipped, as is its clip)."""
    n_img, n_px, _ = rgb.shape
    out = np.empty((n_img, n_px, 3), dtype=np.float32)
    lo, hi = np.float32(0.0), np.float32(255.0)
    for k in range(n_img):
        total = 0.0
        for i in range(n_px):
            for ch in range(3):
                v = np.float32(rgb[k, i, ch])
                if brightness != 1.0:
                    v = min(max(v * brightness, lo), hi)
                out[k, i, ch] = v
            total += out[k, i, 0] * luma[0] + out[k, i, 1] * luma[1] + out[k, i, 2] * luma[2]
        mean = np.float32(total / n_px)
        for i in range(n_px):
            if contrast != 1.0:
                for ch in range(3):
                    out[k, i, ch] = min(max(contrast * (out[k, i, ch] - mean) + mean, lo), hi)
            if saturation != 1.0:
                grey = out[k, i, 0] * luma[0] + out[k, i, 1] * luma[1] + out[k, i, 2] * luma[2]
                for ch in range(3):
                    out[k, i, ch] = min(max(saturation * (out[k, i, ch] - grey) + grey, lo), hi)
    return out
