"""The reconstruct stage end to end in embedded mode: a recorded demo in, the world's files out, checked
against the simulator's ground truth (scene mesh, object tracks) and the recorded views (splat PSNR)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from services.demo.sim.record import load_ground_truth
from services.reconstruction.completion import planning_meshes
from services.reconstruction.metrics import mesh_surface_distance
from services.reconstruction.object_metrics import object_pose_errors
from services.rendering.splat_ply import read_splats_ply


@pytest.fixture(scope="module")
def reconstructed(planned_job: dict) -> dict:
    """The session's planned job (``conftest.planned_job``): its ingest and reconstruct stages ran with this
    module's spec (``frame_stride=6, held_out_views=3, splat_spacing_m=0.015``; the source world and sim
    layout 1), so the reconstruction the later stages planned in is the one checked here, made once."""
    spec = planned_job["view"]["spec"]
    assert spec["reconstruction"]["frame_stride"] == 6 and spec["reconstruction"]["held_out_views"] == 3
    assert spec["reconstruction"]["splat_spacing_m"] == 0.015 and spec["scenes"]["sim_layouts"] == [1]
    return planned_job


def _artifact(reconstructed: dict, name: str, shard: int = 0) -> Path:
    (a,) = [
        a
        for a in reconstructed["view"]["artifacts"]
        if a["stage"] == "reconstruct" and a["name"] == name and (a["shard"] or 0) == shard
    ]
    return Path(reconstructed["out"]) / a["path"]


def test_job_runs_ingest_then_reconstruct(reconstructed: dict) -> None:
    view = reconstructed["view"]
    assert view["status"] == "succeeded", view.get("failures")
    assert [s["name"] for s in view["stages"]][:2] == ["ingest", "reconstruct"]
    names = {a["name"] for a in view["artifacts"] if a["stage"] == "reconstruct" and not a["shard"]}
    assert {"scene_mesh.ply", "splats.ply", "camera_poses.npz", "report.json", "comparison.png"} <= names
    assert {"objects.json", "object_tracks.npz", "object_tracks.png"} <= names
    assert {"object_cola_can_seg1.ply", "object_bin_seg3.ply"} <= names


def test_scene_mesh_and_splats_match_the_world(reconstructed: dict, recorded_demo: tuple[Path, Path]) -> None:
    _, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    scene = trimesh.load(gt_dir / "scene.glb", force="mesh")
    loaded = trimesh.load(_artifact(reconstructed, "scene_mesh.ply"), force="mesh", process=False)
    mesh = planning_meshes(loaded).surfaces  # the frontier of unobserved space lies where nothing was seen
    mesh.apply_transform(gt["T_world_odom"])
    rng = np.random.default_rng(1)
    pts = mesh.vertices[rng.choice(len(mesh.vertices), 8000, replace=False)]
    dist = mesh_surface_distance(pts, scene.triangles)
    assert float(np.median(dist)) <= 0.02  # the target
    splats = read_splats_ply(_artifact(reconstructed, "splats.ply"))
    xyz = np.stack([splats[a] for a in "xyz"], axis=1).astype(np.float64)
    xyz = xyz @ gt["T_world_odom"][:3, :3].T + gt["T_world_odom"][:3, 3]
    d = mesh_surface_distance(xyz[rng.choice(len(xyz), 5000, replace=False)], scene.triangles)
    assert float(np.median(d)) <= 0.02
    report = json.loads(_artifact(reconstructed, "report.json").read_text())
    assert report["splats"]["count"] == len(xyz)
    assert len(report["held_out"]["psnr_db"]) == 3
    # measured ~23-24 dB median at this stride and spacing; the target is 22 dB
    assert report["held_out"]["psnr_db_median"] >= 21.0


def test_object_tracks_follow_the_objects(reconstructed: dict, recorded_demo: tuple[Path, Path]) -> None:
    _, gt_dir = recorded_demo
    _, gt = load_ground_truth(gt_dir)
    doc = json.loads(_artifact(reconstructed, "objects.json").read_text())
    assert [(o["name"], o["symmetric"]) for o in doc["objects"]] == [("cola_can", True), ("bin", False)]
    with np.load(_artifact(reconstructed, "object_tracks.npz")) as z:
        frames, T_odom_obj = z["cola_can/seg1/frames"], z["cola_can/seg1/T_odom_obj"]
    mesh = trimesh.load(_artifact(reconstructed, "object_cola_can_seg1.ply"), force="mesh")
    T_world_obj = gt["T_world_odom"] @ T_odom_obj
    errors = object_pose_errors(
        T_world_obj, gt["T_world_obj/cola_can"][frames], mesh.vertices, (0.0, 0.0, 1.0)
    )
    # measured median 0.3 mm / max 4.3 mm, 0.4 deg / 1.1 deg (the targets: 1 cm, 5 deg)
    assert float(np.median(errors.translation_m)) <= 0.005 and float(errors.translation_m.max()) <= 0.015
    assert float(np.median(errors.rotation_deg)) <= 3.0
    # placement, not only motion: the mesh at the first tracked frame lies on the true object's surface
    gt_mesh = trimesh.load(gt_dir / "objects" / "cola_can.glb", force="mesh")
    gt_mesh.apply_transform(gt["T_world_obj/cola_can"][frames[0]])
    placed = mesh.vertices @ T_world_obj[0, :3, :3].T + T_world_obj[0, :3, 3]
    assert float(np.median(mesh_surface_distance(placed, gt_mesh.triangles))) <= 0.01


def test_generated_world_shard_writes_a_metric_world(reconstructed: dict, tmp_path: Path) -> None:
    """Shard 1 is sim layout 1, exported as a world package and imported like a generated world: its
    support surfaces are the layout's tables at their true heights."""
    from services.demo.sim.world_export import export_world

    doc = json.loads(_artifact(reconstructed, "world.json", shard=1).read_text())
    assert doc["source"] == {"kind": "sim_layout", "layout": 1}
    truth = export_world(1, tmp_path / "truth", splats_per_m2=10.0)
    tables = sorted(t["height"] for t in truth["support_surfaces"] if t["kind"] == "table")
    found = [s["height"] for s in doc["support_surfaces"] if not s["floor"]]
    for h in tables:
        assert min(abs(h - f) for f in found) < 0.01, (h, found)
    mesh = trimesh.load(_artifact(reconstructed, "scene_mesh.ply", shard=1), force="mesh")
    assert abs(float(mesh.bounds[0, 2])) < 0.01  # floor at z = 0, metric
    splats = read_splats_ply(_artifact(reconstructed, "splats.ply", shard=1))
    assert len(splats["x"]) == doc["counts"]["splats"] > 1000


def test_splat_import_finds_the_collider_beside_the_splats(tmp_path: Path) -> None:
    from workers.stages.reconstruct import _splat_and_collider

    (tmp_path / "room.ply").write_bytes(b"x" * 100)
    (tmp_path / "collider.glb").write_bytes(b"x")
    assert _splat_and_collider(tmp_path) == (tmp_path / "room.ply", tmp_path / "collider.glb")
    assert _splat_and_collider(tmp_path / "room.ply")[1] == tmp_path / "collider.glb"
    (tmp_path / "other.obj").write_bytes(b"x")
    assert _splat_and_collider(tmp_path)[1] == tmp_path / "collider.glb"  # the named one wins
    (tmp_path / "collider.glb").unlink()
    (tmp_path / "more.obj").write_bytes(b"x")
    with pytest.raises(FileNotFoundError, match="exactly one collider"):
        _splat_and_collider(tmp_path)
