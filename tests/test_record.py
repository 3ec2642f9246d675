"""Simulated demo recording: a valid bundle whose ground truth matches its annotations and images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.demo.reader import open_bundle
from services.demo.sim.kinematic_check import scene_collisions
from services.demo.sim.layout import BIN, BOX, CAN, house_layout
from services.demo.sim.record import RecordConfig, load_ground_truth, record_demo, simulate_releases
from services.demo.sim.sensors import simulate_depth, simulate_odometry, world_to_odom
from services.demo.sim.tasks import bimanual_box, drop_trash
from services.demo.validate import validate_bundle
from services.rendering.gl import project_points
from services.robots.kinematics import camera_pose, ee_pose
from services.robots.model import camera_intrinsics, load_robot

FPS = 10.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("rec")
    cfg = RecordConfig(
        task="drop_trash", fps=FPS, head_resolution=(160, 100), wrist_resolution=(96, 64), workers=2
    )
    summary = record_demo(cfg, root / "bundle")
    return root / "bundle", Path(summary["ground_truth"]), summary


def test_recording_is_a_valid_bundle(recorded) -> None:
    bundle, gt, summary = recorded
    assert validate_bundle(bundle, full=True) == []
    b = open_bundle(bundle)
    m = b.manifest
    assert m.robot_id == "tiago_dual" and m.fps == FPS and m.n_frames == summary["frames"]
    assert [s.kind for s in m.segments] == ["navigation", "contact", "navigation", "contact"]
    assert [s.object for s in m.segments if s.kind == "contact"] == [CAN, BIN]
    assert {o.name: o.symmetric for o in m.objects} == {CAN: True, BIN: False}
    assert m.segments[0].start == 0 and m.segments[-1].end == m.n_frames
    assert all(a.end == b_.start for a, b_ in zip(m.segments, m.segments[1:], strict=False))
    assert set(m.cameras) == {"head", "left_wrist", "right_wrist"}
    assert summary["robot_scene_collision_frames"] == []
    assert 25.0 <= summary["duration_s"] <= 90.0
    assert not (bundle.parent / "bundle").with_name("bundle.partial").exists()
    assert gt.is_dir() and not (bundle / "ground_truth.npz").exists()  # ground truth stays out of the bundle


def test_ground_truth_matches_annotations(recorded) -> None:
    bundle, gt, _ = recorded
    meta, arrays = load_ground_truth(gt)
    b = open_bundle(bundle)
    segs = b.manifest.segments
    layout = house_layout(0)
    robot = load_robot("tiago_dual")
    data = robot.new_data()
    T_can = arrays[f"T_world_obj/{CAN}"]
    table = layout.tables[layout.objects[CAN].support]
    # the can rests on its table until the grasp, then ends up inside the bin
    assert np.allclose(T_can[: segs[1].start], T_can[0], atol=1e-9)
    assert T_can[0, 2, 3] == pytest.approx(table.z + 0.061, abs=1e-3)
    final = T_can[-1, :3, 3]
    assert layout.bin.opening().contains(final[:2])
    assert final[2] < layout.bin.rim_z
    # while carried (navigation 2) the can is rigidly held by the right hand
    rel = []
    for k in range(segs[2].start, segs[2].end, 5):
        q = robot.q(arrays["base_world"][k], arrays["joints_true"][k])
        rel.append(np.linalg.inv(ee_pose(robot, data, q, "right")) @ T_can[k])
    assert np.abs(np.asarray(rel) - rel[0]).max() < 1e-9
    # the base moves only in navigation segments
    base = arrays["base_world"]
    for s in segs:
        moved = np.abs(np.diff(base[s.start : s.end], axis=0)).max() if s.end - s.start > 1 else 0.0
        assert (moved > 1e-3) == (s.kind == "navigation"), s
    assert meta["segments"] == [s.model_dump() for s in segs]


def test_measured_signals_are_noisy_but_close(recorded) -> None:
    bundle, gt, _ = recorded
    _, arrays = load_ground_truth(gt)
    st = open_bundle(bundle).states
    true_odom = world_to_odom(arrays["base_world"], arrays["base_world"][0])
    err = np.hypot(*(st.base[:, :2] - true_odom[:, :2]).T)
    assert st.base[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert 1e-3 < err[-1] < 0.25  # drifts, like wheel odometry, but stays usable
    joint_err = np.abs(st.joints - arrays["joints_true"])
    assert 0 < joint_err.mean() < 1e-3
    assert np.all(np.diff(st.timestamps) > 0)


def test_images_agree_with_ground_truth_camera_poses(recorded) -> None:
    """The can's mask centroid and depth in the head camera match its GT pose projected with GT camera poses.

    This checks the whole chain of frame conventions: FK camera pose (OpenCV), GL view/projection
    used to render, intrinsics written to the manifest, depth linearisation and units."""
    bundle, gt, _ = recorded
    _, arrays = load_ground_truth(gt)
    b = open_bundle(bundle)
    cam = b.manifest.cameras["head"]
    K = np.array(
        [[cam.intrinsics.fx, 0, cam.intrinsics.cx], [0, cam.intrinsics.fy, cam.intrinsics.cy], [0, 0, 1]]
    )
    nav, grasp = b.manifest.segments[0], b.manifest.segments[1]
    checked = 0
    for k in range(nav.start, nav.end, 6):  # before the hand reaches in and occludes part of the can
        mask = b.mask("head", CAN, k)
        assert mask is not None
        if mask.sum() < 12:
            continue
        p_can = arrays[f"T_world_obj/{CAN}"][k][None, :3, 3]
        uv, z = project_points(K, arrays["T_world_cam/head"][k], p_can)
        vs, us = np.nonzero(mask)
        centroid = np.array([us.mean(), vs.mean()])  # OpenCV pixel coordinates
        assert np.linalg.norm(centroid - uv[0]) < 2.5, k
        depth = b.depth_m("head", k)[vs, us]
        depth = depth[np.isfinite(depth)]
        # the visible surface is up to one can radius in front of the axis
        assert z[0] - 0.06 < np.median(depth) < z[0] + 0.01, k
        checked += 1
    assert checked >= 3
    # FK on recorded joints + true base reproduces the GT head camera pose (encoder noise only)
    robot = load_robot("tiago_dual")
    q = robot.q(arrays["base_world"][grasp.start], b.states.joints[grasp.start])
    T = camera_pose(robot, robot.new_data(), q, "head")
    assert np.abs(T[:3, 3] - arrays["T_world_cam/head"][grasp.start][:3, 3]).max() < 2e-3


def test_head_camera_sees_the_target_while_approaching(recorded) -> None:
    bundle, _, _ = recorded
    b = open_bundle(bundle)
    nav = b.manifest.segments[0]
    visible = [b.mask("head", CAN, k).any() for k in range(nav.start, nav.end)]  # type: ignore[union-attr]
    assert np.mean(visible) > 0.8


def test_bimanual_script_is_collision_free_and_places_the_box(tmp_path: Path) -> None:
    robot = load_robot("tiago_dual")
    layout = house_layout(0)
    script = bimanual_box(layout, robot, FPS, np.random.default_rng(0))
    assert [s.kind for s in script.segments] == ["navigation", "contact", "navigation", "contact"]
    assert all(s.arms == ["left", "right"] for s in script.segments if s.kind == "contact")
    simulate_releases(script, 0, 0, tmp_path / "assets")
    final = script.object_poses[BOX][-1]
    dining = layout.tables["dining_table"]
    assert dining.contains(final[:2, 3])
    assert final[2, 3] == pytest.approx(dining.z + layout.objects[BOX].extents[2] / 2, abs=5e-3)
    assert abs(final[2, 2]) > 0.999  # upright
    assert scene_collisions(robot, layout, script, tmp_path / "check", stride=2)["colliding_frames"] == []


def test_drop_trash_script_is_collision_free_at_30fps(tmp_path: Path) -> None:
    robot = load_robot("tiago_dual")
    layout = house_layout(0)
    script = drop_trash(layout, robot, 30.0, np.random.default_rng(1))
    assert 25.0 <= script.n_frames / 30.0 <= 90.0
    assert scene_collisions(robot, layout, script, tmp_path, stride=5)["colliding_frames"] == []
    # teleop-like: joint velocities within limits, smooth (bounded acceleration)
    vel = np.diff(script.joints, axis=0) * 30.0
    assert np.all(np.abs(vel) <= robot.velocity_limits * 1.05)
    base_v = np.hypot(*np.diff(script.base[:, :2], axis=0).T) * 30.0
    assert base_v.max() <= robot.spec.base.max_linear_velocity + 1e-6


def test_depth_model_statistics() -> None:
    rng = np.random.default_rng(0)
    z = np.full((120, 160), 2.0)
    z[:, 80:] = 3.0
    out = simulate_depth(z, 570.0, 0.15, 6.0, rng).astype(float) / 1000.0
    left, right = out[:, 5:70], out[:, 90:155]
    assert abs(np.median(left[left > 0]) - 2.0) < 0.01 and abs(np.median(right[right > 0]) - 3.0) < 0.02
    assert np.std(right[right > 0]) > np.std(left[left > 0]) > 0.0  # noise grows with distance
    assert (out[:, 78:82] == 0).mean() > 0.2  # dropouts at the depth edge
    assert np.all(out[:, :] < 6.0)


def test_odometry_drift_grows_with_distance() -> None:
    t = np.linspace(0, 1, 600)
    base = np.column_stack([4 * t, np.zeros_like(t), np.zeros_like(t)])
    odom = simulate_odometry(base, np.random.default_rng(3))
    err = np.hypot(odom[:, 0] - base[:, 0], odom[:, 1] - base[:, 1])
    assert err[-1] > err[60] and err[-1] < 0.3


@pytest.mark.parametrize("camera_point", [(0.0, 0.0, 2.0), (0.3, -0.2, 2.0), (-0.4, 0.25, 2.5)])
def test_gl_projection_matches_opencv_projection(camera_point: tuple[float, float, float]) -> None:
    """A marker rendered through the GL matrices (with the recorder's renderer) lands on the OpenCV
    pixel of its projection, and its depth buffer linearises to metres."""
    import pybullet as pb

    from services.rendering.egl import disable_egl, enable_egl, renderer
    from services.rendering.gl import linearize_depth, projection_matrix_gl, to_pybullet, view_matrix_gl

    robot = load_robot("tiago_dual")
    mount = robot.camera("head").model_copy(update={"width": 120, "height": 80})
    K = camera_intrinsics(mount)
    T_world_cam = camera_pose(robot, robot.new_data(), robot.q((0, 0, 0.3), robot.neutral_joints()), "head")
    p_world = T_world_cam[:3, :3] @ np.asarray(camera_point) + T_world_cam[:3, 3]
    c = pb.connect(pb.DIRECT)
    try:
        egl = enable_egl(c)
        shape = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.05, physicsClientId=c)
        body = pb.createMultiBody(0, -1, shape, basePosition=p_world.tolist(), physicsClientId=c)
        _, _, _, zbuf, seg = pb.getCameraImage(
            120,
            80,
            to_pybullet(view_matrix_gl(T_world_cam)),
            to_pybullet(projection_matrix_gl(K, 120, 80, 0.05, 8.0)),
            renderer=renderer(c),
            physicsClientId=c,
        )
    finally:
        disable_egl(c)
        pb.disconnect(c)
    seg = np.asarray(seg).reshape(80, 120)
    vs, us = np.nonzero(seg == body)
    uv, z = project_points(K, T_world_cam, p_world[None])
    # EGL follows GL's pixel-centre rule exactly; TinyRenderer (the fallback) is half a pixel off
    tolerance = 0.3 if egl else 0.8
    assert np.linalg.norm([us.mean() - uv[0, 0], vs.mean() - uv[0, 1]]) < tolerance
    depth = linearize_depth(np.asarray(zbuf).reshape(80, 120), 0.05, 8.0)
    assert depth[vs, us].min() == pytest.approx(z[0] - 0.05, abs=0.01)


def test_single_arm_robot_performs_drop_trash(tmp_path: Path) -> None:
    """Another registry entry runs the same scripted task with no code change."""
    robot = load_robot("tiago")
    layout = house_layout(0)
    script = drop_trash(layout, robot, FPS, np.random.default_rng(0))
    assert set(script.grippers) == {"right"}
    assert [s.object for s in script.segments if s.kind == "contact"] == [CAN, BIN]
    assert scene_collisions(robot, layout, script, tmp_path, stride=2)["colliding_frames"] == []
    simulate_releases(script, 0, 0, tmp_path / "assets")
    final = script.object_poses[CAN][-1, :3, 3]
    assert layout.bin.opening().contains(final[:2]) and final[2] < layout.bin.rim_z


@pytest.mark.parametrize(("task", "layout_id"), [("drop_trash", 4), ("bimanual_box", 2)])
def test_scripted_tasks_in_generated_rooms(task: str, layout_id: int, tmp_path: Path) -> None:
    """The scripted operator is not tuned to the demo house: other rooms work collision-free too."""
    robot = load_robot("tiago_dual")
    layout = house_layout(layout_id)
    script = (drop_trash if task == "drop_trash" else bimanual_box)(
        layout, robot, FPS, np.random.default_rng(0)
    )
    assert [s.kind for s in script.segments] == ["navigation", "contact", "navigation", "contact"]
    assert scene_collisions(robot, layout, script, tmp_path, stride=2)["colliding_frames"] == []
