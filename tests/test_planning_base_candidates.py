"""Base candidates (rings x rays around the object) and the object-relative source base pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.base_candidates import (
    BaseCandidateConfig,
    BaseCandidateError,
    base_candidates,
    in_bearing_sector,
    object_relative_base,
)


def _T(x: float, y: float, z: float, yaw: float, tilt_x: float = 0.0) -> np.ndarray:
    cz, sz, cx, sx = math.cos(yaw), math.sin(yaw), math.cos(tilt_x), math.sin(tilt_x)
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = (x, y, z)
    return T


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.asarray((np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


def _bearing_in_base(cands: np.ndarray, p_obj: np.ndarray) -> np.ndarray:
    return _wrap(np.arctan2(p_obj[1] - cands[:, 1], p_obj[0] - cands[:, 0]) - cands[:, 2])


def test_object_relative_base_90deg_rotation_and_translation() -> None:
    # source: object at (1, 0) yaw 0, base at the origin facing it. New: object at (3, 2) yaw 90 deg.
    # in the object's frame the base sits at (-1, 0) with yaw 0 -> world (3, 2) + Rz(90)(-1, 0) = (3, 1),
    # yaw 90 deg (the object is again straight ahead)
    out = object_relative_base(
        _T(1.0, 0.0, 0.8, 0.0), np.array([0.0, 0.0, 0.0]), _T(3.0, 2.0, 0.9, math.pi / 2)
    )
    assert out == pytest.approx([3.0, 1.0, math.pi / 2], abs=1e-12)
    # an off-axis base: (1, -0.5, yaw 0.3) relative (0, -0.5) -> Rz(90)(0, -0.5) = (0.5, 0)
    out = object_relative_base(
        _T(1.0, 0.0, 0.8, 0.0), np.array([1.0, -0.5, 0.3]), _T(3.0, 2.0, 0.8, math.pi / 2)
    )
    assert out == pytest.approx([3.5, 2.0, 0.3 + math.pi / 2], abs=1e-12)


def test_object_relative_base_ignores_constant_tilt_and_wraps_yaw() -> None:
    # an object lying on its side (tilted 90 deg about x) turned by 90 deg about world z: same answer
    src, new = _T(1.0, 0.0, 0.8, 0.0, tilt_x=math.pi / 2), _T(3.0, 2.0, 0.9, math.pi / 2, tilt_x=math.pi / 2)
    out = object_relative_base(src, np.array([0.0, 0.0, 0.0]), new)
    assert out == pytest.approx([3.0, 1.0, math.pi / 2], abs=1e-12)
    # yaw 3.0 + 1.0 wraps to 4 - 2 pi; position turned about the object: (1, 0) + Rz(1)(-1, 0)
    out = object_relative_base(_T(0.0, 0.0, 0.0, 0.0), np.array([-1.0, 0.0, 3.0]), _T(1.0, 0.0, 0.0, 1.0))
    assert out == pytest.approx([1.0 - math.cos(1.0), -math.sin(1.0), 4.0 - 2 * math.pi], abs=1e-12)


def test_candidate_count_bearing_radii_and_order() -> None:
    p_obj = np.array([2.0, 1.0])
    base_ref = np.array([2.0 - 0.7, 1.0, 0.4])  # 0.7 m west of the object, yaw 0.4 (object 0.4 rad right)
    beta = -0.4
    cfg = BaseCandidateConfig(rings=4, rays=12)
    cands = base_candidates(p_obj, base_ref, cfg)
    assert cands.shape == (4 * 12 + 1, 3)
    assert cands[0] == pytest.approx(base_ref, abs=1e-15)
    assert np.all(np.abs(_wrap(_bearing_in_base(cands, p_obj) - beta)) < 1e-9)
    assert np.all((cands[:, 2] > -math.pi) & (cands[:, 2] <= math.pi))

    rel = cands[1:, :2] - p_obj
    r = np.hypot(rel[:, 0], rel[:, 1])
    assert np.all((r >= 0.45 - 1e-12) & (r <= 1.0 + 1e-12))
    # the first non-source candidates lie on the source ray (bearing pi from the object), on the ring
    # closest to 0.7 m first: radii 0.45, 0.6333, 0.8167, 1.0 -> 0.6333, 0.8167, 0.45, 1.0
    phi = np.arctan2(rel[:, 1], rel[:, 0])
    assert np.all(np.abs(_wrap(phi[:4] - math.pi)) < 1e-12)
    assert r[:4] == pytest.approx([0.45 + 0.55 / 3, 0.45 + 1.1 / 3, 0.45, 1.0], abs=1e-12)
    # rays ordered by angular distance from the source bearing; 12 distinct rays 30 deg apart, no -180/180
    offsets = np.abs(_wrap(phi[::4] - math.pi))
    assert np.all(np.diff(offsets) >= -1e-12)
    assert np.sort(offsets) == pytest.approx(np.radians([0, 30, 30, 60, 60, 90, 90, 120, 120, 150, 150, 180]))
    assert len(np.unique(np.round(_wrap(phi), 9))) == 12


def test_candidates_without_source_and_narrow_fan() -> None:
    p_obj = np.array([0.0, 0.0])
    base_ref = np.array([0.0, 0.8, -math.pi / 2])  # north of the object, facing it: beta = 0
    cfg = BaseCandidateConfig(rings=3, rays=5, ray_spread_deg=60.0, include_source=False)
    cands = base_candidates(p_obj, base_ref, cfg)
    assert cands.shape == (15, 3)
    phi = np.arctan2(cands[:, 1], cands[:, 0])
    off = _wrap(phi - math.pi / 2)
    assert np.all(np.abs(off) <= math.radians(60.0) + 1e-9)
    # spread < 180 keeps both fan edges (endpoint included): -60, -30, 0, 30, 60 deg
    assert np.sort(np.unique(np.round(np.degrees(off), 6))) == pytest.approx([-60, -30, 0, 30, 60])
    assert np.all(np.abs(_wrap(_bearing_in_base(cands, p_obj))) < 1e-9)
    # first: the source ray on the ring closest to 0.8 m (radii 0.45, 0.725, 1.0), facing the object
    assert cands[0] == pytest.approx([0.0, 0.725, -math.pi / 2], abs=1e-12)


def test_bad_config_raises() -> None:
    with pytest.raises(BaseCandidateError, match="radius"):
        BaseCandidateConfig(radius_min_m=1.2, radius_max_m=1.0)
    with pytest.raises(BaseCandidateError, match="ray_spread"):
        BaseCandidateConfig(ray_spread_deg=200.0)
    with pytest.raises(BaseCandidateError, match="rings"):
        BaseCandidateConfig(rings=0)
    with pytest.raises(BaseCandidateError, match="p_obj_xy"):
        base_candidates(np.zeros(3), np.zeros(3))


@pytest.mark.parametrize("variants", [2, 4, 16])
def test_symmetric_variant_sectors_partition_the_rays(variants: int) -> None:
    # a symmetric object tried in V yaw variants: variant j's reference pose is the source's rotated by
    # 2 pi j / V about the object; each candidate ray belongs to exactly one variant's sector, the one
    # whose reference bearing is nearest
    p_obj = np.array([1.0, -0.5])
    ref0 = np.array([0.2, -0.9, 0.4])
    cfg = BaseCandidateConfig(rings=3, rays=16)
    owners = []
    for j in range(variants):
        a = 2 * math.pi * j / variants
        rel = ref0[:2] - p_obj
        ref = np.array(
            [
                p_obj[0] + math.cos(a) * rel[0] - math.sin(a) * rel[1],
                p_obj[1] + math.sin(a) * rel[0] + math.cos(a) * rel[1],
                ref0[2] + a,
            ]
        )
        ring = base_candidates(p_obj, ref0, cfg)[1:]  # the same rays for every variant: variant 0's fan
        owners.append(in_bearing_sector(ring, p_obj, ref, math.pi / variants))
        phi = np.arctan2(ring[:, 1] - p_obj[1], ring[:, 0] - p_obj[0])
        phi_ref = math.atan2(ref[1] - p_obj[1], ref[0] - p_obj[0])
        assert np.all(np.abs(_wrap(phi[owners[-1]] - phi_ref)) <= math.pi / variants + 1e-9)
    counts = np.sum(owners, axis=0)
    np.testing.assert_array_equal(counts, 1)
    if variants == cfg.rays:  # one ray (all its rings) per variant: the one at its own reference bearing
        assert all(int(o.sum()) == cfg.rings for o in owners)
