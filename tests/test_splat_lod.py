"""Splat level of detail: moment matching against the analytic mixture moments (numpy, written out
again), the coverage and opacity rules, singletons and voxel counts, quaternions against scipy,
exact frustum culling, per-view level selection, and renders of a dense textured synthetic room and
of one exported house view against the full scene (PSNR, alpha)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from services.demo.sim.layout import house_layout
from services.demo.sim.world import robot_eye
from services.demo.sim.world_export import SPLATS, export_world
from services.rendering.splat_lod import (
    DEFAULT_COVERAGE,
    build_lod_levels,
    cells_in_view,
    lod_level_per_cell,
    lod_scene,
    lod_voxel_for,
    rotmat_to_quat_wxyz,
    select_lod,
)
from services.rendering.splat_raster import SplatRender, render_splats_torch
from services.rendering.splats import GaussianScene, SplatCamera, SplatSceneError, load_splat_scene

C0 = 0.28209479177387814


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> object:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam of an OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def _K(size: int, hfov_deg: float = 58.0) -> np.ndarray:
    f = 0.5 * size / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])


def _camera(
    eye: tuple[float, float, float], target: tuple[float, float, float], size: int = 224
) -> SplatCamera:
    return SplatCamera(_K(size), _look_at(np.array(eye), np.array(target)), size, size, near=0.05, far=30.0)


def _scene(
    means: ArrayLike, log_scales: ArrayLike, quats: ArrayLike, opacity: ArrayLike, sh: ArrayLike
) -> GaussianScene:
    """A float64 scene from activated parameters (opacity in (0, 1), log scales as stored)."""

    def t(a: ArrayLike) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=torch.float64)

    o = np.asarray(opacity, dtype=np.float64)
    return GaussianScene(t(means), t(log_scales), t(quats), t(np.log(o / (1 - o))), t(sh))


def _rot_np(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1)).as_matrix()


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return 10.0 * math.log10(1.0 / float(((a - b) ** 2).mean()))


# ---------------------------------------------------------------------------------------------------
# One hand-built voxel against the analytic mixture moments.


def _three_in_a_voxel() -> GaussianScene:
    """Three Gaussians in one 10 cm voxel (the grid's corner is their minimum mean) plus one alone
    1 m away."""
    rng = np.random.default_rng(3)
    means = np.array([[0.02, 0.03, 0.01], [0.07, 0.02, 0.04], [0.05, 0.08, 0.06], [1.05, 1.05, 1.05]])
    log_scales = np.log(
        [[0.01, 0.004, 0.001], [0.02, 0.01, 0.002], [0.006, 0.015, 0.003], [0.01, 0.01, 0.01]]
    )
    quats = rng.normal(size=(4, 4))
    opacity = [0.9, 0.5, 0.7, 0.8]
    sh = rng.normal(scale=0.3, size=(4, 4, 3))  # degree 1
    return _scene(means, log_scales, quats, opacity, sh)


def test_moment_matching_equals_the_analytic_mixture_moments() -> None:
    scene = _three_in_a_voxel()
    out = lod_scene(scene, 0.1, coverage=0.0)
    assert out.n == 2
    # Reference: weights o_i s1_i s2_i (two largest), mixture mean and covariance in numpy.
    mu = scene.means.numpy()[:3]
    s = np.exp(scene.log_scales.numpy()[:3])
    o = 1 / (1 + np.exp(-scene.opacity_logits.numpy()[:3]))
    R = _rot_np(scene.quats_wxyz.numpy()[:3])
    w = o * np.sort(s, axis=1)[:, 1:].prod(axis=1)
    mean = (w[:, None] * mu).sum(0) / w.sum()
    cov = sum(
        w[i] * (R[i] @ np.diag(s[i] ** 2) @ R[i].T + np.outer(mu[i] - mean, mu[i] - mean)) for i in range(3)
    )
    cov /= w.sum()
    sh = np.einsum("i,ikc->kc", w, scene.sh.numpy()[:3]) / w.sum()

    merged = int(np.argmin(out.means.numpy()[:, 0]))  # the far singleton sorts last in x
    np.testing.assert_allclose(out.means.numpy()[merged], mean, rtol=0, atol=1e-12)
    q = out.quats_wxyz.numpy()[merged]
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
    s_out = np.exp(out.log_scales.numpy()[merged])
    assert s_out[0] >= s_out[1] >= s_out[2]  # largest first: the thinnest axis is the third
    R_out = _rot_np(q)
    np.testing.assert_allclose(
        R_out @ np.diag(s_out**2) @ R_out.T, cov, rtol=0, atol=1e-12 * np.abs(cov).max()
    )
    np.testing.assert_allclose(out.sh.numpy()[merged], sh, rtol=1e-12, atol=1e-14)
    # Opacity: min(max o_i, sum o_i A_i / A_merged); here the mixture is spread, so the second term.
    o_out = 1 / (1 + np.exp(-out.opacity_logits.numpy()[merged]))
    expected = min(o.max(), w.sum() / (s_out[0] * s_out[1]))
    assert expected < o.max()
    np.testing.assert_allclose(o_out, expected, rtol=1e-9)
    # The far Gaussian is alone in its voxel: unchanged, bit for bit.
    for a, b in zip(out.tensors(), scene.tensors(), strict=True):
        assert torch.equal(a[1 - merged], b[3])


def test_coverage_grows_only_the_two_largest_axes_by_the_opacity_excess() -> None:
    # Eight flat, strongly overlapping discs in one voxel (a densely covered surface patch).
    g = np.stack(np.meshgrid([0.0, 0.01], [0.0, 0.01], [0.0], indexing="ij"), -1).reshape(-1, 3) + 0.002
    means = np.concatenate([g, g + [0.005, 0.003, 0.0]])
    sc = np.tile(np.log([0.012, 0.012, 0.0006]), (8, 1))
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (8, 1))
    opacity = np.full(8, 0.97)
    opacity[3] = 0.9
    scene = _scene(means, sc, quats, opacity, np.zeros((8, 1, 3)))
    plain, grown = lod_scene(scene, 0.05, coverage=0.0), lod_scene(scene, 0.05)
    full = lod_scene(scene, 0.05, coverage=1.0)
    assert plain.n == grown.n == full.n == 1
    s0, s1, s_full = (np.exp(x.log_scales.numpy()[0]) for x in (plain, grown, full))
    W = float((opacity * 0.012**2).sum())
    ratio = W / (0.97 * s0[0] * s0[1])
    assert ratio > 3.0  # overlapping discs: the plain merged Gaussian would hold a third of their opacity
    np.testing.assert_allclose(s1[:2], s0[:2] * ratio ** (DEFAULT_COVERAGE / 2), rtol=1e-12)
    assert s1[2] == pytest.approx(s0[2], rel=1e-12)  # the normal axis keeps its thickness
    np.testing.assert_allclose(grown.means.numpy(), plain.means.numpy(), atol=1e-15)
    # The cap binds: as opaque as the most opaque original; coverage = 1 keeps sum o_i A_i exactly.
    for x in (plain, grown, full):
        assert float(torch.sigmoid(x.opacity_logits[0])) == pytest.approx(0.97, rel=1e-9)
    assert 0.97 * s_full[0] * s_full[1] == pytest.approx(W, rel=1e-9)
    # Axes: same frame up to the sign of each axis (the quaternion may differ by axis flips).
    R0, R1 = _rot_np(plain.quats_wxyz.numpy()[0]), _rot_np(grown.quats_wxyz.numpy()[0])
    np.testing.assert_allclose(np.abs(np.sum(R0 * R1, axis=0)), 1.0, atol=1e-9)
    with pytest.raises(SplatSceneError, match="coverage"):
        lod_scene(scene, 0.05, coverage=-0.1)


def test_rotmat_to_quat_matches_scipy_including_half_turns() -> None:
    rng = np.random.default_rng(0)
    rots = Rotation.random(500, random_state=1).as_matrix()
    # Half turns about random axes (w = 0) and about each coordinate axis exercise every branch.
    axes = rng.normal(size=(20, 3))
    half = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    coord = Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix()
    R = np.concatenate([rots, half, coord, np.eye(3)[None]])
    q = rotmat_to_quat_wxyz(torch.as_tensor(R)).numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12) and (q[:, 0] >= 0).all()
    np.testing.assert_allclose(_rot_np(q), R, atol=1e-12)
    ref = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], axis=1)
    np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-12)  # same up to sign


def test_voxel_counts_on_a_lattice_and_singletons_unchanged() -> None:
    # A 8 x 8 x 8 lattice at 1 cm (cells k = 0..7), voxel 2 cm, plus an anchor alone at the grid's
    # minimum corner so every lattice point sits 0.375 or 0.875 of a voxel into its cell.
    n, s, v = 8, 0.01, 0.02
    k = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    lattice = (k + 0.5) * s
    anchor = np.full((1, 3), -v - 0.25 * s)
    means = np.concatenate([anchor, lattice])
    m = len(means)
    rng = np.random.default_rng(2)
    scene = _scene(
        means,
        np.log(rng.uniform(0.002, 0.006, size=(m, 3))),
        rng.normal(size=(m, 4)),
        rng.uniform(0.3, 0.95, size=m),
        rng.normal(scale=0.2, size=(m, 16, 3)),
    )
    out = lod_scene(scene, v)
    assert out.n == (n // 2) ** 3 + 1
    # The anchor's voxel key is the smallest: first row, bit for bit.
    for a, b in zip(out.tensors(), scene.tensors(), strict=True):
        assert torch.equal(a[0], b[0])
    # Each merged mean is the weighted mean of its 8 lattice points: inside their 1 cm-spaced cube.
    cell = np.floor((out.means.numpy()[1:] - anchor) / v)
    assert np.unique(cell, axis=0).shape[0] == (n // 2) ** 3
    # Voxels smaller than the spacing: nothing merges, the scene comes back unchanged.
    same = lod_scene(scene, 0.004)
    assert same.n == m and all(
        torch.equal(a, b) for a, b in zip(same.tensors(), scene.tensors(), strict=True)
    )


def test_lod_voxel_for_is_the_pixel_footprint() -> None:
    K = _K(224)  # fx = 202.06 px
    assert lod_voxel_for(K, 1.5, pixels=0.5) == pytest.approx(0.5 * 1.5 / K[0, 0])
    assert lod_voxel_for(K, 3.0) == pytest.approx(2 * lod_voxel_for(K, 1.5))
    assert lod_voxel_for(_K(448), 1.5) == pytest.approx(0.5 * lod_voxel_for(K, 1.5))
    with pytest.raises(SplatSceneError, match="positive"):
        lod_voxel_for(K, 0.0)
    with pytest.raises(SplatSceneError, match="K must"):
        lod_voxel_for(np.eye(2), 1.0)


# ---------------------------------------------------------------------------------------------------
# A dense textured synthetic room rendered at 224x224.


def _texture(p: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] at world points: 25 cm checker, 7 cm stripes and fine 2.5 cm speckle."""
    checker = (np.floor(p[:, 0] / 0.25) + np.floor(p[:, 1] / 0.25) + np.floor(p[:, 2] / 0.25)) % 2
    stripes = np.sin(2 * np.pi * (p[:, 0] + p[:, 1] + 0.5 * p[:, 2]) / 0.07)
    speckle = np.sin(2 * np.pi * p[:, 0] / 0.025) * np.sin(2 * np.pi * p[:, 2] / 0.025)
    base = np.stack([0.25 + 0.4 * checker, 0.45 + 0.1 * stripes, 0.5 - 0.2 * checker], 1)
    return np.clip(base + 0.1 * speckle[:, None], 0.0, 1.0)


def _dense_room(density: float = 2000.0, seed: int = 0) -> GaussianScene:
    """Floor 4 x 4 m, three 2.5 m walls and a 0.6 m box, sampled like the world exporter: uniform
    points, in-plane sigma 0.75 x spacing, normal sigma 5 % of that, opacity 0.97, degree-0 SH."""
    rng = np.random.default_rng(seed)
    rects = [  # origin, edge a, edge b (normal a x b)
        ((-2, -2, 0), (4, 0, 0), (0, 4, 0)),  # floor
        ((-2, 2, 0), (4, 0, 0), (0, 0, 2.5)),  # north wall
        ((-2, -2, 0), (0, 4, 0), (0, 0, 2.5)),  # west wall
        ((2, -2, 0), (0, 0, 2.5), (0, 4, 0)),  # east wall
        ((-0.3, 0.5, 0.6), (0.6, 0, 0), (0, 0.6, 0)),  # box top
        ((-0.3, 0.5, 0), (0, 0, 0.6), (0.6, 0, 0)),  # box south face
        ((-0.3, 0.5, 0), (0, 0.6, 0), (0, 0, 0.6)),  # box west face
        ((0.3, 0.5, 0), (0, 0, 0.6), (0, 0.6, 0)),  # box east face
    ]
    sigma = 0.75 / math.sqrt(density)
    parts = []
    for rect in rects:
        o, a, b = (np.asarray(x, dtype=np.float64) for x in rect)
        area = np.linalg.norm(np.cross(a, b))
        m = rng.poisson(density * area)
        uv = rng.uniform(size=(m, 2))
        xyz = o + uv[:, :1] * a + uv[:, 1:] * b
        R = np.stack([a / np.linalg.norm(a), b / np.linalg.norm(b), np.cross(a, b) / area], axis=1)
        xyzw = Rotation.from_matrix(R).as_quat()
        parts.append((xyz, np.tile(np.concatenate([xyzw[3:], xyzw[:3]]), (m, 1))))
    xyz = np.concatenate([p[0] for p in parts])
    quats = np.concatenate([p[1] for p in parts])
    n = len(xyz)
    sh = ((_texture(xyz) - 0.5) / C0)[:, None, :]
    log_s = np.tile(np.log([sigma, sigma, 0.05 * sigma]), (n, 1))
    return _scene(xyz, log_s, quats, np.full(n, 0.97), sh).to(dtype=torch.float32)


ROOM_VIEWS = [  # eye, target: across the room at the box, down at the floor, into a corner
    ((0.0, -1.8, 1.25), (0.0, 1.0, 0.4)),
    ((-1.0, -1.5, 1.25), (0.2, 0.4, 0.0)),
    ((0.5, -0.5, 1.25), (2.0, 2.0, 0.8)),
]


@pytest.fixture(scope="module")
def room() -> GaussianScene:
    return _dense_room()


@pytest.fixture(scope="module")
def room_full(room: GaussianScene) -> list[SplatRender]:
    return [render_splats_torch(room, _camera(e, t)) for e, t in ROOM_VIEWS]


def test_room_renders_at_224_close_to_full_with_coverage(
    room: GaussianScene, room_full: list[SplatRender]
) -> None:
    assert 90_000 < room.n < 100_000  # 47.4 m^2 at 2000 / m^2
    rows = []
    for voxel, coverage in ((0.02, DEFAULT_COVERAGE), (0.04, DEFAULT_COVERAGE), (0.04, 0.0)):
        lod = lod_scene(room, voxel, coverage=coverage)
        outs = [render_splats_torch(lod, _camera(e, t)) for e, t in ROOM_VIEWS]
        psnr = [_psnr(o.rgb, f.rgb) for o, f in zip(outs, room_full, strict=True)]
        alpha = [float((o.alpha - f.alpha).abs().mean()) for o, f in zip(outs, room_full, strict=True)]
        rows.append((lod.n, psnr, alpha))
        print(
            f"voxel {voxel} coverage {coverage}: {lod.n} of {room.n} splats, PSNR {np.round(psnr, 1)}, "
            f"alpha MAE {np.round(alpha, 4)}"
        )
    (n2, psnr2, alpha2), (n4, psnr4, alpha4), (n4p, psnr4p, alpha4p) = rows
    # Count: a filled 2 cm voxel holds ~0.8 samples on average at 2000/m^2; 4 cm voxels ~3.2.
    assert 0.55 * room.n < n2 < 0.8 * room.n and 0.2 * room.n < n4 < 0.35 * room.n
    # Measured: 2 cm 36.2-36.9 dB, alpha MAE <= 0.51 %; 4 cm 28.6-29.4 dB, <= 1.28 % (thresholds just
    # below). At 4 cm a voxel spans 6-8 px at these 1.5-2 m distances: blur, not gaps, costs the dB.
    assert min(psnr2) >= 35.0 and max(alpha2) < 0.007
    assert min(psnr4) >= 27.5 and max(alpha4) < 0.016
    # Pure moment matching at 4 cm leaves see-through gaps: several times the alpha error.
    assert n4p == n4 and min(alpha4p) > 3 * max(alpha4) and max(psnr4p) < min(psnr4)


def test_select_lod_is_exactly_culled_and_represents_each_gaussian_once(
    room: GaussianScene, room_full: list[SplatRender]
) -> None:
    levels = build_lod_levels(room, 0.02, 3)
    assert levels.voxel_m == (0.0, 0.02, 0.04, 0.08) and levels.n[0] == room.n
    # Every level keeps the scene's integrated opacity up to the coverage growth: with coverage = 1
    # exactly, so per level sum(o s1 s2) equals the originals'.
    exact = build_lod_levels(room, 0.02, 3, coverage=1.0)

    def mass(s: GaussianScene) -> float:
        sc = torch.exp(s.log_scales.double())
        return float((torch.sigmoid(s.opacity_logits.double()) * sc[:, 0] * sc[:, 1]).sum())

    for lvl in exact.scenes[1:]:
        assert mass(lvl) == pytest.approx(mass(room), rel=1e-5)
    for (eye, target), full in zip(ROOM_VIEWS, room_full, strict=True):
        cam = _camera(eye, target)
        level = lod_level_per_cell(exact, cam, 3.0)
        visible = cells_in_view(exact, cam)
        assert len(torch.unique(level[visible])) >= 2  # a real mix of levels
        assert 0.1 < float(visible.double().mean()) < 0.9  # and real culling
        sel = select_lod(exact, cam, 3.0)
        # Originals in the kept cells, counted from level 0's grouping, carry the same mass.
        start = exact.cell_start[0]
        cell_of = torch.repeat_interleave(torch.arange(len(start) - 1), start[1:] - start[:-1])
        kept = GaussianScene(*(t[visible[cell_of]] for t in exact.scenes[0].tensors()))
        assert mass(sel) == pytest.approx(mass(kept), rel=1e-5)
        # Culling is exact: what the culled cells hold renders to nothing. Compared with level 0 uncut
        # (the same rows in the same order), as reordering could swap Gaussians at equal depth.
        kept_out = render_splats_torch(kept, cam)
        assert kept.n < 0.9 * room.n and kept_out.n_visible == full.n_visible
        assert torch.equal(kept_out.rgb, render_splats_torch(exact.scenes[0], cam).rgb)
        # Tiny pixel budgets select level 0 everywhere: the full scene (reordered) and its render.
        tiny = render_splats_torch(select_lod(levels, cam, 1e-3), cam)
        assert torch.equal(tiny.rgb, render_splats_torch(levels.scenes[0], cam).rgb)
        assert float((tiny.rgb - full.rgb).abs().mean()) < 1e-6
        out = render_splats_torch(select_lod(levels, cam, 2.0), cam)
        assert _psnr(out.rgb, full.rgb) >= 30.0 and float((out.alpha - full.alpha).abs().mean()) < 0.01


def test_compiled_selection_equals_the_torch_selection(room: GaussianScene) -> None:
    """``select_lod`` on the CPU runs the compiled cell loop (``levels.flat`` set); without ``flat`` the
    torch functions: the same Gaussians in the same order, at several pixel budgets and near/far clips."""
    levels = build_lod_levels(room, 0.02, 3)
    assert levels.flat is not None and levels.flat.n == sum(levels.n)
    torch_only = dataclasses.replace(levels, flat=None)
    for eye, target in ROOM_VIEWS:
        for pixels, near, far in ((3.0, 0.01, 1000.0), (1.0, 0.5, 3.0), (8.0, 0.01, 1000.0)):
            cam = dataclasses.replace(_camera(eye, target), near=near, far=far)
            a, b = select_lod(levels, cam, pixels), select_lod(torch_only, cam, pixels)
            assert 0 < a.n < room.n
            for x, y in zip(a.tensors(), b.tensors(), strict=True):
                assert torch.equal(x, y)


# ---------------------------------------------------------------------------------------------------
# One view of the exported demo house.


def test_demo_house_view_adaptive_lod(tmp_path: Path) -> None:
    export_world(0, tmp_path, seed=0)
    scene = load_splat_scene(tmp_path / SPLATS)
    eye, target = robot_eye(house_layout(0, 0))
    cam = SplatCamera(_K(224), _look_at(eye, target), 224, 224, near=0.05, far=30.0)
    full = render_splats_torch(scene, cam)
    levels = build_lod_levels(scene, 0.02, 3)
    sel = select_lod(levels, cam, 2.0)
    out = render_splats_torch(sel, cam)
    psnr, alpha = _psnr(out.rgb, full.rgb), float((out.alpha - full.alpha).abs().mean())
    print(
        f"house: {scene.n} -> {sel.n} splats, pairs {full.n_pairs} -> {out.n_pairs}, PSNR {psnr:.1f}, "
        f"alpha MAE {alpha:.4f}"
    )
    assert psnr >= 35.0 and alpha < 0.005  # measured 37.1 dB, 0.23 %
    assert out.n_pairs < 0.8 * full.n_pairs  # the work the rasterizer does, not a timing
