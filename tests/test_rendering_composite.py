"""Factorized rendering: camera resizing, depth compositing, and the robot/object foreground in front of
and behind a splat wall, with OpenCV and OpenGL conventions checked against a projected point."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch
import trimesh

from services.rendering.cameras import RenderCamera, render_camera
from services.rendering.composite import composite
from services.rendering.foreground import PybulletForegroundRenderer, face_colour_atlas
from services.rendering.gl import project_points
from services.rendering.splat_raster import render_splats
from services.rendering.splats import GaussianScene
from services.robots.model import Robot, load_robot

C0 = 0.28209479177387814
# OpenCV camera at the origin looking along world +x (x right = world -y, y down = world -z)
T_WORLD_CAM = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
)
WALL_X = 2.0
WALL_RGB = (0.2, 0.4, 0.8)


def _camera(width: int = 96, height: int = 64, hfov_deg: float = 60.0) -> RenderCamera:
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return RenderCamera("test", K, width, height, 0.05, 10.0)


def _wall(x: float = WALL_X, half: float = 2.0, step: float = 0.02) -> GaussianScene:
    """Opaque flat Gaussians tiling the plane ``world x = x`` (|y|, |z - 1| <= half)."""
    g = np.arange(-half, half + 1e-9, step)
    yy, zz = np.meshgrid(g, g)
    n = yy.size
    means = np.stack([np.full(n, x), yy.ravel(), 1.0 + zz.ravel()], axis=1)
    log_scales = np.tile([math.log(1e-4), math.log(step), math.log(step)], (n, 1))  # flat along x
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    opacity = np.full(n, 6.0)
    sh = np.zeros((n, 1, 3))
    sh[:, 0] = (np.asarray(WALL_RGB) - 0.5) / C0
    return GaussianScene(
        *(torch.as_tensor(a, dtype=torch.float32) for a in (means, log_scales, quats, opacity, sh))
    )


def _red_box(size: float = 0.3) -> trimesh.Trimesh:
    box = trimesh.creation.box((size, size, size))
    box.visual.vertex_colors = np.tile([220, 30, 30, 255], (len(box.vertices), 1)).astype(np.uint8)
    return box


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("tiago_dual")


@pytest.fixture(scope="module")
def fg(robot: Robot) -> Iterator[PybulletForegroundRenderer]:
    with PybulletForegroundRenderer(robot, {"box": _red_box()}) as r:
        yield r


def _pose(x: float, y: float = 0.0, z: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _render(fg: PybulletForegroundRenderer, robot: Robot, box_x: float, cam: RenderCamera, factor: int = 1):
    # the robot parked 30 m behind the camera: only the box can be in view
    fg.set_state(
        np.array([-30.0, 0.0, 0.0]),
        dict(zip(robot.joint_names, robot.neutral_joints(), strict=True)),
        {},
        {"box": _pose(box_x)},
    )
    bg = render_splats(_wall(), cam.splat_camera(T_WORLD_CAM), background=(0.0, 0.0, 0.0), backend="torch")
    f = fg.render(cam.supersampled(factor) if factor > 1 else cam, T_WORLD_CAM)
    return composite(bg.rgb.numpy(), bg.depth.numpy(), f.rgb, f.depth, f.labels, factor=factor), f


def test_resized_intrinsics_keep_image_edges() -> None:
    robot = load_robot("tiago_dual")
    mount = robot.camera("head")
    native = render_camera("head", mount)
    full = render_camera("head", mount, 1280, 800)
    policy = native.resized(224, 224)
    assert full.K[0, 0] == pytest.approx(2 * native.K[0, 0])
    assert full.K[0, 2] == pytest.approx((1280 - 1) / 2) and full.K[1, 2] == pytest.approx((800 - 1) / 2)
    # a point's position relative to the image edges is the same at every resolution
    p_cam = np.array([[0.3, -0.2, 2.0], [-0.5, 0.1, 1.5]])
    for cam in (full, policy):
        uv, _ = project_points(cam.K, np.eye(4), p_cam)
        uv0, _ = project_points(native.K, np.eye(4), p_cam)
        np.testing.assert_allclose(
            (uv + 0.5) / [cam.width, cam.height], (uv0 + 0.5) / [native.width, native.height]
        )
    assert policy.supersampled(2).width == 448 and policy.supersampled(2).K[0, 0] == pytest.approx(
        2 * policy.K[0, 0]
    )


def test_composite_picks_the_nearer_layer_and_blends_partial_coverage() -> None:
    bg_rgb = np.full((2, 2, 3), 0.5)
    bg_depth = np.array([[1.0, 1.0], [0.0, np.nan]])  # bottom row: background has nothing
    fg_rgb = np.zeros((4, 4, 3), np.uint8)
    fg_rgb[...] = 250
    fg_depth = np.full((4, 4), np.inf, np.float32)
    fg_labels = np.zeros((4, 4), np.uint8)
    fg_depth[0:2, 0:2] = 0.5  # pixel (0, 0): fully in front
    fg_depth[0:2, 2:4] = 2.0  # pixel (0, 1): behind the background
    fg_depth[2, 0:2] = 3.0  # pixel (1, 0): half covered, background empty
    fg_labels[fg_depth < np.inf] = 7
    out = composite(bg_rgb, bg_depth, fg_rgb, fg_depth, fg_labels, factor=2)
    assert (
        out.rgb[0, 0].tolist() == [250, 250, 250]
        and out.depth[0, 0] == pytest.approx(0.5)
        and out.labels[0, 0] == 7
    )
    assert (
        out.rgb[0, 1].tolist() == [128, 128, 128]
        and out.depth[0, 1] == pytest.approx(1.0)
        and out.labels[0, 1] == 0
    )
    assert out.coverage[1, 0] == 0.5 and out.rgb[1, 0].tolist() == [round(0.5 * 250 + 0.5 * 127.5)] * 3
    assert out.depth[1, 0] == pytest.approx(3.0) and out.labels[1, 0] == 7
    assert out.depth[1, 1] == 0.0 and out.coverage[1, 1] == 0.0
    with pytest.raises(ValueError, match="2x"):
        composite(bg_rgb, bg_depth, fg_rgb[:3], fg_depth[:3], fg_labels[:3], factor=2)


def test_object_behind_the_wall_is_hidden_and_in_front_occludes(
    fg: PybulletForegroundRenderer, robot: Robot
) -> None:
    cam = _camera()
    wall_rgb = np.round(np.asarray(WALL_RGB) * 255)
    behind, f_behind = _render(fg, robot, WALL_X + 1.0, cam)
    assert (f_behind.labels == fg.labels["box"]).sum() > 50  # the foreground pass does see it...
    assert (behind.labels == 0).all()  # ...but the wall is in front everywhere
    assert np.abs(behind.rgb.reshape(-1, 3) - wall_rgb).max() <= 3
    front, _ = _render(fg, robot, 1.0, cam)
    box = front.labels == fg.labels["box"]
    # a 0.3 m box at 1 m with f = 83 px: about 25 px wide, projected onto the image centre
    uv, _ = project_points(cam.K, T_WORLD_CAM, np.array([[1.0, 0.0, 1.0]]))
    rows, cols = np.nonzero(box)
    assert abs(cols.mean() - uv[0, 0]) < 1.0 and abs(rows.mean() - uv[0, 1]) < 1.0
    assert 20 <= cols.max() - cols.min() + 1 <= 30
    # the front face (normal towards the camera) is lit red; depth is the face's, 1.0 - 0.15 m
    centre = front.rgb[int(round(uv[0, 1])), int(round(uv[0, 0]))]
    assert centre[0] > 2 * centre[2] and centre[0] > 100
    assert front.depth[int(round(uv[0, 1])), int(round(uv[0, 0]))] == pytest.approx(0.85, abs=0.01)
    assert np.abs(front.rgb[~box].reshape(-1, 3) - wall_rgb).max() <= 3  # the wall elsewhere
    assert np.median(front.depth[~box]) == pytest.approx(WALL_X, abs=0.02)


def test_supersampled_foreground_antialiases_edges(fg: PybulletForegroundRenderer, robot: Robot) -> None:
    cam = _camera()
    hard, _ = _render(fg, robot, 1.0, cam, factor=1)
    soft, _ = _render(fg, robot, 1.0, cam, factor=3)
    assert set(np.unique(hard.coverage)) <= {0.0, 1.0}
    partial = (soft.coverage > 0) & (soft.coverage < 1)
    assert partial.sum() >= 40  # a ring of edge pixels around the ~25 px box
    # same silhouette: the half-covered pixels are where the hard render's edge is
    assert (
        abs(int((soft.coverage >= 0.5).sum()) - int((hard.coverage > 0).sum()))
        <= 0.1 * (hard.coverage > 0).sum()
    )


def test_face_colour_atlas_keeps_vertex_colours() -> None:
    mesh = trimesh.creation.icosphere(1, 0.1)
    colours = np.random.default_rng(0).integers(0, 255, (len(mesh.vertices), 4)).astype(np.uint8)
    mesh.visual.vertex_colors = colours
    textured, atlas = face_colour_atlas(mesh)
    n = len(mesh.faces)
    side = atlas.shape[0]
    assert side * side >= n and (side - 1) ** 2 < n
    expected = np.round(colours[mesh.faces][:, :, :3].astype(float).mean(axis=1))
    k = np.arange(n)
    texel = atlas[k // side, k % side]
    np.testing.assert_array_equal(texel, expected)
    # every corner of face k samples texel k (v up in OBJ)
    uv = textured.uv.reshape(n, 3, 2)
    np.testing.assert_allclose(uv[:, 0, 0], (k % side + 0.5) / side)
    np.testing.assert_allclose(1.0 - uv[:, 0, 1], (k // side + 0.5) / side)
    np.testing.assert_allclose(textured.vertices.reshape(n, 3, 3), mesh.vertices[mesh.faces])
