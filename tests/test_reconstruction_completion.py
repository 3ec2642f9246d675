"""World completion on synthetic rooms with known answers: the room's planes and bounds, the colour of a
filled plane against its true texture (Telea and exemplar), footprints under objects, provenance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from services.reconstruction.completion import (
    COMPLETED_FOOTPRINT,
    COMPLETED_STRUCTURE,
    CompletionConfig,
    StandingPlace,
    complete_scene,
)
from services.reconstruction.plane_fill import (
    ExemplarInpainter,
    Plane,
    TeleaInpainter,
    observed_texture,
    raster_over,
)
from services.reconstruction.structure import detect_structure

ROOM = (-2.0, -1.5, 3.0, 2.5)  # x0, y0, x1, y1 in the room frame
CEILING = 2.6
YAW = np.radians(20.0)


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _grid(x0: float, x1: float, y0: float, y1: float, step: float) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(x0, x1, step) + step / 2, np.arange(y0, y1, step) + step / 2)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def _checker(xy: np.ndarray) -> np.ndarray:
    """A smooth floor texture: a colour gradient (what inpainting can recover)."""
    return np.stack([0.3 + 0.05 * xy[:, 0], 0.4 + 0.05 * xy[:, 1], np.full(len(xy), 0.5)], axis=1)


def _observed_room() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray, np.ndarray]:
    """A room turned by YAW: floor seen except a 1 x 1 m square, walls seen up to 1.5 m, no ceiling. Returns
    the mesh and splats (xyz, normals, rgb) of the observed surface."""
    x0, y0, x1, y1 = ROOM
    R = _rot(YAW)
    parts: list[trimesh.Trimesh] = []
    floor = trimesh.creation.box(extents=(x1 - x0, y1 - y0, 0.01))
    floor.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, -0.005))
    parts.append(floor)
    for cx, cy, ex, ey in (
        (x0 - 0.05, (y0 + y1) / 2, 0.1, y1 - y0),
        (x1 + 0.05, (y0 + y1) / 2, 0.1, y1 - y0),
        ((x0 + x1) / 2, y0 - 0.05, x1 - x0, 0.1),
        ((x0 + x1) / 2, y1 + 0.05, x1 - x0, 0.1),
    ):
        w = trimesh.creation.box(extents=(ex, ey, 1.5))
        w.apply_translation((cx, cy, 0.75))
        parts.append(w)
    mesh = trimesh.util.concatenate(parts)
    assert isinstance(mesh, trimesh.Trimesh)
    T = np.eye(4)
    T[:3, :3] = R
    mesh.apply_transform(T)
    xy = _grid(x0, x1, y0, y1, 0.01)
    hole = (xy[:, 0] > 0.0) & (xy[:, 0] < 1.0) & (xy[:, 1] > 0.0) & (xy[:, 1] < 1.0)
    xy = xy[~hole]
    xyz = np.column_stack([xy, np.zeros(len(xy))]) @ R.T
    normals = np.tile([0.0, 0.0, 1.0], (len(xyz), 1))
    return mesh, xyz, normals, _checker(xy)


def test_structure_finds_floor_walls_bounds_and_no_ceiling() -> None:
    mesh, *_ = _observed_room()
    room = detect_structure(mesh)
    assert room is not None
    assert abs(room.floor_z) < 0.01
    yaw = (room.yaw - YAW + np.pi / 4) % (np.pi / 2) - np.pi / 4
    assert abs(yaw) < np.radians(1.0)
    assert sum(w.outer for w in room.walls) == 4
    # the bounds are the walls' inner faces, in the room frame (up to its 90-degree ambiguity)
    x0, y0, x1, y1 = room.bounds
    assert sorted([round(x1 - x0, 2), round(y1 - y0, 2)]) == [4.0, 5.0]
    assert room.ceiling_z is None or room.ceiling_z < 1.6  # walls end at 1.5 m: no ceiling there


def test_floor_hole_is_filled_with_the_planes_colour() -> None:
    mesh, xyz, normals, rgb = _observed_room()
    done = complete_scene(mesh, xyz, normals, rgb, [], CompletionConfig(footprints=False))
    cxyz, _, crgb, _, prov = done.splat_arrays()
    assert (prov == COMPLETED_STRUCTURE).all()
    p_room = cxyz @ _rot(YAW)  # back into the room frame
    in_hole = (p_room[:, 0] > 0.05) & (p_room[:, 0] < 0.95) & (p_room[:, 1] > 0.05) & (p_room[:, 1] < 0.95)
    assert in_hole.sum() > 0.9 * (0.9 / 0.02) ** 2  # the hole is covered at the completion spacing
    assert np.abs(p_room[in_hole, 2]).max() < 1e-6
    err = np.abs(crgb[in_hole] - _checker(p_room[in_hole, :2])).mean()
    assert err < 0.03, err
    # nothing is completed where the floor was seen
    outside = (p_room[:, 0] < -0.1) | (p_room[:, 0] > 1.1) | (p_room[:, 1] < -0.1) | (p_room[:, 1] > 1.1)
    floor_like = np.abs(p_room[:, 2]) < 0.01
    assert (outside & floor_like).sum() == 0
    # the mesh gets the patch too, with per-vertex provenance
    m, vprov = done.mesh()
    assert len(m.faces) > 0 and (vprov == COMPLETED_STRUCTURE).all()


def test_completion_off_leaves_the_hole() -> None:
    mesh, xyz, normals, rgb = _observed_room()
    done = complete_scene(mesh, xyz, normals, rgb, [], CompletionConfig(footprints=False, structure=False))
    assert len(done.splat_arrays()[0]) == 0


@pytest.mark.parametrize("inpainter", [TeleaInpainter(), ExemplarInpainter()])
def test_inpainters_recover_a_smooth_texture(inpainter: TeleaInpainter | ExemplarInpainter) -> None:
    plane = Plane(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    raster = raster_over(plane, (0.0, 1.0), (0.0, 1.0), 0.02)
    xy = _grid(0.0, 1.0, 0.0, 1.0, 0.02)
    truth, _ = observed_texture(raster, np.column_stack([xy, np.zeros(len(xy))]), _checker(xy), 0.01)
    known = np.ones(truth.shape[:2], dtype=bool)
    known[15:35, 15:35] = False
    out = inpainter.inpaint(np.where(known[..., None], truth, 0).astype(np.uint8), known)
    err = np.abs(out[~known].astype(float) - truth[~known].astype(float)).mean()
    assert err < 6.0, (inpainter.name, err)
    blank = np.abs(truth[~known].astype(float)).mean()  # leaving the hole black is far worse
    assert blank > 10 * err


def test_footprint_on_a_table_is_filled_at_the_tables_height() -> None:
    # a table top at 0.75 m seen all around a can that stood at (0.5, 0.5)
    xy = _grid(0.0, 1.0, 0.0, 1.0, 0.01)
    under = np.linalg.norm(xy - 0.5, axis=1) < 0.05
    xyz = np.column_stack([xy[~under], np.full((~under).sum(), 0.75)])
    normals = np.tile([0.0, 0.0, 1.0], (len(xyz), 1))
    rgb = np.tile([0.6, 0.5, 0.4], (len(xyz), 1))
    ang = np.linspace(0, 2 * np.pi, 200)
    can = np.column_stack([0.5 + 0.033 * np.cos(ang), 0.5 + 0.033 * np.sin(ang), 0.76 + 0.1 * (ang / 7)])
    mesh = trimesh.Trimesh()
    cfg = CompletionConfig(structure=False)
    done = complete_scene(mesh, xyz, normals, rgb, [StandingPlace("cola_can", can)], cfg)
    cxyz, _, crgb, _, prov = done.splat_arrays()
    assert (prov == COMPLETED_FOOTPRINT).all()
    assert np.allclose(cxyz[:, 2], 0.75, atol=0.005)
    r = np.linalg.norm(cxyz[:, :2] - 0.5, axis=1)
    assert r.max() < 0.033 + cfg.footprint_margin_m + 0.02
    assert len(cxyz) > 0.8 * np.pi * 0.05**2 / 0.02**2  # the hole under the can is covered
    assert np.allclose(crgb, [0.6, 0.5, 0.4], atol=0.02)
    # without the object's standing place nothing is filled: the footprint comes from where objects stood
    assert len(complete_scene(mesh, xyz, normals, rgb, [], cfg).splat_arrays()[0]) == 0


def test_completed_floor_can_be_left_out_of_planning(tmp_path: Path) -> None:
    from services.reconstruction.completion import OBSERVED, vertex_provenance, without_completed_floor

    mesh, xyz, normals, rgb = _observed_room()
    done = complete_scene(mesh, xyz, normals, rgb, [], CompletionConfig(footprints=False))
    extra, prov = done.mesh()
    merged = trimesh.util.concatenate([mesh, extra])
    assert isinstance(merged, trimesh.Trimesh)
    merged.vertex_attributes["provenance"] = np.concatenate([np.zeros(len(mesh.vertices), np.uint8), prov])
    merged.export(tmp_path / "scene_mesh.ply")
    loaded = trimesh.load(tmp_path / "scene_mesh.ply", force="mesh", process=False)
    assert isinstance(loaded, trimesh.Trimesh)
    vprov = vertex_provenance(loaded)
    assert (vprov != OBSERVED).sum() == len(prov)
    kept = without_completed_floor(loaded, vprov)
    dropped = len(loaded.faces) - len(kept.faces)
    completed_floor = (
        (vprov[loaded.faces] != OBSERVED).any(axis=1)
        & (loaded.face_normals[:, 2] > 0.9)
        & (loaded.triangles_center[:, 2] < 0.15)
    )
    assert dropped == completed_floor.sum() > 0
    # the completed walls stay (no ceiling in this room: walls end at 1.5 m)
    assert (np.abs(kept.face_normals[:, 2]) < 0.2).sum() == (np.abs(loaded.face_normals[:, 2]) < 0.2).sum()
