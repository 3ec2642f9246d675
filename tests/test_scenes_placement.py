"""Placement sampling on the synthetic room of test_scenes_regions: containment, resting height, collisions,
yaw, joint configurations and the top-down plot."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from shapely.geometry import Point, Polygon

from services.scenes.mesh_collision import MeshBody, distance
from services.scenes.placement import (
    Placement,
    PlacementConfig,
    PlacementError,
    footprint_world,
    placements_plot,
    sample_configurations,
    sample_placement,
)
from services.scenes.regions import GeometricProposer, PlacementRequest, Region, footprint_of
from services.scenes.support import detect_support_surfaces
from tests.test_scenes_regions import (
    OBSTACLE,
    OPEN_BOX,
    TABLE_TOP,
    bin_mesh,
    can_mesh,
    concat,
    rect,
    synthetic_scene,
    without_bottom,
)

CFG = PlacementConfig()


@pytest.fixture(scope="module")
def room() -> dict:
    mesh = synthetic_scene()
    surfaces = detect_support_surfaces(mesh)
    can = footprint_of("can", can_mesh(), symmetric=True)
    bin_fp = footprint_of("bin", bin_mesh(), symmetric=True)
    table_regions = GeometricProposer().propose(surfaces, PlacementRequest(can, 0.75, False))[:1]
    floor_regions = GeometricProposer().propose(surfaces, PlacementRequest(bin_fp, 0.0, True))
    return {
        "mesh": mesh,
        "scene": MeshBody.from_trimesh(mesh),
        "surfaces": surfaces,
        "can": can,
        "bin": bin_fp,
        "can_body": MeshBody.from_trimesh(can_mesh()),
        "bin_body": MeshBody.from_trimesh(bin_mesh()),
        "table": table_regions,
        "floor": floor_regions,
    }


def _sample(room: dict, fp, regions, body, n: int, seed: int, scene=True) -> list[Placement]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = sample_placement(fp, regions, rng, room["scene"] if scene else None, body, cfg=CFG)
        assert p is not None
        out.append(p)
    return out


def test_can_placements_rest_inside_the_table_top_without_collisions(room: dict) -> None:
    t0 = time.perf_counter()
    placements = _sample(room, room["can"], room["table"], room["can_body"], 200, seed=0)
    elapsed = time.perf_counter() - t0
    print(f"200 can placements (with scene collision): {1000 * elapsed:.1f} ms, {5 * elapsed:.2f} ms each")
    table = Polygon(rect(TABLE_TOP)).buffer(-CFG.edge_margin_m)
    boxes = [Polygon(rect(OBSTACLE)), Polygon(rect(OPEN_BOX))]
    z_true = 0.75 - (-0.06) + CFG.lift_m
    for p in placements:
        assert p.object == "can" and p.region_id == room["table"][0].id
        foot = Polygon(footprint_world(room["can"], p.T_world_obj))
        assert table.contains(foot)
        assert p.T_world_obj[2, 3] == pytest.approx(z_true, abs=1e-12)
        assert p.yaw == 0.0 and np.array_equal(p.T_world_obj[:3, :3], np.eye(3))  # symmetric: no yaw
        # the resting gap is the lift; the boxes on the table (one closed, one open below) are at least the
        # scene margin away, not around the can
        assert distance(room["can_body"], p.T_world_obj, room["scene"], np.eye(4)) >= CFG.lift_m - 1e-9
        assert min(foot.distance(b) for b in boxes) >= CFG.scene_margin_m - 1e-9
    xy = np.array([p.T_world_obj[:2, 3] for p in placements])
    assert np.ptp(xy[:, 0]) > 0.9 and np.ptp(xy[:, 1]) > 0.5  # spread over the 1.2 x 0.8 top
    # without the scene the sampler does not know the boxes: some cans land in them
    blind = _sample(room, room["can"], room["table"], room["can_body"], 200, seed=0, scene=False)
    for b in boxes:
        assert sum(Polygon(footprint_world(room["can"], p.T_world_obj)).within(b) for p in blind) > 0


def test_box_yaw_spreads_and_its_rotated_footprint_stays_inside(room: dict) -> None:
    box_mesh = trimesh.creation.box(extents=(0.16, 0.06, 0.08))
    box = footprint_of("box", box_mesh, symmetric=False)
    placements = _sample(room, box, room["table"], MeshBody.from_trimesh(box_mesh), 200, seed=1)
    yaw = np.array([p.yaw for p in placements])
    assert yaw.min() >= -np.pi and yaw.max() < np.pi
    counts, _ = np.histogram(yaw, bins=4, range=(-np.pi, np.pi))
    assert counts.min() >= 30  # uniform: 50 per quarter expected
    table = Polygon(rect(TABLE_TOP)).buffer(-CFG.edge_margin_m)
    for p in placements:
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        assert np.allclose(p.T_world_obj[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]])
        assert p.T_world_obj[2, 3] == pytest.approx(0.75 + 0.04 + CFG.lift_m, abs=1e-12)
        corners = np.array([[-0.08, -0.03], [0.08, -0.03], [0.08, 0.03], [-0.08, 0.03]])
        assert table.contains(Polygon(corners @ p.T_world_obj[:2, :2].T + p.T_world_obj[:2, 3]))


def test_joint_configurations_keep_can_and_bin_apart(room: dict) -> None:
    # a floor patch around the table: the bin often stands beneath it, where the can would be above it
    near_table = Region("floor_near_table", 0.0, rect((1.0, 0.5, 1.6, 1.6)), 2.56, True, 1.0, "test patch")
    objects = [(room["bin"], [near_table], room["bin_body"]), (room["can"], room["table"], room["can_body"])]
    rng = np.random.default_rng(2)
    t0 = time.perf_counter()
    configs, failures = sample_configurations(objects, 40, rng, room["scene"], CFG)
    print(f"40 joint bin+can configurations: {1000 * (time.perf_counter() - t0):.1f} ms, failures {failures}")
    assert len(configs) == 40 and failures == {"no_region": 0, "no_free_spot": 0}
    for cfg in configs:
        assert set(cfg) == {"bin", "can"}
        bin_foot = Polygon(footprint_world(room["bin"], cfg["bin"].T_world_obj))
        can_foot = Polygon(footprint_world(room["can"], cfg["can"].T_world_obj))
        assert bin_foot.distance(can_foot) >= CFG.object_clearance_m - 1e-9
        assert cfg["bin"].T_world_obj[2, 3] == pytest.approx(0.175 + CFG.lift_m, abs=1e-12)
        assert distance(room["bin_body"], cfg["bin"].T_world_obj, room["scene"], np.eye(4)) > 0  # legs
    # placed independently, the two do come closer than the clearance
    rng = np.random.default_rng(2)
    close = 0
    for _ in range(40):
        b = sample_placement(room["bin"], [near_table], rng, room["scene"], room["bin_body"], cfg=CFG)
        c = sample_placement(room["can"], room["table"], rng, room["scene"], room["can_body"], cfg=CFG)
        assert b is not None and c is not None
        gap = Polygon(footprint_world(room["bin"], b.T_world_obj)).distance(
            Polygon(footprint_world(room["can"], c.T_world_obj))
        )
        close += gap < CFG.object_clearance_m
    assert close > 0


def test_covered_region_has_no_free_spot_and_a_too_small_one_no_region(room: dict) -> None:
    patch = Region("patch", 0.45, rect((0.0, 0.0, 0.3, 0.3)), 0.09, False, 1.0, "test patch")
    slab = trimesh.creation.box(extents=(0.4, 0.4, 0.05))
    slab.apply_translation((0.0, 0.0, 0.475))  # covers the patch from 0.45 to 0.50 m: every can pokes into it
    scene = MeshBody.from_trimesh(slab)
    rng = np.random.default_rng(3)
    assert sample_placement(room["can"], [patch], rng, scene, room["can_body"], cfg=CFG) is None
    objects = [(room["can"], [patch], room["can_body"])]
    configs, failures = sample_configurations(objects, 3, rng, scene, CFG, max_attempts=3)
    assert configs == [] and failures == {"no_region": 0, "no_free_spot": 3}
    # the same patch without the slab is fine; a 0.3 m bin does not fit on it at all
    assert sample_placement(room["can"], [patch], rng, None, None, cfg=CFG) is not None
    assert sample_placement(room["bin"], [patch], rng, None, None, cfg=CFG) is None
    configs, failures = sample_configurations([(room["bin"], [patch], None)], 3, rng, None, CFG)
    assert configs == [] and failures == {"no_region": 1, "no_free_spot": 0}
    configs, failures = sample_configurations([(room["bin"], [], None)], 3, rng, None, CFG)
    assert failures["no_region"] == 1
    with pytest.raises(PlacementError, match="unique"):
        sample_configurations([(room["can"], [patch], None)] * 2, 1, rng, None, CFG)
    with pytest.raises(PlacementError, match="max_tries"):
        PlacementConfig(max_tries=0)


def _placed(p: Placement | None) -> Placement:
    assert p is not None
    return p


def _centre(p: Placement | None) -> Point:
    return Point(_placed(p).T_world_obj[:2, 3])


def test_nothing_inside_the_bin_and_no_placement_over_a_hole(room: dict) -> None:
    floor = trimesh.creation.box(extents=(3.0, 3.0, 0.02))
    floor.apply_translation((0.0, 0.0, -0.01))
    cube = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    cube.apply_translation((0.0, 0.0, 0.02))
    scene = MeshBody.from_trimesh(concat([floor, cube]))
    rng = np.random.default_rng(6)
    # bin centres stay within 0.07 m of the cube: the cube is always wholly inside the bin, whose surface
    # (without a bottom, as reconstructed) it never touches
    open_bin = MeshBody.from_trimesh(without_bottom(bin_mesh()))
    patch = Region("patch", 0.0, rect((0.0, 0.0, 0.5, 0.5)), 0.25, True, 1.0, "")
    assert sample_placement(room["bin"], [patch], rng, scene, open_bin, cfg=CFG) is None
    wide = Region("wide", 0.0, rect((0.0, 0.0, 1.2, 1.2)), 1.44, True, 1.0, "")
    cube_foot = Polygon(rect((0.0, 0.0, 0.04, 0.04)))
    for _ in range(50):
        p = sample_placement(room["bin"], [wide], rng, scene, open_bin, cfg=CFG)
        assert p is not None
        assert Polygon(footprint_world(room["bin"], p.T_world_obj)).distance(cube_foot) > 0
    # an L-shaped top: its outline (convex hull) spans the notch, where the can would stand on nothing
    l_shape = Polygon([(0, 0), (1, 0), (1, 0.3), (0.3, 0.3), (0.3, 1.0), (0, 1.0)])
    corners = [(0, 0), (0.3, 0), (1, 0), (1, 0.3), (0.3, 0.3), (0, 0.3), (0.3, 1), (0, 1)]
    l_top = trimesh.Trimesh(  # an open top of three 0.3 m squares' worth of triangles at 0.75 m
        [(x, y, 0.75) for x, y in corners], [[0, 1, 4], [0, 4, 5], [1, 2, 3], [1, 3, 4], [5, 4, 6], [5, 6, 7]]
    )
    l_mesh = concat([floor, l_top])
    (top,) = [s for s in detect_support_surfaces(l_mesh) if abs(s.height - 0.75) < 1e-6]
    region = Region("L", 0.75, top.polygon, top.area, False, 1.0, "")
    l_scene = MeshBody.from_trimesh(l_mesh)
    centres = [
        _centre(sample_placement(room["can"], [region], rng, l_scene, room["can_body"], cfg=CFG))
        for _ in range(100)
    ]
    assert all(l_shape.contains(c) for c in centres)
    blind = [_centre(sample_placement(room["can"], [region], rng, None, None, cfg=CFG)) for _ in range(100)]
    assert sum(not l_shape.contains(c) for c in blind) > 20  # the notch is 34% of the centre area


def test_region_choice_follows_score_times_area(room: dict) -> None:
    a = Region("a", 0.75, rect((0.0, 0.0, 1.0, 1.0)), 1.0, False, 1.0, "")
    b = Region("b", 0.75, rect((5.0, 0.0, 1.0, 1.0)), 1.0, False, 0.25, "")
    rng = np.random.default_rng(4)
    ids = [
        _placed(sample_placement(room["can"], [a, b], rng, None, None, cfg=CFG)).region_id
        for _ in range(1000)
    ]
    # equal usable areas, scores 1 : 0.25 -> 80% on a (binomial sd 1.3%)
    assert abs(ids.count("a") / 1000 - 0.8) < 0.05


def test_plot_writes_a_png_of_the_requested_size(room: dict, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    objects = [(room["bin"], room["floor"], room["bin_body"]), (room["can"], room["table"], room["can_body"])]
    configs, _ = sample_configurations(objects, 10, rng, room["scene"], CFG)
    path = placements_plot(
        room["surfaces"],
        room["table"] + room["floor"],
        configs,
        tmp_path / "plots" / "placements.png",
        scene_vertices=np.asarray(room["mesh"].vertices),
        footprints={"can": room["can"], "bin": room["bin"]},
        size_px=640,
    )
    assert path.stat().st_size > 1000
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (640, 640, 3)
    # object colours (BGR) of the two outlines are present
    assert np.all(img == (200, 80, 0), axis=-1).sum() > 20  # bin (first name sorted)
    assert np.all(img == (0, 140, 255), axis=-1).sum() > 5  # can
