"""CPU splat rasterizer: against an independent per-pixel numpy reference, analytic single-Gaussian
profiles, culling, SH, occlusion, expected depth, gradients (autograd vs finite differences), the
simulated world's splats (depth against a ray cast of the collider mesh) and the backend switch."""

from __future__ import annotations

import math
import resource
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from services.demo.sim.layout import house_layout
from services.demo.sim.world import robot_eye
from services.demo.sim.world_export import COLLIDER, SPLATS, export_world
from services.rendering.splat_composite_numba import numba_enabled
from services.rendering.splat_gsplat import GsplatUnavailableError, gsplat_available
from services.rendering.splat_ply import read_splats_ply
from services.rendering.splat_raster import (
    SplatRender,
    project_gaussians,
    render_splats,
    render_splats_torch,
)
from services.rendering.splats import (
    FLAT_SCALE_RATIO,
    GaussianScene,
    SplatCamera,
    SplatCameraError,
    SplatSceneError,
    load_splat_scene,
    scene_from_ply_dict,
)

C0 = 0.28209479177387814


# ---------------------------------------------------------------------------------------------------
# Helpers: cameras and an independent brute-force reference (numpy, float64, every pixel x every
# Gaussian, sorted by depth, the reference 3DGS forward math written out again).


def _look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0, 0, 1)) -> np.ndarray:
    """T_world_cam of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _K(width: int, height: int, hfov_deg: float) -> np.ndarray:
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _rot(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y**2 + z**2), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x**2 + z**2), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x**2 + y**2)], -1),
        ],
        -2,
    )


def _sh_basis(d: np.ndarray) -> np.ndarray:
    """(M, 16) real SH basis of the reference 3DGS ``eval_sh`` for unit directions d (M, 3)."""
    x, y, z = d.T
    xx, yy, zz = x * x, y * y, z * z
    c1 = 0.4886025119029199
    return np.stack(
        [
            np.full_like(x, C0),
            -c1 * y,
            c1 * z,
            -c1 * x,
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.31539156525252005 * (2 * zz - xx - yy),
            -1.0925484305920792 * x * z,
            0.5462742152960396 * (xx - yy),
            -0.5900435899266435 * y * (3 * xx - yy),
            2.890611442640554 * x * y * z,
            -0.4570457994644658 * y * (4 * zz - xx - yy),
            0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
            -0.4570457994644658 * x * (4 * zz - xx - yy),
            1.445305721320277 * z * (xx - yy),
            -0.5900435899266435 * x * (xx - 3 * yy),
        ],
        -1,
    )


def _reference_render(
    scene: GaussianScene, cam: SplatCamera, background: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute force: rgb (H, W, 3), alpha, expected depth. No tiles, no radius cut-off."""
    means, log_s, quats, logits, sh = (t.detach().double().numpy() for t in scene.tensors())
    T_cam_world = np.linalg.inv(cam.T_world_cam)
    p = means @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    sel = (p[:, 2] > cam.near) & (p[:, 2] < cam.far)
    p, means, log_s, quats, logits, sh = p[sel], means[sel], log_s[sel], quats[sel], logits[sel], sh[sel]
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    W, H = cam.width, cam.height
    x, y, z = p.T
    u, v = fx * x / z + cx, fy * y / z + cy
    lim_x = ((W - 0.5 - cx) / fx + 0.3 * W / 2 / fx, (cx + 0.5) / fx + 0.3 * W / 2 / fx)
    lim_y = ((H - 0.5 - cy) / fy + 0.3 * H / 2 / fy, (cy + 0.5) / fy + 0.3 * H / 2 / fy)
    tx = np.clip(x / z, -lim_x[1], lim_x[0]) * z
    ty = np.clip(y / z, -lim_y[1], lim_y[0]) * z
    J = np.zeros((len(z), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = fx / z, -fx * tx / z**2
    J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * ty / z**2
    R = _rot(quats)
    S2 = np.exp(2 * log_s)
    cov3 = R @ (S2[:, :, None] * np.swapaxes(R, 1, 2))
    Wm = T_cam_world[:3, :3]
    cov2 = J @ Wm @ cov3 @ Wm.T @ np.swapaxes(J, 1, 2) + 0.3 * np.eye(2)
    conic = np.linalg.inv(cov2)
    eye = cam.T_world_cam[:3, 3]
    d = means - eye
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = sh.shape[1]
    color = np.maximum(np.einsum("mk,mkc->mc", _sh_basis(d)[:, :k], sh) + 0.5, 0.0)
    opacity = 1 / (1 + np.exp(-logits))
    jj, ii = np.mgrid[0:H, 0:W].astype(np.float64)
    C = np.zeros((H, W, 3))
    D = np.zeros((H, W))
    A = np.zeros((H, W))
    T = np.ones((H, W))
    done = np.zeros((H, W), bool)
    for g in np.argsort(z, kind="stable"):
        dx, dy = ii - u[g], jj - v[g]
        power = -0.5 * (conic[g, 0, 0] * dx * dx + 2 * conic[g, 0, 1] * dx * dy + conic[g, 1, 1] * dy * dy)
        alpha = np.minimum(0.99, opacity[g] * np.exp(power))
        ok = (power <= 0) & (alpha >= 1 / 255) & ~done
        test_T = T * (1 - alpha)
        stop = ok & (test_T < 1e-4)
        done |= stop
        ok &= ~stop
        w = np.where(ok, alpha * T, 0.0)
        C += w[..., None] * color[g]
        D += w * z[g]
        A += w
        T = np.where(ok, test_T, T)
    rgb = np.clip(C + T[..., None] * background, 0, 1)
    depth = np.where(A > 0, D / np.maximum(A, 1e-300), 0.0)
    return rgb, A, depth


def _random_scene(n: int, cam: SplatCamera, seed: int, degree: int = 3) -> GaussianScene:
    """Gaussians in front of ``cam``: most inside the view, some beyond its edges, a few behind."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.8, 4.0, n)
    half_x = (cam.width / 2) / cam.K[0, 0]
    half_y = (cam.height / 2) / cam.K[1, 1]
    p_cam = np.stack([rng.uniform(-1.4, 1.4, n) * half_x * z, rng.uniform(-1.4, 1.4, n) * half_y * z, z], 1)
    p_cam[:3, 2] *= -1  # three behind the camera
    means = p_cam @ cam.T_world_cam[:3, :3].T + cam.T_world_cam[:3, 3]
    log_scales = np.log(rng.uniform(0.02, 0.25, (n, 3)))
    quats = rng.normal(size=(n, 4))
    logits = rng.normal(0.5, 2.0, n)
    k = (degree + 1) ** 2
    sh = rng.normal(0.0, 0.25, (n, k, 3))
    sh[:, 0] = (rng.uniform(0.1, 0.9, (n, 3)) - 0.5) / C0
    return GaussianScene(
        *(torch.tensor(a, dtype=torch.float32) for a in (means, log_scales, quats, logits, sh))
    )


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread: on this shared 2-core machine, with other processes running, OpenMP's
    fork/join over the rasterizer's many small ops made two threads 10-40x slower than one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def small_camera() -> SplatCamera:
    T = _look_at(np.array([0.3, -2.0, 1.1]), np.array([0.1, 1.0, 0.8]))
    return SplatCamera(K=_K(40, 30, 60.0), T_world_cam=T, width=40, height=30, near=0.1, far=50.0)


def _single(
    mean: tuple[float, float, float],
    sigma: float | tuple[float, float, float],
    opacity: float,
    rgb: tuple[float, float, float],
) -> tuple[np.ndarray, ...]:
    s = np.broadcast_to(np.asarray(sigma, float), (3,))
    return (
        np.asarray(mean, float)[None],
        np.log(s)[None],
        np.array([[1.0, 0, 0, 0]]),
        np.array([math.log(opacity / (1 - opacity))]),
        ((np.asarray(rgb, float) - 0.5) / C0)[None, None],
    )


def _scene_of(*gaussians: tuple[np.ndarray, ...], dtype: torch.dtype = torch.float32) -> GaussianScene:
    parts = [np.concatenate([g[i] for g in gaussians]) for i in range(5)]
    return GaussianScene(*(torch.tensor(a, dtype=dtype) for a in parts))


def _axis_camera(width: int = 41, height: int = 41, f: float = 50.0) -> SplatCamera:
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return SplatCamera(K=K, T_world_cam=np.eye(4), width=width, height=height, near=0.05, far=100.0)


# ---------------------------------------------------------------------------------------------------
# Against the brute-force reference.


def test_random_scene_matches_bruteforce_reference(small_camera: SplatCamera) -> None:
    scene = _random_scene(150, small_camera, seed=3)
    bg = (0.2, 0.4, 0.7)
    out = render_splats_torch(scene, small_camera, background=bg)
    rgb_ref, alpha_ref, depth_ref = _reference_render(scene, small_camera, np.array(bg))
    rgb, alpha, depth = (t.numpy().astype(np.float64) for t in (out.rgb, out.alpha, out.depth))
    assert rgb.shape == (30, 40, 3) and alpha.shape == depth.shape == (30, 40)
    err_rgb = np.abs(rgb - rgb_ref)
    err_alpha = np.abs(alpha - alpha_ref)
    print(f"rgb mean abs {err_rgb.mean():.2e} max {err_rgb.max():.2e}; alpha mean {err_alpha.mean():.2e}")
    assert err_rgb.mean() <= 1 / 255 / 4  # the spec's bound is 1/255; the 3-sigma tile cut-off costs less
    assert err_alpha.mean() <= 1 / 255 / 4
    assert np.percentile(err_rgb, 99) < 2 / 255
    covered = alpha_ref > 0.5
    assert covered.mean() > 0.5  # the scene covers the image: the comparison means something
    rel = np.abs(depth[covered] - depth_ref[covered]) / depth_ref[covered]
    assert np.median(rel) < 1e-3 and rel.max() < 0.05
    # Any of these mistakes breaks the bound: xyzw quaternions, f_rest read point-major, no SH.
    wrong_quat = GaussianScene(
        scene.means, scene.log_scales, scene.quats_wxyz[:, [1, 2, 3, 0]], scene.opacity_logits, scene.sh
    )
    n, k = scene.sh.shape[:2]
    rest = scene.sh[:, 1:].transpose(1, 2).reshape(n, -1)  # the PLY's channel-major f_rest
    wrong_sh = torch.cat([scene.sh[:, :1], rest.reshape(n, k - 1, 3)], dim=1)
    for bad in (
        wrong_quat,
        GaussianScene(scene.means, scene.log_scales, scene.quats_wxyz, scene.opacity_logits, wrong_sh),
    ):
        assert (
            np.abs(render_splats_torch(bad, small_camera, background=bg).rgb.numpy() - rgb_ref).mean()
            > 1 / 255
        )
    assert (
        np.abs(
            render_splats_torch(scene, small_camera, background=bg, sh_degree=0).rgb.numpy() - rgb_ref
        ).mean()
        > 1 / 255
    )


@pytest.mark.parametrize(("tile", "fast"), [(4, True), (8, True), (32, True), (16, False), (8, False)])
def test_other_tile_sizes_and_both_compositors_match_the_reference(
    small_camera: SplatCamera, tile: int, fast: bool
) -> None:
    """``fast``: the compiled per-pixel compositor (no autograd); else the vectorised torch one."""
    if fast:
        assert numba_enabled(), "numba is a pinned dependency: the fast path must be what runs here"
    scene = _random_scene(150, small_camera, seed=3)
    bg = (0.2, 0.4, 0.7)
    rgb_ref, alpha_ref, _ = _reference_render(scene, small_camera, np.array(bg))
    out = render_splats_torch(scene, small_camera, background=bg, tile=tile, fast=fast)
    assert np.abs(out.rgb.numpy() - rgb_ref).mean() <= 1 / 255 / 4
    assert np.abs(out.alpha.numpy() - alpha_ref).mean() <= 1 / 255 / 4
    with pytest.raises(SplatSceneError, match="tile"):
        render_splats_torch(scene, small_camera, tile=12)


def test_compiled_path_matches_the_torch_functions(small_camera: SplatCamera) -> None:
    """Projection, colour and binning compiled in one pass give the torch functions' Gaussians, pairs and
    image (float64 there vs the scene's float32 here: equal to rounding)."""
    from services.rendering.splat_raster import _bin_tiles, project_gaussians

    scene = _random_scene(400, small_camera, seed=11)
    bg = (0.1, 0.2, 0.3)
    fast = render_splats_torch(scene, small_camera, background=bg, tile=8, fast=True)
    slow = render_splats_torch(scene, small_camera, background=bg, tile=8, fast=False)
    assert "prepare" in fast.timings_ms  # the compiled pass ran
    proj = project_gaussians(scene, small_camera, 8)
    log_op = torch.nn.functional.logsigmoid(scene.opacity_logits.index_select(0, proj.index))
    n_tx = (small_camera.width + 7) // 8
    pairs, _ = _bin_tiles(proj.tiles, proj.depth, proj.means2d, proj.conic, log_op, n_tx, 8)
    assert fast.n_visible == len(proj.index) > 100
    assert abs(fast.n_pairs - len(pairs)) <= 2  # a borderline ellipse-tile test may round either way
    for a, b in ((fast.rgb, slow.rgb), (fast.alpha, slow.alpha)):
        assert np.abs(a.numpy() - b.numpy()).max() < 2e-4
    covered = slow.alpha.numpy() > 0.5
    assert np.allclose(fast.depth.numpy()[covered], slow.depth.numpy()[covered], rtol=1e-4)


def test_chunking_and_layer_steps_do_not_change_the_image(small_camera: SplatCamera) -> None:
    scene = _random_scene(120, small_camera, seed=5)
    ref = render_splats_torch(scene, small_camera, fast=False)
    np.testing.assert_allclose(
        render_splats_torch(scene, small_camera).rgb.numpy(), ref.rgb.numpy(), atol=2e-6
    )
    for layers, chunk in ((1, 256 * 4), (3, 3 * 256 * 2), (16, 1 << 24)):
        out = render_splats_torch(
            scene, small_camera, layers_per_step=layers, chunk_elements=chunk, fast=False
        )
        np.testing.assert_allclose(out.rgb.numpy(), ref.rgb.numpy(), atol=2e-6)
        np.testing.assert_allclose(out.alpha.numpy(), ref.alpha.numpy(), atol=2e-6)
    with pytest.raises(SplatSceneError, match="layers_per_step"):
        render_splats_torch(scene, small_camera, layers_per_step=17)


# ---------------------------------------------------------------------------------------------------
# Analytic cases.


def test_isotropic_gaussian_at_centre_has_the_analytic_profile() -> None:
    cam = _axis_camera()
    sigma, z, op = 0.12, 2.0, 0.8
    out = render_splats_torch(
        _scene_of(_single((0, 0, z), sigma, op, (0.9, 0.3, 0.1))), cam, background=(0, 0, 1)
    )
    s2 = (cam.K[0, 0] * sigma / z) ** 2 + 0.3  # EWA on the axis: (f sigma / z)^2 px^2 plus the dilation
    jj, ii = np.mgrid[0:41, 0:41]
    r2 = (ii - 20.0) ** 2 + (jj - 20.0) ** 2
    analytic = op * np.exp(-0.5 * r2 / s2)
    radius = math.ceil(3 * math.sqrt(s2))
    inside = (np.abs(ii - 20) <= radius) & (np.abs(jj - 20) <= radius) & (analytic >= 1 / 255)
    alpha = out.alpha.numpy()
    assert np.abs(alpha[inside] - analytic[inside]).max() < 1e-5
    assert np.all(alpha[analytic < 1 / 255] == 0)
    assert alpha[20, 20] == pytest.approx(op, abs=1e-6)
    rgb = out.rgb.numpy()
    expected = analytic[..., None] * np.array([0.9, 0.3, 0.1]) + (1 - analytic[..., None]) * np.array(
        [0, 0, 1]
    )
    assert np.abs(rgb[inside] - expected[inside]).max() < 1e-5
    assert np.allclose(out.depth.numpy()[inside], z, atol=1e-5)
    # Without the 0.3 px^2 dilation the profile is measurably different: the check above can fail.
    no_dilation = op * np.exp(-0.5 * r2 / (s2 - 0.3))
    assert np.abs(alpha[inside] - no_dilation[inside]).max() > 1e-3


def test_off_axis_gaussian_covariance_is_the_ewa_projection() -> None:
    cam = _axis_camera(64, 48, 60.0)
    mean, sigma = np.array([0.5, -0.3, 2.5]), np.array([0.05, 0.2, 0.1])
    q = np.array([0.9, 0.2, -0.3, 0.25])
    g = (mean[None], np.log(sigma)[None], q[None], np.array([1.0]), np.zeros((1, 1, 3)))
    proj = project_gaussians(_scene_of(g, dtype=torch.float64), cam)
    R = _rot(q[None])[0]
    x, y, z = mean
    f = cam.K[0, 0]
    J = np.array([[f / z, 0, -f * x / z**2], [0, f / z, -f * y / z**2]])
    cov = J @ R @ np.diag(sigma**2) @ R.T @ J.T + 0.3 * np.eye(2)
    np.testing.assert_allclose(proj.cov2d[0].numpy(), [cov[0, 0], cov[0, 1], cov[1, 1]], rtol=1e-10)
    np.testing.assert_allclose(proj.means2d[0].numpy(), [f * x / z + cam.K[0, 2], f * y / z + cam.K[1, 2]])
    assert proj.radius[0].item() == math.ceil(3 * math.sqrt(np.linalg.eigvalsh(cov).max()))


def test_gaussians_behind_or_outside_the_frustum_contribute_nothing() -> None:
    cam = _axis_camera()
    f = cam.K[0, 0]
    cases = {
        "behind": (0.0, 0.0, -2.0),
        "beyond far": (0.0, 0.0, 150.0),
        "left of view": (-3.0 * 2.0 * 20.5 / f, 0.0, 2.0),
        "below view": (0.0, 2.0 * 2.0 * 20.5 / f, 2.0),
    }
    for name, mean in cases.items():
        out = render_splats_torch(_scene_of(_single(mean, 0.05, 0.99, (1, 0, 0))), cam, background=(0, 1, 0))
        assert out.alpha.abs().max().item() == 0, name
        assert np.allclose(out.rgb.numpy(), [0, 1, 0]), name
        assert out.n_visible == 0, name
    # Positive control: centred just outside the left edge, its 3-sigma footprint reaches in.
    edge = _scene_of(_single((-(20.5 + 2.0) * 2.0 / f, 0.0, 2.0), 0.1, 0.99, (1, 0, 0)))
    out = render_splats_torch(edge, cam)
    assert out.alpha[20, 0].item() > 0.3 and out.alpha[20, 40].item() == 0


def test_sh_degree_0_colour_is_half_plus_c0_times_dc() -> None:
    cam = _axis_camera(17, 17)
    f_dc = np.array([0.8, -0.6, -3.0])  # the last channel clamps at 0
    g = (
        np.array([[0, 0, 3.0]]),
        np.log([[1.0, 1.0, 1.0]]),
        np.array([[1.0, 0, 0, 0]]),
        np.array([12.0]),
        f_dc[None, None],
    )
    out = render_splats_torch(_scene_of(g), cam)
    expected = 0.99 * np.maximum(0.5 + C0 * f_dc, 0)  # opacity ~1 clamps alpha at 0.99; black background
    np.testing.assert_allclose(out.rgb.numpy()[8, 8], expected, atol=1e-6)
    np.testing.assert_allclose(out.alpha.numpy()[8, 8], 0.99, atol=1e-6)


def test_near_gaussian_occludes_far_one_whatever_the_input_order() -> None:
    cam = _axis_camera(33, 33)
    near = _single((0, 0, 2.0), 0.3, 0.999, (1, 0, 0))
    far = _single((0, 0, 4.0), 0.6, 0.9, (0, 1, 0))
    for scene in (_scene_of(near, far), _scene_of(far, near)):
        out = render_splats_torch(scene, cam)
        r, g, _ = out.rgb.numpy()[16, 16]
        assert r == pytest.approx(0.99, abs=1e-5) and g == pytest.approx(0.01 * 0.9, abs=1e-5)
        assert out.depth[16, 16].item() == pytest.approx((0.99 * 2 + 0.009 * 4) / 0.999, rel=1e-5)
    out = render_splats_torch(_scene_of(_single((0, 0, 5.0), 0.3, 0.999, (1, 0, 0)), far), cam)
    r, g, _ = out.rgb.numpy()[16, 16]
    assert g == pytest.approx(0.9, abs=1e-5) and r == pytest.approx(0.1 * 0.99, abs=1e-5)  # red now behind


def test_early_termination_drops_the_gaussian_that_would_end_the_pixel() -> None:
    cam = _axis_camera(17, 17)
    # Alphas 0.99, 0.98, 0.99: T = 2e-4 after two; the third would give 2e-6 < 1e-4, so it is skipped
    # and the pixel keeps T = 2e-4 of background.
    layers = [
        _single((0, 0, z), 1.0, op, rgb)
        for z, op, rgb in ((2, 0.999, (1, 0, 0)), (3, 0.98, (0, 1, 0)), (4, 0.999, (0, 0, 1)))
    ]
    out = render_splats_torch(_scene_of(*layers), cam, background=(1, 1, 1))
    np.testing.assert_allclose(out.alpha.numpy()[8, 8], 1 - 2e-4, atol=1e-6)
    np.testing.assert_allclose(out.rgb.numpy()[8, 8], [0.99 + 2e-4, 0.0098 + 2e-4, 2e-4], atol=1e-6)


def test_depth_is_expected_not_median() -> None:
    """Two half-transparent layers on the axis: weights 0.5 and 0.25, expected depth (0.5 * 2 + 0.25 * 4)
    / 0.75 = 2.667 m, where the median depth (transmittance crossing 0.5) would be 2 m."""
    cam = _axis_camera(17, 17)
    out = render_splats_torch(
        _scene_of(_single((0, 0, 2.0), 1.0, 0.5, (1, 1, 1)), _single((0, 0, 4.0), 1.0, 0.5, (1, 1, 1))), cam
    )
    assert out.alpha[8, 8].item() == pytest.approx(0.75, abs=1e-5)
    assert out.depth[8, 8].item() == pytest.approx(8 / 3, abs=1e-4)
    empty = render_splats_torch(_scene_of(_single((0, 0, -2.0), 1.0, 0.5, (1, 1, 1))), cam)
    assert empty.depth.abs().max().item() == 0


# ---------------------------------------------------------------------------------------------------
# Gradients.


def test_gradients_flow_and_match_finite_differences(small_camera: SplatCamera) -> None:
    base = _random_scene(30, small_camera, seed=11).to(dtype=torch.float64)
    rng = np.random.default_rng(0)
    target = torch.tensor(rng.uniform(0, 1, (30, 40, 3)))

    def loss_of(s: GaussianScene) -> torch.Tensor:
        out = render_splats_torch(s, small_camera, background=(0.1, 0.2, 0.3))
        return ((out.rgb - target) ** 2).sum() + 0.01 * (out.depth * out.alpha).sum()

    params = [t.clone().requires_grad_(True) for t in base.tensors()]
    loss = loss_of(GaussianScene(*params))
    loss.backward()
    names = ("means", "log_scales", "quats_wxyz", "opacity_logits", "sh")
    for name, p in zip(names, params, strict=True):
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max().item() > 1e-6, name
    # Central differences on entries with the largest gradients.
    for i, p in enumerate(params):
        assert p.grad is not None
        flat = p.grad.flatten()
        j = int(flat.abs().argmax())
        eps = 1e-6
        plus, minus = [t.detach().clone() for t in params], [t.detach().clone() for t in params]
        plus[i].view(-1)[j] += eps
        minus[i].view(-1)[j] -= eps
        fd = (loss_of(GaussianScene(*plus)) - loss_of(GaussianScene(*minus))).item() / (2 * eps)
        assert fd == pytest.approx(flat[j].item(), rel=1e-4, abs=1e-6), names[i]


def test_background_is_differentiable(small_camera: SplatCamera) -> None:
    scene = _random_scene(40, small_camera, seed=2, degree=0)  # colours in [0.1, 0.9]: nothing clamps
    bg = torch.tensor([0.3, 0.3, 0.3], requires_grad=True)
    out = render_splats_torch(scene, small_camera, background=bg)
    out.rgb.sum().backward()
    assert bg.grad is not None
    np.testing.assert_allclose(bg.grad.numpy(), (1 - out.alpha.detach()).sum().item(), rtol=1e-4)


# ---------------------------------------------------------------------------------------------------
# Loading.


def test_ply_dict_reads_f_rest_channel_major_and_2dgs_as_flat() -> None:
    n, k = 4, 16
    d: dict[str, np.ndarray] = {a: np.arange(n, dtype=np.float32) for a in ("x", "y", "z")}
    for c in range(3):
        d[f"f_dc_{c}"] = np.full(n, float(c), np.float32)
    for c in range(3):
        for j in range(k - 1):
            d[f"f_rest_{c * (k - 1) + j}"] = np.full(n, 100.0 * c + j, np.float32)
    d["opacity"] = np.zeros(n, np.float32)
    d["scale_0"], d["scale_1"] = np.full(n, -3.0, np.float32), np.full(n, -4.0, np.float32)
    for i, v in enumerate((1.0, 0.0, 0.0, 0.0)):
        d[f"rot_{i}"] = np.full(n, v, np.float32)
    scene = scene_from_ply_dict(d)
    assert scene.sh_degree == 3
    sh = scene.sh.numpy()
    for c in range(3):
        assert sh[0, 0, c] == c
        np.testing.assert_array_equal(sh[:, 1:, c], np.broadcast_to(100.0 * c + np.arange(15), (n, 15)))
    # 2DGS: no scale_2 -> third axis FLAT_SCALE_RATIO times the smaller in-plane one.
    np.testing.assert_allclose(
        np.exp(scene.log_scales[:, 2].numpy()), math.exp(-4.0) * FLAT_SCALE_RATIO, rtol=1e-5
    )
    d0 = {key: val for key, val in d.items() if not key.startswith("f_rest")}
    assert scene_from_ply_dict(d0).sh_degree == 0
    with pytest.raises(SplatSceneError, match="f_rest"):
        scene_from_ply_dict({**d0, "f_rest_0": d["f_rest_0"]})
    with pytest.raises(SplatSceneError, match="'y'"):
        scene_from_ply_dict({key: val for key, val in d.items() if key != "y"})


def test_scene_and_camera_validation() -> None:
    with pytest.raises(SplatSceneError, match="log_scales"):
        GaussianScene(
            torch.zeros(3, 3), torch.zeros(2, 3), torch.zeros(3, 4), torch.zeros(3), torch.zeros(3, 1, 3)
        )
    with pytest.raises(SplatSceneError, match="K ="):
        GaussianScene(
            torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 4), torch.zeros(3), torch.zeros(3, 5, 3)
        )
    K = _K(32, 24, 60)
    with pytest.raises(SplatCameraError, match="rotation"):
        SplatCamera(K, np.diag([1.0, 1.0, -1.0, 1.0]), 32, 24)
    with pytest.raises(SplatCameraError, match="near"):
        SplatCamera(K, np.eye(4), 32, 24, near=0.0)
    with pytest.raises(SplatCameraError, match="fx, fy"):
        SplatCamera(np.eye(3) * -1, np.eye(4), 32, 24)


# ---------------------------------------------------------------------------------------------------
# Backends.


def test_backend_auto_is_torch_here_and_gsplat_needs_cuda(small_camera: SplatCamera) -> None:
    scene = _random_scene(20, small_camera, seed=1)
    assert not gsplat_available()  # no CUDA on this machine
    out = render_splats(scene, small_camera, backend="auto")
    assert isinstance(out, SplatRender) and out.backend == "torch"
    np.testing.assert_array_equal(out.rgb.numpy(), render_splats_torch(scene, small_camera).rgb.numpy())
    with pytest.raises(GsplatUnavailableError, match="CUDA"):
        render_splats(scene, small_camera, backend="gsplat")
    with pytest.raises(SplatSceneError, match="backend"):
        render_splats(scene, small_camera, backend="vulkan")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------
# The simulated world's splats.


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("splat_world")
    export_world(0, out, seed=0, splats_per_m2=600.0)
    return out


def _mesh_depth(mesh: trimesh.Trimesh, cam: SplatCamera) -> np.ndarray:
    """z-depth (H, W) of the first mesh hit per pixel centre (vectorised Moller-Trumbore), inf if none."""
    jj, ii = np.mgrid[0 : cam.height, 0 : cam.width]
    d_cam = np.stack(
        [(ii - cam.K[0, 2]) / cam.K[0, 0], (jj - cam.K[1, 2]) / cam.K[1, 1], np.ones(ii.shape)], -1
    )
    d = d_cam.reshape(-1, 3) @ cam.T_world_cam[:3, :3].T  # world direction with camera z = 1
    o = cam.T_world_cam[:3, 3]
    tri = mesh.vertices[mesh.faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    best = np.full(len(d), np.inf)
    for start in range(0, len(d), 512):
        dr = d[start : start + 512, None, :]
        pvec = np.cross(dr, e2[None])
        det = np.sum(e1[None] * pvec, -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = o - tri[None, :, 0]
            uu = np.sum(tvec * pvec, -1) * inv
            qvec = np.cross(tvec, e1[None])
            vv = np.sum(dr * qvec, -1) * inv
            t = np.sum(e2[None] * qvec, -1) * inv
        hit = (np.abs(det) > 1e-12) & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 1e-6)
        best[start : start + 512] = np.where(hit, t, np.inf).min(axis=1)
    return best.reshape(cam.height, cam.width)  # t is the camera z because d has camera z = 1


def test_world_splats_render_the_room_from_inside(world: Path) -> None:
    scene = load_splat_scene(world / SPLATS)
    assert scene.n == len(read_splats_ply(world / SPLATS)["x"]) > 50_000
    eye, target = robot_eye(house_layout(0, 0))
    cam = SplatCamera(_K(96, 72, 70.0), _look_at(eye, target), 96, 72, near=0.05, far=30.0)
    t0 = time.perf_counter()
    out = render_splats_torch(scene, cam)
    ms = 1e3 * (time.perf_counter() - t0)
    print(f"world {scene.n} splats at 96x72: {ms:.0f} ms, {out.n_visible} visible, {out.n_pairs} pairs")
    alpha = out.alpha.numpy()
    assert (alpha > 0.9).mean() > 0.9
    rgb = out.rgb.numpy()
    assert 0.1 < rgb.mean() < 0.9 and rgb.reshape(-1, 3).std(axis=0).min() > 0.02  # textured, not flat
    # Depth against a ray cast of the collider. Expected depth of front-to-back composited splats is
    # biased towards the camera on surfaces seen obliquely (the nearer splats of the overlapping few
    # get the larger weights): a few cm on this floor and table, ~0 on a wall seen head-on.
    mesh = trimesh.load(world / COLLIDER, force="mesh")
    assert isinstance(mesh, trimesh.Trimesh)
    truth = _mesh_depth(mesh, cam)
    ok = (alpha > 0.99) & np.isfinite(truth)
    assert ok.mean() > 0.8
    err = out.depth.numpy()[ok] - truth[ok]
    print(
        f"depth - collider ray cast: median {np.median(err) * 100:.1f} cm, |.| p75 "
        f"{np.percentile(np.abs(err), 75) * 100:.1f} cm"
    )
    assert -0.06 < np.median(err) <= 0.0 and np.percentile(np.abs(err), 75) < 0.10
    # A camera pitched 8.5 degrees off breaks that bound (the check can fail).
    T_wrong = cam.T_world_cam @ _look_at(np.zeros(3), np.array([0.0, 0.15, 1.0]), up=(0, -1, 0))
    wrong = render_splats_torch(scene, SplatCamera(cam.K, T_wrong, 96, 72, near=0.05, far=30.0))
    assert np.percentile(np.abs(wrong.depth.numpy()[ok] - truth[ok]), 75) > 0.10
    # Head-on at the north wall (above the table) the bias vanishes.
    eye_w = np.array([eye[0], eye[1], 1.6])
    cam_w = SplatCamera(
        _K(32, 24, 30.0), _look_at(eye_w, eye_w + np.array([0.0, 1.0, 0.0])), 32, 24, 0.05, 30.0
    )
    wall = render_splats_torch(scene, cam_w)
    truth_w = _mesh_depth(mesh, cam_w)
    assert (wall.alpha.numpy() > 0.9).all() and np.allclose(truth_w, 3.6, atol=1e-6)
    assert np.abs(wall.depth.numpy() - truth_w).max() < 1e-3


@pytest.mark.slow
def test_world_render_timing_at_224_and_1280x800(tmp_path: Path) -> None:
    """Benchmark on the full-density export (~420k splats): prints ms per frame with 2 and 1 torch
    threads (min and median of 3, and the CPU time of the process)."""
    export_world(0, tmp_path, seed=0)
    scene = load_splat_scene(tmp_path / SPLATS)
    eye, target = robot_eye(house_layout(0, 0))
    for threads in (2, 1):
        torch.set_num_threads(threads)
        for w, h in ((224, 224), (1280, 800)):
            cam = SplatCamera(_K(w, h, 70.0), _look_at(eye, target), w, h, near=0.05, far=30.0)
            times, cpu = [], []
            for _ in range(3):
                t0, c0 = time.perf_counter(), time.process_time()
                out = render_splats_torch(scene, cam)
                times.append(1e3 * (time.perf_counter() - t0))
                cpu.append(1e3 * (time.process_time() - c0))
            stages = {k: round(v) for k, v in out.timings_ms.items()}
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(
                f"{scene.n} splats {w}x{h} threads={threads}: min {min(times):.0f} ms, median "
                f"{np.median(times):.0f} ms (cpu {min(cpu):.0f} ms), last {stages}, {out.n_visible} visible, "
                f"{out.n_pairs} pairs, peak RSS {rss:.0f} MiB"
            )
            assert (out.alpha.numpy() > 0.9).mean() > 0.9
