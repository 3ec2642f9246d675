"""Object reconstruction (services/reconstruction/objects.py, icp.py) against ground truth.

Synthetic ICP tests check the pure math on clouds with a known transform. The recorded ``drop_trash``
demo (session fixture ``recorded_demo``) is reconstructed and compared with the simulator's object
poses and meshes:

* Odometry has drifted by the contact segment (2-3 cm there), so the estimate is placed in the world
  with the odom-to-world transform *at the segment's first frame* taken from the head camera's true pose
  (``T_world_odom_seg = T_world_cam_gt(t0) inv(T_odom_cam(t0))``; the base does not move during a
  contact segment, so it holds for the whole segment). That isolates the object tracker from the
  odometry drift, which pose refinement corrects elsewhere.
* Tracking: :func:`object_pose_errors` (motion relative to the first frame; the can is symmetric, so only
  its axis direction is compared). Mesh: est->gt accuracy (the estimate only covers what the cameras
  saw), the symmetric Chamfer against the complete GT mesh, and the Chamfer against the part of the GT
  surface the cameras observed (:func:`observed_points`).

Measured on the drop_trash demo (10 fps, 320x200 head, 160x96 wrists): can translation median 0.3 mm
(max 0.8), rotation (axis) median 0.4 deg (max 1.2); mesh accuracy 0.5 mm, Chamfer 7.3 mm against the
complete mesh (its bottom and far side are never seen), 2.5 mm against the observed surface.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from services.demo.reader import open_bundle
from services.demo.sim.record import load_ground_truth
from services.geometry.transforms import invert
from services.reconstruction.camera_poses import camera_trajectories
from services.reconstruction.icp import (
    estimate_normals,
    point_to_plane_icp,
    rotation_angle_deg,
    rotation_from_rotvec,
    transform_points,
)
from services.reconstruction.object_config import ObjectReconstructionConfig, ObjectReconstructionError
from services.reconstruction.object_metrics import (
    chamfer_distance,
    nearest_distances,
    object_pose_errors,
    observed_points,
)
from services.reconstruction.objects import ObjectTrack, reconstruct_objects
from services.reconstruction.self_mask import intrinsics_matrix
from services.robots.model import load_robot
from tests.bundle_factory import make_bundle

F = np.ndarray

# bounds on the recorded drop_trash can (measured figures in the module docstring; issue targets:
# tracking median <= 1 cm and <= 5 deg, mesh Chamfer <= 5 mm)
CAN_TRANSLATION_MEDIAN_M = 0.003
CAN_TRANSLATION_MAX_M = 0.01
CAN_ROTATION_MEDIAN_DEG = 1.5
CAN_ROTATION_MAX_DEG = 4.0
CAN_ACCURACY_M = 0.002
CAN_CHAMFER_OBSERVED_M = 0.005
CAN_CHAMFER_COMPLETE_M = 0.010  # the 5 mm target is not met against the complete mesh (unseen surface)


def pose(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> F:
    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec(rotvec)
    T[:3, 3] = t
    return T


# --------------------------------------------------------------------------------------------------------
# synthetic ICP


def box_surface(n: int, rng: np.random.Generator, ext: tuple[float, float, float] = (0.3, 0.22, 0.15)) -> F:
    e = np.array(ext) / 2
    p = rng.uniform(-e, e, (n, 3))
    axis, sign = rng.integers(0, 3, n), rng.choice([-1.0, 1.0], n)
    p[np.arange(n), axis] = sign * e[axis]
    return p


def cylinder_surface(n: int, rng: np.random.Generator, r: float = 0.033, h: float = 0.12) -> tuple[F, F]:
    """Side and top cap of an upright cylinder (a can seen from above), with outward normals."""
    side = rng.random(n) < 0.7
    th = rng.uniform(0, 2 * np.pi, n)
    rr = np.where(side, r, r * np.sqrt(rng.random(n)))
    z = np.where(side, rng.uniform(-h / 2, h / 2, n), h / 2)
    p = np.stack([rr * np.cos(th), rr * np.sin(th), z], axis=1)
    nrm = np.where(side[:, None], np.stack([np.cos(th), np.sin(th), 0 * th], axis=1), [0.0, 0.0, 1.0])
    return p, nrm


def test_icp_recovers_a_known_transform_of_a_box() -> None:
    rng = np.random.default_rng(0)
    target = box_surface(6000, rng)
    normals = estimate_normals(target, viewpoints=target * 3.0)  # viewpoints outside: outward normals
    T_target_source = pose((0.06, -0.09, 0.11), (0.02, -0.015, 0.01))
    source = transform_points(invert(T_target_source), box_surface(2500, rng))
    source += rng.normal(0.0, 0.001, source.shape)
    res = point_to_plane_icp(source, target, normals)
    E = res.T_target_source @ invert(T_target_source)
    assert float(rotation_angle_deg(E[:3, :3])) < 0.1
    assert np.linalg.norm(E[:3, 3]) < 0.001
    assert res.fitness > 0.95 and res.degenerate_directions == 0 and res.converged
    assert res.rms_m < 0.002
    # from a start 25 cm away there is nothing within the gates: poor fitness, which the tracker rejects
    far = point_to_plane_icp(source, target, normals, pose((0, 0, 0), (0.25, 0.0, 0.0)))
    assert far.fitness < 0.2


def test_icp_leaves_unconstrained_directions_of_a_plane_at_the_start() -> None:
    """A plane fixes only its normal offset and the two tilts; slide and spin keep the initial guess."""
    rng = np.random.default_rng(1)
    target = np.c_[rng.uniform(-0.1, 0.1, (4000, 2)), np.zeros(4000)]
    normals = np.tile([0.0, 0.0, 1.0], (4000, 1))
    source = np.c_[rng.uniform(-0.1, 0.1, (1500, 2)), np.full(1500, -0.005)]  # 5 mm below the plane
    source = transform_points(pose((0.02, 0.0, 0.0), (0.0, 0.0, 0.0)), source)  # and tilted 1.1 deg
    T_init = pose((0.0, 0.0, 0.05), (0.01, 0.02, 0.0))
    res = point_to_plane_icp(source, target, normals, T_init)
    p = transform_points(res.T_target_source, source)
    assert np.abs(p[:, 2]).max() < 1e-4  # on the plane: offset and tilt solved
    assert res.degenerate_directions == 3
    assert np.allclose(res.T_target_source[:2, 3], T_init[:2, 3], atol=2e-4)  # slide kept
    spin = np.arctan2(res.T_target_source[1, 0], res.T_target_source[0, 0])
    assert spin == pytest.approx(0.05, abs=2e-3)  # spin kept


def test_icp_locked_axis_keeps_a_cylinders_spin_and_solves_the_rest() -> None:
    rng = np.random.default_rng(2)
    target, normals = cylinder_surface(6000, rng)
    T_target_source = pose((0.04, -0.03, 0.35), (0.006, -0.004, 0.003))  # 20 deg spin, 2.9 deg tilt
    src, _ = cylinder_surface(2000, rng)
    source = transform_points(invert(T_target_source), src) + rng.normal(0.0, 0.0005, src.shape)
    free = point_to_plane_icp(source, target, normals)
    assert free.degenerate_directions >= 1  # the spin is unobservable
    locked = point_to_plane_icp(source, target, normals, locked_rotation_axes=[(0.0, 0.0, 1.0)])
    assert locked.degenerate_directions == 0 and locked.rms_m < 0.001
    R = locked.T_target_source[:3, :3]
    # the axis direction is recovered ...
    axis_true = T_target_source[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the source's axis, source frame
    assert np.degrees(np.arccos(np.clip((R @ axis_true)[2], -1, 1))) < 0.2
    # ... the axis position too (the source axis passes through the target's axis) ...
    c_src = transform_points(invert(T_target_source), [[0.0, 0.0, 0.0]])
    assert np.linalg.norm(transform_points(locked.T_target_source, c_src)[0, :2]) < 0.001
    # ... and there is no spin about the axis
    x = R @ (T_target_source[:3, :3].T @ np.array([1.0, 0.0, 0.0]))
    assert abs(np.degrees(np.arctan2(x[1], x[0]))) > 15.0  # the true 20 deg spin was not estimated
    assert abs(R[1, 0] - R[0, 1]) / 2 < np.sin(np.radians(3.5))  # R is (nearly) a pure tilt


# --------------------------------------------------------------------------------------------------------
# evaluation helpers


def _trajectory(n: int) -> F:
    return np.stack(
        [pose((0.0, 0.3 * k / n, 0.5 * k / n), (0.1 * k / n, 0.0, 0.4 * k / n)) for k in range(n)]
    )


def test_pose_errors_ignore_the_object_frame_offset_and_catch_wrong_motion() -> None:
    T_gt = _trajectory(20)
    points = np.random.default_rng(3).normal(0.0, 0.03, (200, 3))
    C = pose((0.1, -0.2, 0.3), (0.02, 0.01, -0.03))  # another choice of object frame
    e = object_pose_errors(T_gt @ C, T_gt, points)
    assert e.translation_m.max() < 1e-9 and e.rotation_deg.max() < 1e-5
    shifted = T_gt @ C
    shifted[1:, :3, 3] += (0.03, 0.0, 0.0)
    assert np.allclose(object_pose_errors(shifted, T_gt, points).translation_m[1:], 0.03)
    # a spin about the object's own z axis: a full error, none when z is the symmetry axis
    spun = T_gt @ np.stack([pose((0.0, 0.0, np.radians(15.0)), (0, 0, 0))] * 20)
    spun[0] = T_gt[0]
    assert np.allclose(object_pose_errors(spun, T_gt, points).rotation_deg[1:], 15.0)
    assert object_pose_errors(spun, T_gt, points, symmetric_axis=(0, 0, 1)).rotation_deg.max() < 1e-5


def test_chamfer_of_two_parallel_planes_is_their_gap() -> None:
    g = np.stack(np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101)), -1).reshape(-1, 2)
    a = np.c_[g, np.zeros(len(g))]
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a, a + (0.0, 0.0, 0.01)) == pytest.approx(0.01)
    assert nearest_distances(a[:10], a + (0.0, 0.0, 0.004)) == pytest.approx(np.full(10, 0.004))


# --------------------------------------------------------------------------------------------------------
# typed errors


def test_object_without_masks_is_a_typed_error(tmp_path: Path) -> None:
    """The factory bundle has masks of ``bottle`` only; point its contact segment at ``table``."""
    fb = make_bundle(tmp_path / "b")
    manifest = json.loads((fb.path / "manifest.json").read_text())
    manifest["segments"][1]["object"] = "table"
    (fb.path / "manifest.json").write_text(json.dumps(manifest))
    robot = load_robot("tiago_dual")
    with open_bundle(fb.path) as bundle, pytest.raises(ObjectReconstructionError, match="no masked pixels"):
        reconstruct_objects(bundle, robot)
    with open_bundle(fb.path) as bundle, pytest.raises(ObjectReconstructionError, match="no contact segment"):
        reconstruct_objects(bundle, robot, ObjectReconstructionConfig(objects=("bottle",)))
    with pytest.raises(ObjectReconstructionError, match="voxel_m must be > 0"):
        ObjectReconstructionConfig(voxel_m=0.0)
    with pytest.raises(ObjectReconstructionError, match="min_points must be >= 6"):
        ObjectReconstructionConfig(min_points=3)


# --------------------------------------------------------------------------------------------------------
# the recorded demo


def world_from_odom_at_segment(bundle: Any, gt: dict[str, F], first_frame: int) -> F:
    """``T_world_odom`` at a segment from the head camera's true pose at its first frame (see docstring)."""
    robot = load_robot(bundle.manifest.robot_id)
    head = bundle.manifest.head_camera
    T_odom_head = camera_trajectories(bundle, robot, frames=[first_frame], cameras=[head])[head][0]
    return np.asarray(gt[f"T_world_cam/{head}"][first_frame] @ np.linalg.inv(T_odom_head))


def track_errors(track: ObjectTrack, bundle: Any, gt: dict[str, F], T_odom_obj: F | None = None) -> Any:
    T_world_odom = world_from_odom_at_segment(bundle, gt, int(track.frames[0]))
    T_est = T_world_odom @ (track.T_odom_obj if T_odom_obj is None else T_odom_obj)
    T_gt = gt[f"T_world_obj/{track.name}"][track.frames]
    return object_pose_errors(T_est, T_gt, track.points_obj, (0.0, 0.0, 1.0) if track.symmetric else None)


@pytest.fixture(scope="module")
def can(recorded_demo: tuple[Path, Path]) -> Iterator[tuple[ObjectTrack, Any, dict[str, F], Path]]:
    bundle_dir, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    with open_bundle(bundle_dir) as bundle:
        cfg = ObjectReconstructionConfig(objects=("cola_can",))
        tracks = reconstruct_objects(bundle, load_robot("tiago_dual"), cfg)
        assert len(tracks) == 1
        yield tracks[0], bundle, gt, gt_dir


def test_recorded_can_track_matches_ground_truth(can: tuple[ObjectTrack, Any, dict[str, F], Path]) -> None:
    track, bundle, gt, _ = can
    seg = bundle.manifest.segments[track.segment_index]
    assert track.symmetric and track.name == "cola_can" and track.arms == ["right"]
    assert list(track.frames) == list(range(seg.start, seg.end)) and track.T_odom_obj.shape == (
        len(track.frames),
        4,
        4,
    )
    assert np.allclose(track.T_odom_obj[0, :3, :3], np.eye(3))  # object axes parallel to odom at t0
    assert np.linalg.norm(track.points_obj.mean(axis=0)) < 0.005  # origin at the first view's centroid
    e = track_errors(track, bundle, gt)
    assert (
        np.median(e.translation_m) <= CAN_TRANSLATION_MEDIAN_M
        and e.translation_m.max() <= CAN_TRANSLATION_MAX_M
    )
    assert (
        np.median(e.rotation_deg) <= CAN_ROTATION_MEDIAN_DEG and e.rotation_deg.max() <= CAN_ROTATION_MAX_DEG
    )
    # the can is lifted by ~55 cm: a static estimate would be far off
    lift = (
        gt["T_world_obj/cola_can"][track.frames[-1], 2, 3] - gt["T_world_obj/cola_can"][track.frames[0], 2, 3]
    )
    assert lift > 0.4
    report = track.report
    assert report["registered_frames"] >= 0.9 * len(track.frames)
    assert report["prior_frames"].get("right", 0) >= 20  # the grasp prior carried it while lifted
    assert set(report["fallback_frames"]) == {"no_points", "ill_conditioned", "poor_fitness", "jump"}
    assert report["icp_rms_median_m"] < 0.003 and report["timings_s"]["total"] < 60.0
    # teeth: a track 3 cm off, or tilted 15 deg, after the first frame breaks the bounds
    shifted = track.T_odom_obj.copy()
    shifted[1:, :3, 3] += (0.0, 0.03, 0.0)
    assert np.median(track_errors(track, bundle, gt, shifted).translation_m) > CAN_TRANSLATION_MEDIAN_M
    tilt = pose((np.radians(15.0), 0.0, 0.0), (0.0, 0.0, 0.0))
    tilted = track.T_odom_obj.copy()
    tilted[1:] = tilted[1:] @ tilt
    assert np.median(track_errors(track, bundle, gt, tilted).rotation_deg) > CAN_ROTATION_MEDIAN_DEG


def test_recorded_can_mesh_matches_ground_truth(can: tuple[ObjectTrack, Any, dict[str, F], Path]) -> None:
    track, bundle, gt, gt_dir = can
    f0 = int(track.frames[0])
    T_world_obj_est = world_from_odom_at_segment(bundle, gt, f0) @ track.T_odom_obj[0]
    T_world_obj_gt = gt["T_world_obj/cola_can"][f0]
    gt_mesh = trimesh.load(gt_dir / "objects" / "cola_can.glb", force="mesh")
    gt_world = transform_points(T_world_obj_gt, trimesh.sample.sample_surface(gt_mesh, 40000, seed=0)[0])
    est_obj = trimesh.sample.sample_surface(track.mesh, 40000, seed=1)[0]
    est_world = transform_points(T_world_obj_est, est_obj)
    accuracy = nearest_distances(est_world, gt_world).mean()
    assert accuracy <= CAN_ACCURACY_M
    assert chamfer_distance(est_world, gt_world) <= CAN_CHAMFER_COMPLETE_M
    # the part of the true surface the cameras saw (every 5th frame, all cameras, true poses)
    seen = np.zeros(len(gt_world), dtype=bool)
    for i in range(0, len(track.frames), 5):
        k = int(track.frames[i])
        T_gt_k = gt["T_world_obj/cola_can"][k] @ invert(T_world_obj_gt)
        for cam, info in bundle.manifest.cameras.items():
            mask = bundle.mask(cam, "cola_can", k)
            if mask is not None and mask.any():
                seen |= observed_points(
                    transform_points(T_gt_k, gt_world),
                    bundle.depth_m(cam, k),
                    intrinsics_matrix(info),
                    gt[f"T_world_cam/{cam}"][k],
                    mask,
                )
    assert 0.4 < seen.mean() < 0.9  # the bottom (on the table) and some of the far side are never seen
    assert chamfer_distance(est_world, gt_world[seen]) <= CAN_CHAMFER_OBSERVED_M
    # teeth: the mesh 1 cm off fails the accuracy bound
    assert nearest_distances(est_world + (0.01, 0.0, 0.0), gt_world).mean() > CAN_ACCURACY_M
    # vertex colours come from the images: a red cola can
    visual = track.mesh.visual
    assert isinstance(visual, trimesh.visual.ColorVisuals)
    rgb = np.asarray(visual.vertex_colors)[:, :3].astype(float)
    assert np.median(rgb[:, 0]) > 1.5 * np.median(rgb[:, 1])
    assert track.report["fusion"]["voxel_m"] <= 0.003


def test_recorded_can_grasp_prior_alone_follows_the_hand(recorded_demo: tuple[Path, Path]) -> None:
    """With every ICP result rejected (min_fitness > 1) the track is the motion prior alone: moving with
    the closed right hand it follows the lifted can; predicting static (no closure counts as holding)
    it does not."""
    bundle_dir, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    robot = load_robot("tiago_dual")
    base = dict(objects=("cola_can",), min_fitness=1.01, max_fused_frames=1)
    with open_bundle(bundle_dir) as bundle:
        held = reconstruct_objects(bundle, robot, ObjectReconstructionConfig(**base))[0]  # type: ignore[arg-type]
        static = reconstruct_objects(
            bundle,
            robot,
            ObjectReconstructionConfig(**base, grasp_closure_min=1.1),  # type: ignore[arg-type]
        )[0]
        assert held.report["fallback_frames"]["poor_fitness"] == len(held.frames) - 1
        e_held = track_errors(held, bundle, gt)
        e_static = track_errors(static, bundle, gt)
    assert np.median(e_held.translation_m) < 0.01 and e_held.translation_m.max() < 0.03
    assert e_static.translation_m.max() > 0.3 and static.report["prior_frames"] == {}


def test_recorded_can_from_the_wrist_camera_alone(recorded_demo: tuple[Path, Path]) -> None:
    """The right wrist camera first sees the can some 30 frames into the segment: the frames before
    get the prior backwards (static), the object frame starts at the first frame with points."""
    bundle_dir, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    cfg = ObjectReconstructionConfig(objects=("cola_can",), cameras=("right_wrist",), max_fused_frames=10)
    with open_bundle(bundle_dir) as bundle:
        track = reconstruct_objects(bundle, load_robot("tiago_dual"), cfg)[0]
        e = track_errors(track, bundle, gt)
    assert track.report["untracked_frames"] >= 20
    first = track.parts[0].status.index("icp")
    assert all(s == "untracked" for s in track.parts[0].status[:first])
    assert np.allclose(track.T_odom_obj[:first], track.T_odom_obj[first])
    assert np.median(e.translation_m) <= 0.005 and np.median(e.rotation_deg) <= 2.0
    assert len(track.mesh.faces) > 500


# --------------------------------------------------------------------------------------------------------
# the recorded bimanual demo (records its own demo: slow)


@pytest.mark.slow
def test_recorded_bimanual_box_matches_ground_truth(tmp_path: Path) -> None:
    from services.demo.sim.record import RecordConfig, record_demo

    rec = RecordConfig(
        task="bimanual_box",
        fps=10.0,
        head_resolution=(320, 200),
        wrist_resolution=(160, 96),
        workers=2,
        mask_cameras=("head", "left_wrist", "right_wrist"),
    )
    summary = record_demo(rec, tmp_path / "bundle")
    gt_dir = Path(summary["ground_truth"])
    _, gt = load_ground_truth(gt_dir)
    gt_mesh = trimesh.load(gt_dir / "objects" / "box.glb", force="mesh")
    with open_bundle(tmp_path / "bundle") as bundle:
        tracks = reconstruct_objects(bundle, load_robot("tiago_dual"))
        assert [t.name for t in tracks] == ["box", "box"] and not tracks[0].symmetric
        for track in tracks:
            e = track_errors(track, bundle, gt)
            assert np.median(e.translation_m) <= 0.005 and np.median(e.rotation_deg) <= 2.0
            f0 = int(track.frames[0])
            T_est = world_from_odom_at_segment(bundle, gt, f0) @ track.T_odom_obj[0]
            est = transform_points(T_est, trimesh.sample.sample_surface(track.mesh, 40000, seed=1)[0])
            ref = transform_points(
                gt["T_world_obj/box"][f0], trimesh.sample.sample_surface(gt_mesh, 40000, seed=0)[0]
            )
            assert nearest_distances(est, ref).mean() <= 0.003
