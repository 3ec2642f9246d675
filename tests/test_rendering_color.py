"""Domain randomisation draws and colour jitter, against independent references (PIL's ImageEnhance for
brightness/contrast/saturation, the standard library's colorsys for the HSV hue rotation)."""

from __future__ import annotations

import colorsys
import json
import math

import numpy as np
import pytest
from PIL import Image, ImageEnhance

from services.rendering.color import (
    DEFAULT_AMBIENT,
    DEFAULT_LIGHT_AZIMUTH_DEG,
    DEFAULT_LIGHT_ELEVATION_DEG,
    DomainRandomization,
    color_jitter,
    light_direction_world,
    sample_domain_randomization,
)
from services.spec import DomainRandomizationSpec, Range


def _random_rgb(shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _pil(rgb: np.ndarray) -> Image.Image:
    return Image.fromarray(rgb, mode="RGB")


def _max_diff(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int32) - b.astype(np.int32)).max())


# ---- colour jitter ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(31, 47, 3), (3, 16, 24, 3)])
def test_neutral_parameters_are_bit_exact_identity(shape: tuple[int, ...]) -> None:
    rgb = _random_rgb(shape)
    for dr in (
        DomainRandomization(),
        DomainRandomization(hue_shift_deg=360.0),
        DomainRandomization(hue_shift_deg=-720.0),
        sample_domain_randomization(DomainRandomizationSpec(enabled=False), np.random.default_rng(1)),
    ):
        out = color_jitter(rgb, dr)
        assert out.dtype == np.uint8 and out.shape == rgb.shape
        np.testing.assert_array_equal(out, rgb)
        assert out is not rgb


def test_brightness_two_doubles_dark_pixels_and_clips_bright_ones() -> None:
    rgb = _random_rgb((40, 40, 3))
    out = color_jitter(rgb, DomainRandomization(brightness=2.0))
    dark = rgb <= 127
    np.testing.assert_array_equal(out[dark], 2 * rgb[dark].astype(np.int32))
    # Clipped at 255 rather than wrapped around (200 * 2 mod 256 would be 144).
    np.testing.assert_array_equal(out[~dark], 255)


def test_saturation_zero_gives_bt601_grey() -> None:
    rgb = _random_rgb((30, 50, 3), seed=2)
    out = color_jitter(rgb, DomainRandomization(saturation=0.0))
    assert np.array_equal(out[..., 0], out[..., 1]) and np.array_equal(out[..., 1], out[..., 2])
    # PIL's "L" conversion is ITU-R 601-2 luma in integer arithmetic (rounded): our float luma rounds alike
    # up to a tie.
    luma = np.asarray(_pil(rgb).convert("L"))
    assert _max_diff(out[..., 0], luma) <= 1


@pytest.mark.parametrize(
    ("field", "factor", "enhancer"),
    [
        ("brightness", 0.6, ImageEnhance.Brightness),
        ("brightness", 1.7, ImageEnhance.Brightness),
        ("contrast", 0.4, ImageEnhance.Contrast),
        ("contrast", 1.8, ImageEnhance.Contrast),
        ("saturation", 0.3, ImageEnhance.Color),
        ("saturation", 2.5, ImageEnhance.Color),
    ],
)
def test_single_adjustments_match_pil_image_enhance(field: str, factor: float, enhancer: type) -> None:
    """torchvision's semantics are PIL's ImageEnhance ones (blend with black, with the mean grey, with the
    pixel's grey); PIL rounds its grey to an integer and truncates, hence a tolerance of one level."""
    rgb = _random_rgb((37, 53, 3), seed=3)
    ours = color_jitter(rgb, DomainRandomization(**{field: factor}))
    pil = np.asarray(enhancer(_pil(rgb)).enhance(factor))
    assert _max_diff(ours, pil) <= 1


def _colorsys_hue_shift(rgb: np.ndarray, shift_deg: float) -> np.ndarray:
    out = np.empty(rgb.shape, dtype=np.float64)
    for idx in np.ndindex(rgb.shape[:-1]):
        h, s, v = colorsys.rgb_to_hsv(*(rgb[idx] / 255.0))
        out[idx] = np.array(colorsys.hsv_to_rgb((h + shift_deg / 360.0) % 1.0, s, v)) * 255.0
    return np.rint(out).astype(np.uint8)


@pytest.mark.parametrize("shift_deg", [3.0, -17.5, 120.0, 180.0, -150.0, 359.0])
def test_hue_rotation_matches_colorsys(shift_deg: float) -> None:
    rgb = _random_rgb((24, 32, 3), seed=4)
    ours = color_jitter(rgb, DomainRandomization(hue_shift_deg=shift_deg))
    assert _max_diff(ours, _colorsys_hue_shift(rgb, shift_deg)) <= 1


def test_hue_full_turn_and_two_half_turns_are_identity() -> None:
    rgb = _random_rgb((24, 32, 3), seed=5)
    from services.rendering.color import rotate_hue

    # Through the HSV conversion (color_jitter skips a whole turn): within one level of the input.
    full = np.rint(rotate_hue(rgb.astype(np.float32), 360.0)).astype(np.uint8)
    assert _max_diff(full, rgb) <= 1
    half = color_jitter(rgb, DomainRandomization(hue_shift_deg=180.0))
    assert _max_diff(color_jitter(half, DomainRandomization(hue_shift_deg=180.0)), rgb) <= 1
    # A hue rotation keeps HSV value (the max channel) exactly up to rounding.
    assert _max_diff(half.max(axis=-1), rgb.max(axis=-1)) <= 1


def test_hue_120_maps_primaries_round_the_wheel() -> None:
    primaries = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]]], dtype=np.uint8)
    out = color_jitter(primaries, DomainRandomization(hue_shift_deg=120.0))
    expected = np.array([[[0, 255, 0], [0, 0, 255], [255, 0, 0], [128, 128, 128]]], dtype=np.uint8)
    assert _max_diff(out, expected) <= 1


def test_batch_equals_per_image_with_per_image_contrast_mean() -> None:
    dark = _random_rgb((20, 30, 3), seed=6) // 4
    bright = 255 - _random_rgb((20, 30, 3), seed=7) // 4
    batch = np.stack([dark, bright])
    dr = DomainRandomization(brightness=1.1, contrast=1.6, saturation=0.7, hue_shift_deg=25.0)
    out = color_jitter(batch, dr)
    np.testing.assert_array_equal(out[0], color_jitter(dark, dr))
    np.testing.assert_array_equal(out[1], color_jitter(bright, dr))
    # The contrast mean is each image's own (a batch-wide mean, ~128 here, would shift both far from PIL's).
    only_contrast = color_jitter(batch, DomainRandomization(contrast=1.6))
    for k, image in enumerate((dark, bright)):
        assert _max_diff(only_contrast[k], np.asarray(ImageEnhance.Contrast(_pil(image)).enhance(1.6))) <= 1


def test_color_jitter_refuses_non_rgb_uint8() -> None:
    with pytest.raises(ValueError, match="uint8"):
        color_jitter(np.zeros((4, 4, 3), dtype=np.float32), DomainRandomization(brightness=1.5))
    with pytest.raises(ValueError, match="RGB"):
        color_jitter(np.zeros((4, 4), dtype=np.uint8), DomainRandomization(brightness=1.5))


# ---- sampling -------------------------------------------------------------------------------------------


def test_light_direction_is_the_unit_vector_towards_the_light() -> None:
    np.testing.assert_allclose(light_direction_world(0.0, 0.0), (1.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(light_direction_world(90.0, 0.0), (0.0, 1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(light_direction_world(-37.0, 90.0), (0.0, 0.0, 1.0), atol=1e-12)
    np.testing.assert_allclose(light_direction_world(45.0, 45.0), (0.5, 0.5, math.sqrt(0.5)), atol=1e-12)


def test_default_light_is_the_foreground_renderers_default() -> None:
    from services.rendering.foreground import DEFAULT_LIGHT

    direction = np.asarray(DEFAULT_LIGHT.direction) / np.linalg.norm(DEFAULT_LIGHT.direction)
    np.testing.assert_allclose(DomainRandomization().light_direction, direction, atol=1e-12)
    assert DomainRandomization().ambient == DEFAULT_LIGHT.ambient


def test_to_json_round_trips_through_json() -> None:
    dr = sample_domain_randomization(DomainRandomizationSpec(), np.random.default_rng(3))
    record = json.loads(json.dumps(dr.to_json()))
    fields = {k: v for k, v in record.items() if k != "light_direction"}
    assert DomainRandomization(**fields) == dr
    np.testing.assert_allclose(record["light_direction"], dr.light_direction, atol=0)


def test_disabled_spec_gives_identity_and_draws_nothing() -> None:
    rng = np.random.default_rng(11)
    dr = sample_domain_randomization(DomainRandomizationSpec(enabled=False), rng)
    assert dr == DomainRandomization(
        light_azimuth_deg=DEFAULT_LIGHT_AZIMUTH_DEG,
        light_elevation_deg=DEFAULT_LIGHT_ELEVATION_DEG,
        ambient=DEFAULT_AMBIENT,
        brightness=1.0,
        contrast=1.0,
        saturation=1.0,
        hue_shift_deg=0.0,
    )
    assert dr.is_color_identity
    assert rng.random() == np.random.default_rng(11).random()


def test_same_seed_same_draw_other_seed_other_draw() -> None:
    spec = DomainRandomizationSpec()
    a = sample_domain_randomization(spec, np.random.default_rng(42))
    b = sample_domain_randomization(spec, np.random.default_rng(42))
    c = sample_domain_randomization(spec, np.random.default_rng(43))
    assert a == b
    assert a != c


def test_draws_respect_and_cover_the_ranges() -> None:
    spec = DomainRandomizationSpec(
        light_azimuth_deg=Range(min=-30.0, max=60.0),
        light_elevation_deg=Range(min=20.0, max=40.0),
        ambient=Range(min=0.1, max=0.9),
        brightness=Range(min=0.5, max=1.5),
        contrast=Range(min=0.8, max=0.8),
        saturation=Range(min=0.0, max=2.0),
        hue_shift_deg=Range(min=-90.0, max=10.0),
    )
    rng = np.random.default_rng(7)
    draws = [sample_domain_randomization(spec, rng) for _ in range(2000)]
    for name in (
        "light_azimuth_deg",
        "light_elevation_deg",
        "ambient",
        "brightness",
        "saturation",
        "hue_shift_deg",
    ):
        r = getattr(spec, name)
        values = np.array([getattr(d, name) for d in draws])
        assert values.min() >= r.min and values.max() <= r.max, name
        width = r.max - r.min
        # Uniform: both ends reached within 1 % of the width, and the mean near the centre.
        assert values.min() < r.min + 0.01 * width and values.max() > r.max - 0.01 * width, name
        assert abs(values.mean() - (r.min + r.max) / 2) < 0.03 * width, name
    assert all(d.contrast == 0.8 for d in draws)
    for d in draws[:50]:
        x, y, z = d.light_direction
        assert math.isclose(x * x + y * y + z * z, 1.0, rel_tol=1e-12)
        assert math.isclose(math.degrees(math.atan2(y, x)), d.light_azimuth_deg, abs_tol=1e-9)
        assert math.isclose(math.degrees(math.asin(z)), d.light_elevation_deg, abs_tol=1e-9)
