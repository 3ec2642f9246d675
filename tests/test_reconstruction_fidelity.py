"""The completed source world against the simulator's truth at viewpoints the demo never took.

A recorded demo (10 fps, small images) is reconstructed as the reconstruct stage does (every camera fused,
footprints and structure completed). The robot is then turned in place at a few of the demo's base poses
(new headings, the navigation posture: the wrists look at the upper walls and the ceiling) and each camera
is rendered by the product and by the simulator in the same state
(:class:`services.demo.sim.fidelity.GroundTruthComparer`). The completed world must have almost no holes
and match the truth up to a gain/offset; the same world without its completed splats (provenance in
``splats.ply``) must show the holes completion filled.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.demo.reader import open_bundle
from services.demo.sim.fidelity import GroundTruthComparer, turned_trajectory
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory
from services.reconstruction.source_world import reconstruct_source_world
from services.rendering.image_metrics import ViewStats
from services.rendering.splat_ply import read_splats_ply
from services.rendering.splats import load_splat_scene, scene_from_ply_dict
from services.rendering.trajectory_render import RenderConfig
from services.robots.model import load_robot
from services.spec import ReconstructionSpec, RenderSpec

pytestmark = pytest.mark.slow  # two renders of 36 views after a reconstruction: ~1-2 min

TURNS_DEG = (90.0, 180.0, 270.0)


@pytest.fixture(scope="module")
def world(recorded_demo: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(1)
    bundle_dir, gt_dir = recorded_demo
    out = tmp_path_factory.mktemp("completed_world")
    spec = ReconstructionSpec(frame_stride=6, held_out_views=0, splat_spacing_m=0.015)
    with open_bundle(bundle_dir) as b:
        robot = load_robot(b.manifest.robot_id)
        reconstruct_source_world(b, robot, spec, 0, out)
        grippers = {a: np.asarray(g, dtype=np.float64) for a, g in b.states.grippers.items()}
        nav = [k for s in b.manifest.segments if s.kind == "navigation" for k in range(s.start, s.end)]
    return {"out": out, "gt": gt_dir, "robot": robot, "grippers": grippers, "nav": nav}


def _turned(world: dict, source: SourceTask) -> Trajectory:
    """The demo's true states at four navigation frames, turned in place by each of TURNS_DEG."""
    frames = [world["nav"][int(i)] for i in np.linspace(0, len(world["nav"]) - 1, 4).round()]
    return turned_trajectory(world["robot"], source, world["gt"], world["grippers"], frames, TURNS_DEG)


def _measure(world: dict, observed_only: bool) -> dict[str, dict]:
    out = world["out"]
    source = SourceTask.load(out / "source_task")
    robot = world["robot"]
    if observed_only:
        props = read_splats_ply(out / "scene" / "splats.ply")
        keep = props["provenance"] == 0
        splats = scene_from_ply_dict({k: v[keep] for k, v in props.items()})
    else:
        splats = load_splat_scene(out / "scene" / "splats.ply")
    rs = RenderSpec()
    sizes = {c: rs.image_size(c, robot.spec.head_camera) for c in rs.cameras}
    traj = _turned(world, source)
    stats = {c: ViewStats() for c in sizes}
    with GroundTruthComparer(
        robot,
        splats,
        source,
        world["gt"],
        RenderConfig.for_resolution("policy", sizes, False),
        out / "sim",
    ) as gtc:
        for k in range(traj.n_frames):
            for c, p in gtc.compare(traj, k).items():
                stats[c].add(p.truth_rgb, p.ours_rgb, p.compared, p.holes, p.truth_depth_m, p.ours_depth_m)
    summary = {c: s.summary() for c, s in stats.items()}
    print(("observed only " if observed_only else "completed ") + json.dumps(summary))
    return summary


@pytest.fixture(scope="module")
def completed(world: dict) -> dict[str, dict]:
    return _measure(world, observed_only=False)


@pytest.fixture(scope="module")
def observed_only(world: dict) -> dict[str, dict]:
    return _measure(world, observed_only=True)


def test_world_files_carry_provenance(world: dict) -> None:
    props = read_splats_ply(world["out"] / "scene" / "splats.ply")
    prov = props["provenance"]
    assert set(np.unique(prov)) <= {0.0, 1.0, 2.0}
    assert (prov == 0).mean() > 0.5 and (prov == 1).sum() > 1000  # observed first, structure completed
    report = json.loads((world["out"] / "scene" / "report.json").read_text())
    assert sorted(report["background"]["cameras"]) == ["head", "left_wrist", "right_wrist"]
    assert report["splats"]["provenance"]["completed_structure"] == int((prov == 1).sum())
    assert (world["out"] / "scene" / "completion.png").exists()


@pytest.mark.parametrize("camera, max_holes", [("head", 0.01), ("left_wrist", 0.02), ("right_wrist", 0.02)])
def test_completed_world_has_no_holes_at_new_headings(completed: dict, camera: str, max_holes: float) -> None:
    s = completed[camera]
    assert s["pixels"] > 10_000
    assert s["hole_fraction"] <= max_holes
    assert s["depth_rel_median"] < 0.05  # the completed planes stand where the true walls are
    assert s["psnr_fit_db"] >= 19.0


def test_without_completion_the_holes_return(completed: dict, observed_only: dict) -> None:
    # the case that must fail: the same world, its completed splats dropped
    worst = max(observed_only[c]["hole_fraction"] for c in observed_only)
    assert worst > 0.05
    assert all(observed_only[c]["hole_fraction"] >= completed[c]["hole_fraction"] for c in completed)
    assert sum(observed_only[c]["psnr_fit_db"] for c in completed) < sum(
        completed[c]["psnr_fit_db"] for c in completed
    )
