"""The numba mesh foreground (services/rendering/mesh_raster.py, foreground_numba.py): the kernel on
hand-computed triangles; the robot and an object against pybullet's EGL foreground renderer; depth of
both renderers against ray casting; occlusion between object and robot.

The two renderers draw the same geometry: tiago_dual's mirrored arm and hand meshes (negative URDF
``scale``) are baked into re-wound mesh copies in pybullet's URDF (services/robots/pybullet_urdf.py,
tests/test_pybullet_urdf.py), and the numba renderer applies pinocchio's ``meshScale`` itself.
:func:`test_pybullet_depth_on_the_right_hand_matches_ray_casting` pins down the view pybullet drew wrong
before that fix (the inside of the left, mirrored palm, centimetres behind the right palm's back).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import trimesh

from services.rendering.cameras import RenderCamera, render_camera
from services.rendering.foreground import DEFAULT_LIGHT, ForegroundRender, Light, PybulletForegroundRenderer
from services.rendering.foreground_numba import NumbaForegroundRenderer
from services.rendering.mesh_raster import (
    AMBIENT,
    CLEAR_RGB,
    MeshPart,
    PartSet,
    render_parts,
    shade_pybullet,
    spheres_in_view,
)
from services.robots.kinematics import camera_pose
from services.robots.model import Robot, load_robot

# joints (Robot.joint_names order) from whole-body IK: both hands 0.55 m ahead at 0.8 m, head on them
REACH_BOTH = [0.024, 0.944, -1.086, 1.962, 2.143, 2.094, 1.068, 0.8, 0.812, -0.997, 1.88, 2.125, -1.125]
REACH_BOTH += [-1.038, 0.742, -0.051, -0.631]
BASE = np.array([0.3, -0.2, 0.4])
BOX_RGB = (220, 30, 30)


# ---- the kernel on hand-computed cases ---------------------------------------------------------

# 10x10 image, f = 8 px, principal point (4, 4): camera-frame points at (u - 4) z / 8 are exact in binary
K_SMALL = np.array([[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]])


def _one_triangle(vertices: list[list[float]], faces: list[list[int]], normal=(0.0, 0.0, -1.0), label=5):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.tile(np.asarray(normal, dtype=np.float64), (len(f), 1))
    return PartSet([MeshPart(v, f, n, np.full((len(f), 3), 0.8), label)])


def _draw(parts: PartSet, light_pos=(0.0, 0.0, 5.0), eye=(0.0, 0.0, 5.0), near=0.05, far=10.0):
    return render_parts(
        parts, np.eye(4)[None], K_SMALL, 10, 10, near, far, np.eye(4), np.asarray(light_pos), np.asarray(eye)
    )


def test_single_triangle_pixels_depth_colour_and_label() -> None:
    # projects to pixels a = (1, 1), b = (7, 1), c = (1, 7), at z = 2 (fronto-parallel)
    tri = [[-0.75, -0.75, 2.0], [0.75, -0.75, 2.0], [-0.75, 0.75, 2.0]]
    r = _draw(_one_triangle(tri, [[0, 2, 1]]))  # a, c, b: counter-clockwise seen from the camera
    covered = np.isfinite(r.depth)
    # pixel centres inside, the top and left edges included, the hypotenuse u + v = 8 excluded
    j, i = np.mgrid[0:10, 0:10]
    np.testing.assert_array_equal(covered, (i >= 1) & (j >= 1) & (i + j <= 7))
    assert covered.sum() == 21 and r.triangles_drawn == 1
    np.testing.assert_allclose(r.depth[covered], 2.0)
    assert (r.labels[covered] == 5).all() and (r.labels[~covered] == 0).all()
    assert (r.rgb[~covered] == CLEAR_RGB).all()
    # light straight behind the surface (n.l = -1): intensity 0, colour = albedo x ambient
    assert r.rgb[2, 2].tolist() == [round(0.8 * AMBIENT * 255)] * 3
    # light in the surface's plane (n.l = 0) and the eye at the light (no highlight): albedo x 0.75
    side = _draw(_one_triangle(tri, [[0, 2, 1]]), light_pos=(1.0, 0.0, 0.0), eye=(1.0, 0.0, 0.0))
    assert side.rgb[2, 2].tolist() == [round(0.8 * 0.75 * 255)] * 3
    # the same triangle wound the other way is a back face: nothing drawn
    back = _draw(_one_triangle(tri, [[0, 1, 2]]))
    assert np.isinf(back.depth).all() and back.triangles_drawn == 0
    # beyond the far plane: nothing
    assert np.isinf(_draw(_one_triangle(tri, [[0, 2, 1]]), far=1.9).depth).all()


def test_depth_is_perspective_correct() -> None:
    # a = (1, 1) at z = 1, b = (7, 1) at z = 2, c = (1, 7) at z = 3; 1/z is affine in the image
    tri = [[-0.375, -0.375, 1.0], [0.75, -0.75, 2.0], [-1.125, 1.125, 3.0]]
    r = _draw(_one_triangle(tri, [[0, 2, 1]]))
    assert r.depth[1, 1] == pytest.approx(1.0, rel=1e-6)
    assert r.depth[1, 4] == pytest.approx(1.0 / (0.5 / 1 + 0.5 / 2), rel=1e-6)  # halfway a-b: 4/3
    assert r.depth[4, 1] == pytest.approx(1.0 / (0.5 / 1 + 0.5 / 3), rel=1e-6)  # halfway a-c: 1.5
    assert r.depth[3, 3] == pytest.approx(1.0 / ((1 / 1 + 1 / 2 + 1 / 3) / 3), rel=1e-6)  # centroid: 18/11


def test_triangle_through_the_near_plane_is_clipped_not_dropped() -> None:
    # a floor 0.1 m below the optical centre (camera y down) from 0.5 m behind the camera to 3 m ahead
    floor = [[-1.0, 0.1, -0.5], [1.0, 0.1, -0.5], [0.0, 0.1, 3.0]]
    r = _draw(_one_triangle(floor, [[0, 1, 2]], normal=(0.0, -1.0, 0.0)))
    for row in range(5, 10):  # rays below the horizon meet the floor at z = 0.1 f / (v - cy)
        assert r.depth[row, 4] == pytest.approx(0.1 * 8.0 / (row - 4.0), rel=1e-6)
    assert np.isinf(r.depth[:5]).all()  # at and above the horizon: nothing
    # with the near plane at 0.3 m the rows nearer than that are cut away
    cut = _draw(_one_triangle(floor, [[0, 1, 2]], normal=(0.0, -1.0, 0.0)), near=0.3)
    assert np.isfinite(cut.depth[5:7, 4]).all() and np.isinf(cut.depth[7:, 4]).all()


def test_two_triangles_sharing_an_edge_cover_each_pixel_once() -> None:
    # a square from (1, 1) to (7, 7) split along its diagonal: the shared edge's pixels belong to one
    # triangle only, so every pixel of [1, 7) x [1, 7) is covered and the labels tell whose it is
    sq = [[-0.75, -0.75, 2.0], [0.75, -0.75, 2.0], [0.75, 0.75, 2.0], [-0.75, 0.75, 2.0]]
    v = np.asarray(sq)
    n = np.array([[0.0, 0.0, -1.0]])
    upper = MeshPart(v, np.array([[0, 2, 1]]), n, np.full((1, 3), 0.5), 1)
    lower = MeshPart(v, np.array([[0, 3, 2]]), n, np.full((1, 3), 0.5), 2)
    for order in ([upper, lower], [lower, upper]):
        r = render_parts(
            PartSet(order),
            np.tile(np.eye(4), (2, 1, 1)),
            K_SMALL,
            10,
            10,
            0.05,
            10.0,
            np.eye(4),
            np.array([0.0, 0.0, -5.0]),
        )
        j, i = np.mgrid[0:10, 0:10]
        inside = (i >= 1) & (i < 7) & (j >= 1) & (j < 7)
        np.testing.assert_array_equal(np.isfinite(r.depth), inside)
        diag = inside & (i == j)  # on the shared edge (1,1)-(7,7): the upper triangle's left edge
        assert (r.labels[diag] == 1).all()
        assert (r.labels[inside & (i > j)] == 1).all() and (r.labels[inside & (i < j)] == 2).all()


def test_shading_twin_matches_the_kernel() -> None:
    rng = np.random.default_rng(0)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    tri = [[-0.75, -0.75, 2.0], [0.75, -0.75, 2.0], [-0.75, 0.75, 2.0]]
    light, eye = np.array([0.7, -0.4, 0.3]), np.array([-1.0, 0.2, 0.5])
    r = _draw(_one_triangle(tri, [[0, 2, 1]], normal=n), light_pos=light, eye=eye)
    centroid = np.mean(tri, axis=0)[None]
    expected = shade_pybullet(np.full((1, 3), 0.8), n[None], centroid, light, eye)
    assert r.rgb[2, 2].tolist() == np.rint(expected[0] * 255).astype(int).tolist()


def test_sphere_culling_keeps_what_can_touch_the_image() -> None:
    K = np.array([[100.0, 0.0, 49.5], [0.0, 100.0, 49.5], [0.0, 0.0, 1.0]])
    centres = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 2.0], [1.05, 0.0, 2.0], [0.0, 0.0, -1.0], [0, 0, 20.0]])
    radii = np.array([0.1, 0.1, 0.1, 0.5, 1.0])
    # the image spans |x| <= 1 m at z = 2: the third sphere pokes into it, the others are out
    np.testing.assert_array_equal(
        spheres_in_view(centres, radii, K, 100, 100, 0.05, 8.0), [True, False, True, False, False]
    )


# ---- the robot and an object against pybullet ------------------------------------------------


def _box(size: float = 0.1) -> trimesh.Trimesh:
    box = trimesh.creation.box((size, size, size))
    box.visual.vertex_colors = np.tile([*BOX_RGB, 255], (len(box.vertices), 1)).astype(np.uint8)
    return box


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("tiago_dual")


@pytest.fixture(scope="module")
def numba_fg(robot: Robot) -> NumbaForegroundRenderer:
    return NumbaForegroundRenderer(robot, {"box": _box()})


@pytest.fixture
def pybullet_fg(robot: Robot) -> Iterator[PybulletForegroundRenderer]:
    """The pybullet foreground renderer as shipped; one per test, because while a second pybullet EGL
    client is alive in the process the first one's renders come back empty."""
    with PybulletForegroundRenderer(robot, {"box": _box()}) as r:
        yield r


def _joints(robot: Robot, posture: str) -> np.ndarray:
    return np.asarray(REACH_BOTH) if posture == "reach_both" else robot.carried_joints()


def _pose_both(
    renderers: list[NumbaForegroundRenderer | PybulletForegroundRenderer],
    robot: Robot,
    posture: str,
    camera: str,
    box_ahead_m: float | None,
    grippers: dict[str, float],
) -> np.ndarray:
    """Pose every renderer; the box ``box_ahead_m`` along the camera's optical axis, its faces aligned
    with the image (or parked out of sight). Returns ``T_world_cam``."""
    joints = _joints(robot, posture)
    T_world_cam = camera_pose(robot, robot.new_data(), robot.q(BASE, joints), camera)
    T_box = T_world_cam.copy()
    T_box[:3, 3] = T_world_cam[:3, 3] + T_world_cam[:3, 2] * (box_ahead_m if box_ahead_m else -50.0)
    for r in renderers:
        r.set_state(BASE, dict(zip(robot.joint_names, joints, strict=True)), grippers, {"box": T_box})
    return T_world_cam


def _agreement(a: ForegroundRender, b: ForegroundRender) -> dict[str, float]:
    ha, hb = np.isfinite(a.depth), np.isfinite(b.depth)
    both = ha & hb
    dz = np.abs(a.depth[both] - b.depth[both])
    drgb = np.abs(a.rgb[both].astype(np.int64) - b.rgb[both].astype(np.int64))
    return {
        "iou": float(both.sum() / max(1, (ha | hb).sum())),
        "n": float(both.sum()),
        "median_dz": float(np.median(dz)),
        "p99_dz": float(np.percentile(dz, 99)),
        "mean_rgb": float(drgb.mean()),
        "labels": float((a.labels[both] == b.labels[both]).mean()),
    }


@pytest.mark.parametrize("size", [224, 448])
@pytest.mark.parametrize(
    ("posture", "camera", "grippers"),
    [
        ("reach_both", "head", {"right": 0.0, "left": 0.5}),
        ("reach_both", "right_wrist", {"right": 1.0, "left": 0.0}),
        ("carried", "right_wrist", {"right": 0.3, "left": 0.0}),
        ("carried", "head", {}),
        ("carried", "left_wrist", {"left": 0.6, "right": 0.0}),  # the mirrored meshes are the left side's
    ],
)
def test_matches_pybullet(
    numba_fg: NumbaForegroundRenderer,
    pybullet_fg: PybulletForegroundRenderer,
    robot: Robot,
    posture: str,
    camera: str,
    grippers: dict[str, float],
    size: int,
) -> None:
    cam = render_camera(camera, robot.camera(camera), size, size)
    T_world_cam = _pose_both([numba_fg, pybullet_fg], robot, posture, camera, 0.6, grippers)
    light = Light(direction=(-0.4, 0.6, 1.2))
    ours = numba_fg.render(cam, T_world_cam, light)
    ref = pybullet_fg.render(cam, T_world_cam, light)
    m = _agreement(ref, ours)
    # observed (CPU, Mesa llvmpipe): IoU >= 0.998 (head, reaching; >= 0.9999 elsewhere), median |dz|
    # <= 6 um, p99 |dz| <= 1.2 mm, mean |rgb| <= 0.8
    assert m["n"] > 0.02 * size * size
    assert m["iou"] >= 0.995
    assert m["median_dz"] <= 1e-4 and m["p99_dz"] <= 5e-3
    assert m["mean_rgb"] <= 2.0
    assert m["labels"] >= 0.999
    box = ours.labels == numba_fg.labels["box"]
    assert box.sum() > 20 and (ref.labels[box] == pybullet_fg.labels["box"]).mean() >= 0.99
    if posture == "reach_both":  # the robot is in view
        assert (ours.labels == 1).sum() > 0.05 * size * size


def test_gripper_closure_moves_the_fingers(
    numba_fg: NumbaForegroundRenderer, pybullet_fg: PybulletForegroundRenderer, robot: Robot
) -> None:
    cam = render_camera("right_wrist", robot.camera("right_wrist"), 224, 224)
    T = _pose_both([numba_fg, pybullet_fg], robot, "carried", "right_wrist", None, {"right": 0.0})
    open_ = numba_fg.render(cam, T)
    T = _pose_both([numba_fg, pybullet_fg], robot, "carried", "right_wrist", None, {"right": 1.0})
    closed, ref = numba_fg.render(cam, T), pybullet_fg.render(cam, T)
    changed = np.isfinite(open_.depth) != np.isfinite(closed.depth)
    assert changed.sum() > 0.01 * 224 * 224
    assert _agreement(ref, closed)["iou"] >= 0.995


def test_labels_false_marks_every_hit_as_robot(numba_fg: NumbaForegroundRenderer, robot: Robot) -> None:
    cam = render_camera("right_wrist", robot.camera("right_wrist"), 224, 224)
    T = _pose_both([numba_fg], robot, "carried", "right_wrist", 0.3, {})
    with_labels, without = numba_fg.render(cam, T), numba_fg.render(cam, T, DEFAULT_LIGHT, labels=False)
    assert (with_labels.labels == numba_fg.labels["box"]).sum() > 50
    np.testing.assert_array_equal(without.labels, np.where(np.isfinite(with_labels.depth), 1, 0))
    np.testing.assert_array_equal(without.rgb, with_labels.rgb)


def test_object_in_front_is_seen_at_its_depth_and_hidden_behind_the_hand(
    numba_fg: NumbaForegroundRenderer, robot: Robot
) -> None:
    cam = render_camera("right_wrist", robot.camera("right_wrist"), 224, 224)
    box_id = numba_fg.labels["box"]
    # 0.6 m ahead, faces aligned with the image: its front face is at 0.55 m around the optical axis,
    # partly behind the fingers (the wrist camera looks along them)
    T = _pose_both([numba_fg], robot, "carried", "right_wrist", 0.6, {})
    seen = numba_fg.render(cam, T)
    # the same view with the robot driven 30 m away: the whole box
    numba_fg.set_state(BASE + [30.0, 0.0, 0.0], {}, {}, {})
    alone = numba_fg.render(cam, T)
    box_alone = alone.labels == box_id
    box_seen = seen.labels == box_id
    rows, cols = np.nonzero(box_alone)
    # a 0.1 m face at 0.55 m with f = 133 px: ~24 px square, centred on the principal point
    assert abs(cols.mean() - cam.K[0, 2]) < 1.0 and abs(rows.mean() - cam.K[1, 2]) < 1.0
    assert 22 <= cols.max() - cols.min() + 1 <= 26
    np.testing.assert_allclose(alone.depth[box_alone], 0.55, atol=1e-4)
    assert (alone.rgb[box_alone][:, 0] > 2 * alone.rgb[box_alone][:, 2]).all()
    # with the robot back: a subset of it is seen, the rest is hidden behind nearer robot pixels
    assert not (box_seen & ~box_alone).any()
    hidden = box_alone & ~box_seen
    assert hidden.sum() > 0.1 * box_alone.sum() and box_seen.sum() > 0.1 * box_alone.sum()
    assert (seen.labels[hidden] == 1).all() and (seen.depth[hidden] < 0.55).all()
    # and the box moved between the camera and the hand (front face at 7 cm) hides the hand
    T = _pose_both([numba_fg], robot, "carried", "right_wrist", 0.12, {})
    near = numba_fg.render(cam, T)
    numba_fg.set_state(BASE + [30.0, 0.0, 0.0], {}, {}, {})
    footprint = numba_fg.render(cam, T).labels == box_id
    behind = footprint & (seen.labels == 1) & (seen.depth > 0.0705)
    assert behind.sum() > 0.05 * 224 * 224
    assert (near.labels[behind] == box_id).all()
    np.testing.assert_allclose(near.depth[behind], 0.07, atol=1e-4)


def _posed_scene(numba_fg: NumbaForegroundRenderer) -> trimesh.Trimesh:
    """Every posed part (the URDF's visual geometry, meshScale applied, and the objects) in the world
    frame as one mesh."""
    parts = numba_fg.parts
    meshes = []
    for p in range(parts.n_parts):
        v = parts.vertices[parts.vert_start[p] : parts.vert_start[p + 1]]
        f = parts.faces[parts.face_start[p] : parts.face_start[p + 1]] - parts.vert_start[p]
        T = numba_fg.T_world_part[p]
        meshes.append(trimesh.Trimesh(v @ T[:3, :3].T + T[:3, 3], f, process=False))
    scene = trimesh.util.concatenate(meshes)
    assert isinstance(scene, trimesh.Trimesh)
    return scene


def _ray_cast(
    scene: trimesh.Trimesh, cam: RenderCamera, T_world_cam: np.ndarray, j: np.ndarray, i: np.ndarray
) -> np.ndarray:
    """Depth (along the optical axis, ``inf`` for a miss) of the nearest hit of the rays through pixel
    centres ``(i, j)`` on a face turned towards the ray (the head camera sits inside the head's shell,
    whose inner side both renderers cull)."""
    d_cam = np.stack([(i - cam.K[0, 2]) / cam.K[0, 0], (j - cam.K[1, 2]) / cam.K[1, 1], np.ones(len(i))], 1)
    d_world = d_cam @ T_world_cam[:3, :3].T
    origins = np.tile(T_world_cam[:3, 3], (len(i), 1))
    dirs = d_world / np.linalg.norm(d_world, axis=1)[:, None]
    tri, ray, hits = scene.ray.intersects_id(origins, dirs, multiple_hits=True, return_locations=True)
    front = (scene.face_normals[tri] * dirs[ray]).sum(axis=1) < 0
    z_hit = ((hits - origins[ray]) @ T_world_cam[:3, :3])[:, 2]
    z_ray = np.full(len(i), np.inf)
    np.minimum.at(z_ray, ray[front], z_hit[front])
    return z_ray


def test_depth_matches_ray_casting(numba_fg: NumbaForegroundRenderer, robot: Robot) -> None:
    """Depth of the posed parts against embree ray casts through the pixel centres (mirrored links
    included)."""
    cam = render_camera("head", robot.camera("head"), 224, 224)
    T_world_cam = _pose_both([numba_fg], robot, "reach_both", "head", None, {"right": 0.5})
    ours = numba_fg.render(cam, T_world_cam)
    scene = _posed_scene(numba_fg)
    rng = np.random.default_rng(0)
    j, i = np.nonzero(np.isfinite(ours.depth))
    pick = rng.choice(len(j), size=min(600, len(j)), replace=False)
    j, i = j[pick], i[pick]
    z_ray = _ray_cast(scene, cam, T_world_cam, j, i)
    err = np.abs(z_ray - ours.depth[j, i])
    assert np.isfinite(z_ray).mean() >= 0.98
    assert np.median(err) < 1e-4 and (err < 1e-3).mean() >= 0.97


def test_pybullet_depth_on_the_right_hand_matches_ray_casting(
    numba_fg: NumbaForegroundRenderer, pybullet_fg: PybulletForegroundRenderer, robot: Robot
) -> None:
    """The right wrist camera looks at the back of the right palm, 10 cm away. pybullet once drew there
    the inside of the left palm's mirrored mesh (it cached one shape per mesh file and frame whatever the
    scale, and did not re-wind mirrored meshes), several centimetres behind; with the scales baked into
    the URDF's meshes it draws the palm where ray casting the URDF's geometry finds it."""
    cam = render_camera("right_wrist", robot.camera("right_wrist"), 224, 224)
    grippers = {"right": 0.0, "left": 0.0}  # numba_fg keeps the closures of earlier tests otherwise
    T_world_cam = _pose_both([numba_fg, pybullet_fg], robot, "carried", "right_wrist", None, grippers)
    ref = pybullet_fg.render(cam, T_world_cam)
    scene = _posed_scene(numba_fg)
    j, i = (a.ravel() for a in np.mgrid[200:224, 100:124])  # the palm's back, closest to the camera
    z_ray = _ray_cast(scene, cam, T_world_cam, j, i)
    assert np.isfinite(z_ray).all() and np.median(z_ray) < 0.13
    np.testing.assert_allclose(ref.depth[j, i], z_ray, atol=1e-4)
    # and over the whole view: every pixel pybullet draws is at the ray cast's depth
    rng = np.random.default_rng(1)
    j, i = np.nonzero(np.isfinite(ref.depth))
    pick = rng.choice(len(j), size=min(600, len(j)), replace=False)
    z_ray = _ray_cast(scene, cam, T_world_cam, j[pick], i[pick])
    err = np.abs(z_ray - ref.depth[j[pick], i[pick]])
    assert np.median(err) < 1e-4 and (err < 1e-3).mean() >= 0.97


def test_renderer_interface(robot: Robot) -> None:
    with NumbaForegroundRenderer(robot, {"b": _box(), "a": _box(0.05)}) as r:
        assert r.labels == {"robot": 1, "a": 2, "b": 3}
        cam = RenderCamera("t", K_SMALL * [[2], [2], [1]], 20, 20, 0.05, 8.0)
        out = r.render(cam, np.eye(4))
        assert out.rgb.shape == (20, 20, 3) and out.rgb.dtype == np.uint8
        assert out.depth.dtype == np.float32 and out.labels.dtype == np.uint8


def _wall_facing(T_world_cam: np.ndarray, depth_m: float = 1.5, half: float = 1.5, step: float = 0.05):
    """Opaque grey Gaussians tiling the plane ``z = depth_m`` of the camera frame."""
    import torch

    from services.rendering.splats import GaussianScene

    g = np.arange(-half, half + 1e-9, step)
    xx, yy = np.meshgrid(g, g)
    p_cam = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, depth_m)], axis=1)
    means = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    n = len(means)
    log_scales = np.full((n, 3), np.log(step))
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    sh = np.zeros((n, 1, 3))
    return GaussianScene(
        *(torch.as_tensor(a, dtype=torch.float32) for a in (means, log_scales, quats, np.full(n, 6.0), sh))
    )


def test_trajectory_renderer_backends_agree(robot: Robot) -> None:
    """RenderConfig.fg_backend picks the foreground renderer; both give the same composite."""
    from services.rendering.trajectory_render import RenderConfig, TrajectoryRenderer

    T_world_cam = camera_pose(robot, robot.new_data(), robot.q(BASE, robot.carried_joints()), "right_wrist")
    wall = _wall_facing(T_world_cam)
    frames = {}
    for backend in ("pybullet", "numba"):
        cfg = RenderConfig({"right_wrist": (96, 64)}, fg_backend=backend, backend="torch")
        with TrajectoryRenderer(robot, wall, {"box": _box()}, cfg) as r:
            assert isinstance(r.foreground, NumbaForegroundRenderer) == (backend == "numba")
            assert r.labels == {"robot": 1, "box": 2}
            T = _pose_both([r.foreground], robot, "carried", "right_wrist", 0.6, {"right": 0.5})
            frames[backend] = r.render_view("right_wrist", T, DEFAULT_LIGHT)
    a, b = frames["pybullet"], frames["numba"]
    assert (b.labels == 1).mean() > 0.1 and (b.labels == 2).sum() > 20 and (b.labels == 0).mean() > 0.2
    assert (a.labels == b.labels).mean() >= 0.995
    assert (np.abs(a.depth_mm.astype(int) - b.depth_mm.astype(int)) <= 1).mean() >= 0.995
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() <= 1.0
