"""Simulated house layouts, textures and meshes: geometry checked against the layout's own numbers."""

from __future__ import annotations

import math
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
import trimesh

from services.demo.sim.layout import (
    BIN,
    BOX,
    CAN,
    DINING_TABLE,
    SIDE_TABLE,
    LayoutError,
    Part,
    WorldLayout,
    house_layout,
)
from services.demo.sim.meshes import (
    body_mesh,
    layout_scene_mesh,
    object_mesh,
    object_textured_mesh,
    scene_arrays,
)
from services.demo.sim.textures import (
    TEXTURE_SPECS,
    default_texture_root,
    load_texture,
    make_texture,
    sample_texture,
    texture_dir,
)
from services.scenes.textured_mesh import Material, write_obj

LAYOUTS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def layouts() -> dict[int, WorldLayout]:
    return {i: house_layout(i) for i in LAYOUTS}


@pytest.fixture(scope="module")
def tex_root() -> Path:
    return default_texture_root()  # keyed by the generator's source hash, so never stale


# ------------------------------------------------------------------------------------------------
# Independent geometry: convex polygon clipping (Sutherland-Hodgman), not the generator's SAT test.


def _clip(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    out = list(subject)
    for a, b in zip(clipper, np.roll(clipper, -1, axis=0), strict=True):
        inp, out = out, []
        if not inp:
            break

        def inside(p: np.ndarray, a: np.ndarray = a, b: np.ndarray = b) -> bool:
            return float((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])) >= 0.0

        for k, cur in enumerate(inp):
            prev = inp[k - 1]
            if inside(cur) != inside(prev):
                d1, d2 = cur - prev, b - a
                t = ((a[0] - prev[0]) * d2[1] - (a[1] - prev[1]) * d2[0]) / (d1[0] * d2[1] - d1[1] * d2[0])
                out.append(prev + t * d1)
            if inside(cur):
                out.append(cur)
    return np.array(out)


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _overlap_volume(a: Part, b: Part, Ta: np.ndarray | None = None, Tb: np.ndarray | None = None) -> float:
    za, zb = a.z_range(Ta), b.z_range(Tb)
    dz = min(za[1], zb[1]) - max(za[0], zb[0])
    if dz <= 0:
        return 0.0
    return _area(_clip(a.footprint(Ta), b.footprint(Tb))) * dz


# ------------------------------------------------------------------------------------------------
# Layouts.


def test_layouts_are_deterministic_and_distinct(layouts: dict[int, WorldLayout]) -> None:
    for i in (0, 1, 4):
        assert house_layout(i) == layouts[i]
    assert house_layout(2, seed=7) == house_layout(2, seed=7)
    signatures = {
        (L.room_bounds, tuple(round(c, 6) for t in L.tables.values() for c in t.center))
        for L in layouts.values()
    }
    assert len(signatures) == len(LAYOUTS)
    assert house_layout(1, seed=1).room_bounds != layouts[1].room_bounds
    # the demo house keeps its geometry under another seed; only the look changes
    reseeded = house_layout(0, seed=3)
    assert reseeded.tables == layouts[0].tables and reseeded.robot_start == layouts[0].robot_start
    assert {m.key for m in reseeded.materials()} != {m.key for m in layouts[0].materials()}
    with pytest.raises(LayoutError):
        house_layout(-1)


def test_demo_house_anchors(layouts: dict[int, WorldLayout]) -> None:
    L = layouts[0]
    xmin, ymin, xmax, ymax = L.room_bounds
    assert (xmax - xmin, ymax - ymin, L.wall_height) == pytest.approx((8.0, 6.0, 2.5))
    dining, side = L.tables[DINING_TABLE], L.tables[SIDE_TABLE]
    assert (dining.z, side.z) == pytest.approx((0.74, 0.62))
    assert 3.0 <= math.dist(dining.center, side.center) <= 4.2
    can, box = L.objects[CAN], L.objects[BOX]
    assert can.symmetric and not box.symmetric
    assert can.extents == pytest.approx((0.066, 0.066, 0.122))
    assert box.extents == pytest.approx((0.30, 0.22, 0.15))
    assert (can.support, box.support) == (DINING_TABLE, SIDE_TABLE)
    assert 2.0 <= math.dist(can.pose.xyz[:2], L.bin.center) <= 3.0
    assert L.bin.rim_z == pytest.approx(0.45) and L.bin.inner_size == pytest.approx((0.35, 0.35))
    # the can sits near the dining-table edge that faces the robot's approach (south, -y)
    assert 0.08 <= can.pose.xyz[1] - (dining.center[1] - dining.size[1] / 2) <= 0.15
    # robot starts ~2 m from the dining table, facing it
    x, y, yaw = L.robot_start
    to_table = np.subtract(dining.center, (x, y))
    assert 1.5 <= float(np.linalg.norm(to_table)) <= 2.5
    assert abs(math.remainder(math.atan2(to_table[1], to_table[0]) - yaw, 2 * math.pi)) < 0.2
    # interior partition with a doorway at least 0.9 m wide, floor to >= 2 m
    partition = L.static_body("partition")
    full_height = sorted(
        (p.pose.xyz[1] - p.size[1] / 2, p.pose.xyz[1] + p.size[1] / 2)
        for p in partition.parts
        if p.z_range()[0] < 0.01
    )
    assert len(full_height) == 2 and full_height[1][0] - full_height[0][1] >= 0.9
    lintel = [p for p in partition.parts if p.z_range()[0] >= 2.0]
    assert len(lintel) == 1 and lintel[0].z_range()[1] == pytest.approx(L.wall_height)


@pytest.mark.parametrize("layout_id", LAYOUTS)
def test_static_bodies_do_not_interpenetrate(layouts: dict[int, WorldLayout], layout_id: int) -> None:
    L = layouts[layout_id]
    bodies = [b for b in L.static if b.kind != "floor"]
    for a, b in combinations(bodies, 2):
        if a.kind == "wall" and b.kind == "wall":
            continue  # walls meet at corners by construction; checked by the wall test below
        for pa in a.parts:
            for pb in b.parts:
                assert _overlap_volume(pa, pb) < 1e-7, (layout_id, a.name, b.name)
    # furniture stands inside the room and on the floor
    xmin, ymin, xmax, ymax = L.room_bounds
    for b in bodies:
        if b.kind in ("wall", "ceiling"):
            continue
        for p in b.parts:
            fp = p.footprint()
            assert (fp[:, 0] >= xmin - 1e-9).all() and (fp[:, 0] <= xmax + 1e-9).all(), b.name
            assert (fp[:, 1] >= ymin - 1e-9).all() and (fp[:, 1] <= ymax + 1e-9).all(), b.name
        assert min(p.z_range()[0] for p in b.parts) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("layout_id", LAYOUTS)
def test_ceiling_rests_on_the_walls(layouts: dict[int, WorldLayout], layout_id: int) -> None:
    L = layouts[layout_id]
    (ceiling,) = [b for b in L.static if b.kind == "ceiling"]
    assert min(p.z_range()[0] for p in ceiling.parts) == pytest.approx(L.wall_height, abs=1e-9)
    xmin, ymin, xmax, ymax = L.room_bounds
    fp = ceiling.parts[0].footprint()
    assert np.allclose(fp.min(axis=0), (xmin, ymin)) and np.allclose(fp.max(axis=0), (xmax, ymax))


@pytest.mark.parametrize("layout_id", LAYOUTS)
def test_walls_meet_without_overlap(layouts: dict[int, WorldLayout], layout_id: int) -> None:
    walls = [p for b in layouts[layout_id].static if b.kind == "wall" for p in b.parts]
    for pa, pb in combinations(walls, 2):
        assert _overlap_volume(pa, pb) < 1e-9


@pytest.mark.parametrize("layout_id", LAYOUTS)
def test_objects_rest_on_their_supports(layouts: dict[int, WorldLayout], layout_id: int) -> None:
    L = layouts[layout_id]
    for obj in L.objects.values():
        surface = L.tables[obj.support]
        assert obj.bottom_z == pytest.approx(surface.z, abs=1e-3), obj.name
        for part in obj.parts:
            assert surface.contains(part.footprint(obj.T_world_obj), inset=0.02).all(), obj.name
            # no other static part intrudes into the object
            for body in L.static:
                for sp in body.parts:
                    assert _overlap_volume(part, sp, obj.T_world_obj) < 1e-9, (obj.name, body.name)
    can, box = L.objects[CAN], L.objects[BOX]
    assert _overlap_volume(can.parts[0], box.parts[0], can.T_world_obj, box.T_world_obj) == 0.0


@pytest.mark.parametrize("layout_id", LAYOUTS)
def test_robot_start_has_free_space(layouts: dict[int, WorldLayout], layout_id: int) -> None:
    L = layouts[layout_id]
    x, y, _ = L.robot_start
    free_radius = 0.28 + 0.5  # base disc plus room to unfold the arms
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * free_radius + (x, y)
    for body in L.static:
        if body.kind in ("floor", "ceiling"):
            continue
        for p in body.parts:
            assert _area(_clip(p.footprint(), square)) == 0.0, body.name
    xmin, ymin, xmax, ymax = L.room_bounds
    assert xmin + free_radius <= x <= xmax - free_radius and ymin + free_radius <= y <= ymax - free_radius
    assert L.bin.name == BIN


# ------------------------------------------------------------------------------------------------
# Textures.


def test_textures_are_rich_periodic_and_deterministic(tex_root: Path) -> None:
    for name, spec in TEXTURE_SPECS.items():
        for variant in (0, 2):
            img = load_texture(tex_root, Material(name, variant))
            assert img.shape == (spec.size, spec.size, 3) and img.dtype == np.uint8
            grey = img.astype(float).mean(axis=2)
            col_steps = np.abs(np.diff(grey, axis=1, append=grey[:, :1])).mean(axis=0)  # last: wrap-around
            row_steps = np.abs(np.diff(grey, axis=0, append=grey[:1])).mean(axis=1)
            assert grey.std() > 10.0, (name, variant)
            assert col_steps.mean() + row_steps.mean() > 10.0, (name, variant)  # fine detail, edges
            if spec.tile_m is not None:
                # tileable: stepping across the wrap is no bigger than the steps inside the texture
                assert col_steps[-1] <= 1.1 * col_steps[:-1].max(), (name, variant)
                assert row_steps[-1] <= 1.1 * row_steps[:-1].max(), (name, variant)
    a, b = make_texture(Material("table_wood", 4)), make_texture(Material("table_wood", 4))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, make_texture(Material("table_wood", 5)))
    assert np.array_equal(
        load_texture(tex_root, Material("table_wood", 0)), make_texture(Material("table_wood", 0))
    )


def test_texture_dir_and_sampling(layouts: dict[int, WorldLayout], tex_root: Path) -> None:
    folder = texture_dir(layouts[0], tex_root)
    for m in layouts[0].materials():
        assert (folder / f"{m.key}.png").stat().st_size > 10_000
    img = np.zeros((4, 4, 3), dtype=np.uint8)
    img[0, 3] = 255  # top-right texel: u high, v high (OpenGL convention)
    assert sample_texture(img, np.array([[7 / 8, 7 / 8]]))[0] == pytest.approx([1.0, 1.0, 1.0])
    assert sample_texture(img, np.array([[1 / 8, 1 / 8]]))[0] == pytest.approx([0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------------------------
# Meshes.


def _uv_scale(vertices: np.ndarray, uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per triangle: |d uv| / |d xyz| along its first edge."""
    e_xyz = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e_uv = uv[faces[:, 1]] - uv[faces[:, 0]]
    return np.linalg.norm(e_uv, axis=1) / np.linalg.norm(e_xyz, axis=1)


def test_static_meshes_have_metric_uvs_and_cover_the_parts(layouts: dict[int, WorldLayout]) -> None:
    L = layouts[0]
    for body in L.static:
        m = body_mesh(body, L)
        spec = TEXTURE_SPECS[body.material.texture]
        assert spec.tile_m is not None
        assert (m.uv >= 0).all() and (m.uv <= 1).all()
        size = spec.size
        expected = (size - 1) / size / spec.tile_m  # texel-centre inset shrinks [0, 1] by one texel
        if body.kind in ("floor", "wall", "table"):  # boxes only: every triangle is planar-metric
            assert _uv_scale(m.vertices, m.uv, m.faces) == pytest.approx(expected, rel=1e-6), body.name
    floor = body_mesh(L.static_body("floor"), L)
    xmin, ymin, xmax, ymax = L.room_bounds
    assert floor.area() == pytest.approx((xmax - xmin) * (ymax - ymin))  # only the top is meshed
    assert np.allclose(floor.vertices[:, 2], 0.0)
    # table legs' tops are buried under the table top and dropped; the top's underside is kept
    table = body_mesh(L.static_body(DINING_TABLE), L)
    assert not np.any(np.isclose(table.vertices[:, 2], 0.70) & (np.abs(table.normals[:, 2] - 1) < 1e-9))
    assert np.any(np.isclose(table.vertices[:, 2], 0.70) & (np.abs(table.normals[:, 2] + 1) < 1e-9))


def test_object_meshes_match_their_specs(layouts: dict[int, WorldLayout], tex_root: Path) -> None:
    can, box = layouts[0].objects[CAN], layouts[0].objects[BOX]
    for obj in (can, box):
        mesh = object_mesh(obj, tex_root)
        assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
        assert mesh.bounds[1] - mesh.bounds[0] == pytest.approx(obj.extents, abs=1e-9)
        assert mesh.bounds.mean(axis=0) == pytest.approx([0, 0, 0], abs=1e-9)  # frame at the centre
        merged = mesh.copy()
        merged.merge_vertices(merge_tex=True, merge_norm=True)
        assert merged.is_watertight, obj.name
        assert merged.volume > 0  # outward winding
    r, h = 0.033, 0.122
    polygon_area = 0.5 * 48 * r**2 * math.sin(2 * math.pi / 48)
    assert object_mesh(can, tex_root).volume == pytest.approx(polygon_area * h, rel=1e-9)
    assert object_mesh(box, tex_root).volume == pytest.approx(0.30 * 0.22 * 0.15, rel=1e-9)
    # every box face maps to its own atlas cell (the box is not symmetric)
    m = object_textured_mesh(box)
    cells = {(int(u * 3), int((1 - v) * 2)) for u, v in m.uv.reshape(-1, 4, 2).mean(axis=1)}
    assert len(cells) == 6


def test_obj_files_have_one_material(layouts: dict[int, WorldLayout], tmp_path: Path) -> None:
    L = layouts[0]
    mesh = body_mesh(L.static_body("shelf"), L)
    tex = tmp_path / "tex.png"
    tex.write_bytes(b"")
    path = write_obj(mesh, tmp_path / "shelf.obj", tex)
    text = path.read_text()
    assert text.count("usemtl") == 1 and "map_Kd tex.png" in path.with_suffix(".mtl").read_text()
    assert text.count("\nv ") == len(mesh.vertices) and text.count("\nf ") == len(mesh.faces)
    loaded = trimesh.load(path, force="mesh", process=False)
    assert isinstance(loaded, trimesh.Trimesh)
    assert loaded.area == pytest.approx(mesh.area(), rel=1e-5)


def test_scene_mesh_and_arrays(layouts: dict[int, WorldLayout], tex_root: Path) -> None:
    L = layouts[0]
    arrays = scene_arrays(L, include_objects=True)
    assert arrays.faces.max() < len(arrays.vertices)
    assert set(arrays.body_names) == {b.name for b in L.static} | set(L.objects)
    assert len(arrays.face_material) == len(arrays.faces) == len(arrays.face_body)
    mesh = layout_scene_mesh(L, include_objects=False, texture_root=tex_root, atlas_scale=0.25)
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    lo, hi = mesh.bounds
    xmin, ymin, xmax, ymax = L.room_bounds
    assert lo[2] == pytest.approx(0.0) and hi[2] == pytest.approx(L.wall_height)
    assert lo[0] < xmin and hi[0] > xmax and lo[1] < ymin and hi[1] > ymax  # walls outside the floor
    assert len(mesh.metadata["face_material"]) == len(mesh.faces)
    assert mesh.metadata["materials"] == [m.key for m in scene_arrays(L).materials]  # only those used
    # the atlas shows each face's own texture: colours at face centroids agree with the source images
    static = scene_arrays(L)
    atlas = np.asarray(mesh.visual.material.image.convert("RGB"))
    got = sample_texture(atlas, mesh.visual.uv[mesh.faces].mean(axis=1))
    source_uv = static.uv[static.faces].mean(axis=1)
    want = np.zeros_like(got)
    for k, m in enumerate(static.materials):
        sel = static.face_material == k
        want[sel] = sample_texture(load_texture(tex_root, m), source_uv[sel])
    assert np.median(np.abs(got - want)) < 0.06
