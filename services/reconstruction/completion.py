"""World completion: surfaces no camera saw, added to the source scene's splats and mesh with their
provenance (observed or completed).

Method, after the observed surface is fused and seeded with splats:

1. **Object footprints.** Where an annotated object stood while the robot drove (the navigation frames'
   object masks, eroded, back-projected with their depth), the surface beneath it was hidden: the
   support plane is the median height of the observed upward surface in a ring around the object's
   convex hull (below its lowest point), and its unknown cells within ``footprint_margin_m`` of the hull
   and inside the convex hull of the support's known cells are filled.
2. **Structure** (:mod:`services.reconstruction.structure`): the floor over the room's bounds, the outer
   walls from the floor to the ceiling across the room's sides, partitions above their highest observed
   cell in each column they were seen in (a doorway below a lintel stays open), the ceiling over the
   room's bounds.

Each plane's fill is coloured by an :class:`services.reconstruction.plane_fill.Inpainter` from the known
cells of the same plane (:mod:`services.reconstruction.plane_fill`). Completed splats are seeded at
``cell_m`` spacing (coarser than the observed ones: they carry no detail); the mesh gets coarse quads
of ``mesh_cell_m``. Provenance codes: :data:`OBSERVED` 0, :data:`COMPLETED_STRUCTURE` 1,
:data:`COMPLETED_FOOTPRINT` 2.

Frames: the scene's (``odom`` for the source scene; z up, metres). Cameras OpenCV optical.

Failure modes: see the two modules above; a footprint whose ring shows no upward surface (an object
held in front of a wall) is skipped; completed floor may lie under furniture the cameras never saw
(planning treats it per its own switch, and issue 29's unobserved-space handling reads the provenance).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy import ndimage
from shapely import contains_xy
from shapely.geometry import MultiPoint

from services.reconstruction.plane_fill import (
    INPAINTERS,
    Inpainter,
    Plane,
    PlaneFill,
    fill_cells,
    observed_texture,
    raster_over,
)
from services.reconstruction.structure import RoomStructure, StructureConfig, detect_structure

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

OBSERVED = 0
COMPLETED_STRUCTURE = 1
COMPLETED_FOOTPRINT = 2
# the frontier of space no camera saw (:mod:`services.reconstruction.unobserved`): collider only, no splats
UNOBSERVED = 3
PROVENANCE_NAMES = {
    OBSERVED: "observed",
    COMPLETED_STRUCTURE: "completed_structure",
    COMPLETED_FOOTPRINT: "completed_footprint",
    UNOBSERVED: "unobserved",
}

Z = np.array([0.0, 0.0, 1.0])
X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class CompletionConfig:
    footprints: bool = True
    structure: bool = True
    inpainter: str = "telea"  # a key of plane_fill.INPAINTERS
    cell_m: float = 0.02  # completed splat spacing
    mesh_cell_m: float = 0.1
    on_plane_m: float = 0.03  # observed splats this close to a plane are its known texture
    footprint_margin_m: float = 0.06
    footprint_ring_m: float = 0.25
    structure_cfg: StructureConfig = field(default_factory=StructureConfig)

    def make_inpainter(self) -> Inpainter:
        inpainter: Inpainter = INPAINTERS[self.inpainter]()
        return inpainter


@dataclass(frozen=True)
class StandingPlace:
    """Points (N, 3) of one object seen standing still (one navigation segment), world frame."""

    name: str
    points: FloatArray


@dataclass
class Completion:
    fills: list[tuple[int, str, PlaneFill]]  # (provenance, label, fill)
    structure: RoomStructure | None
    report: dict[str, Any]

    def splat_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.uint8]]:
        """xyz, normals, rgb, quat_wxyz and provenance of every completed splat."""
        if not self.fills:
            z3, z4 = np.zeros((0, 3)), np.zeros((0, 4))
            return z3, z3, z3, z4, np.zeros(0, dtype=np.uint8)
        fs = [f for _, _, f in self.fills]
        prov = np.concatenate([np.full(len(f.xyz), p, dtype=np.uint8) for p, _, f in self.fills])
        return (
            np.concatenate([f.xyz for f in fs]),
            np.concatenate([f.normals for f in fs]),
            np.concatenate([f.rgb for f in fs]),
            np.concatenate([f.quat_wxyz for f in fs]),
            prov,
        )

    def mesh(self) -> tuple[trimesh.Trimesh, NDArray[np.uint8]]:
        """The completed surface's coarse mesh (vertex colours) and its per-vertex provenance."""
        parts, prov = [], []
        for p, _, f in self.fills:
            if len(f.mesh_faces):
                parts.append(
                    trimesh.Trimesh(
                        f.mesh_vertices, f.mesh_faces, vertex_colors=f.mesh_colours, process=False
                    )
                )
                prov.append(np.full(len(f.mesh_vertices), p, dtype=np.uint8))
        if not parts:
            return trimesh.Trimesh(
                np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False
            ), np.zeros(0, dtype=np.uint8)
        merged = trimesh.util.concatenate(parts)
        assert isinstance(merged, trimesh.Trimesh)
        return merged, np.concatenate(prov)


def _fill_plane(
    plane: Plane,
    s_range: tuple[float, float],
    t_range: tuple[float, float],
    xyz: FloatArray,
    rgb: FloatArray,
    cfg: CompletionConfig,
    inpainter: Inpainter,
    fill_rule: Any,
    colour_xyz: FloatArray | None = None,
    colour_rgb: FloatArray | None = None,
) -> PlaneFill | None:
    raster = raster_over(plane, s_range, t_range, cfg.cell_m)
    tex, known = observed_texture(raster, xyz, rgb, cfg.on_plane_m)
    # random splat positions leave some cells of an observed surface empty: a closing keeps those from
    # being filled while a hole wider than a cell stays open
    covered = ndimage.binary_closing(known, structure=np.ones((3, 3), dtype=bool), border_value=1) | known
    fill = fill_rule(raster, covered)
    if not fill.any():
        return None
    if colour_xyz is not None and colour_rgb is not None and len(colour_xyz):
        # colour-only samples (far points, not fused): they tell the texture, not the geometry
        tex2, known2 = observed_texture(raster, colour_xyz, colour_rgb, 2.0 * cfg.on_plane_m)
        extra = known2 & ~known
        tex[extra] = tex2[extra]
        known = known | known2
    if known.any():
        colours = inpainter.inpaint(tex, known)
    else:  # nothing of this plane was seen: the mean colour of the scene, flat
        colours = np.broadcast_to(
            np.clip(np.rint(rgb.mean(axis=0) * 255), 0, 255).astype(np.uint8), tex.shape
        ).copy()
    return fill_cells(raster, fill, colours, max(1, int(round(cfg.mesh_cell_m / cfg.cell_m))))


def footprint_fills(
    places: list[StandingPlace], xyz: FloatArray, normals: FloatArray, rgb: FloatArray, cfg: CompletionConfig
) -> tuple[list[PlaneFill], list[dict[str, Any]]]:
    """Support-surface fills under the objects' standing places (module docstring, step 1)."""
    inpainter = cfg.make_inpainter()
    fills: list[PlaneFill] = []
    report: list[dict[str, Any]] = []
    up = normals[:, 2] > 0.8
    for place in places:
        p = place.points
        hull = MultiPoint([tuple(q) for q in p[:, :2]]).convex_hull
        bottom = float(np.percentile(p[:, 2], 2))
        ring = hull.buffer(cfg.footprint_ring_m)
        near = up & (xyz[:, 2] < bottom + 0.05) & (xyz[:, 2] > bottom - 0.15)
        near[near] = contains_xy(ring, xyz[near, 0], xyz[near, 1]) & ~contains_xy(
            hull.buffer(0.02), xyz[near, 0], xyz[near, 1]
        )
        if near.sum() < 20:
            report.append({"object": place.name, "skipped": "no support surface around it"})
            continue
        z = float(np.median(xyz[near, 2]))
        plane = Plane(origin=np.array([0.0, 0.0, z]), u=X, v=Y)
        x0, y0, x1, y1 = ring.bounds
        target = hull.buffer(cfg.footprint_margin_m)

        def rule(raster: Any, known: BoolArray, target: Any = target) -> BoolArray:
            rows, cols = np.mgrid[0 : raster.height, 0 : raster.width]
            c = raster.centres(rows.ravel(), cols.ravel())
            inside = contains_xy(target, c[:, 0], c[:, 1]).reshape(known.shape)
            kr, kc = np.nonzero(known)
            if len(kr) >= 3:
                support = MultiPoint([tuple(q) for q in raster.centres(kr, kc)[:, :2]]).convex_hull
                inside &= contains_xy(support.buffer(raster.cell_m), c[:, 0], c[:, 1]).reshape(known.shape)
            return np.asarray(inside & ~known)

        f = _fill_plane(plane, (x0, x1), (y0, y1), xyz, rgb, cfg, inpainter, rule)
        if f is not None:
            fills.append(f)
        report.append(
            {"object": place.name, "support_z": round(z, 3), "splats": 0 if f is None else len(f.xyz)}
        )
    return fills, report


def structure_fills(
    room: RoomStructure,
    xyz: FloatArray,
    rgb: FloatArray,
    cfg: CompletionConfig,
    colour_xyz: FloatArray | None = None,
    colour_rgb: FloatArray | None = None,
) -> list[tuple[str, PlaneFill]]:
    """Floor, walls and ceiling fills of the room (module docstring, step 2)."""
    inpainter = cfg.make_inpainter()
    ex, ey = room.room_axes()
    x0, y0, x1, y1 = room.bounds
    out: list[tuple[str, PlaneFill]] = []

    def everywhere(raster: Any, known: BoolArray) -> BoolArray:
        return np.asarray(~known)

    floor = Plane(origin=room.floor_z * Z, u=ex, v=ey)
    f = _fill_plane(floor, (x0, x1), (y0, y1), xyz, rgb, cfg, inpainter, everywhere, colour_xyz, colour_rgb)
    if f is not None:
        out.append(("floor", f))
    if room.ceiling_z is None:
        return out
    ceiling = Plane(origin=room.ceiling_z * Z, u=ey, v=ex)  # ey x ex = -z: facing down into the room
    f = _fill_plane(ceiling, (y0, y1), (x0, x1), xyz, rgb, cfg, inpainter, everywhere, colour_xyz, colour_rgb)
    if f is not None:
        out.append(("ceiling", f))
    corners = np.array([x0 * ex + y0 * ey, x1 * ex + y0 * ey, x1 * ex + y1 * ey, x0 * ex + y1 * ey])
    height = (0.0, room.ceiling_z - room.floor_z)
    for k, wall in enumerate(room.walls):
        if wall.outer:
            s = corners @ wall.plane.u
            rule = everywhere
            s_range = (float(s.min()), float(s.max()))
        else:
            s_range = wall.s_range

            def rule(raster: Any, known: BoolArray) -> BoolArray:
                # a partition: above the highest known cell of every column it was seen in
                rows = np.arange(raster.height)[:, None]
                top = np.where(known, rows, -1).max(axis=0)
                return np.asarray((rows > top[None, :]) & (top[None, :] >= 0) & ~known)

        f = _fill_plane(wall.plane, s_range, height, xyz, rgb, cfg, inpainter, rule, colour_xyz, colour_rgb)
        if f is not None:
            out.append((f"wall{k}{'' if wall.outer else '_partition'}", f))
    return out


def complete_scene(
    mesh: trimesh.Trimesh,
    xyz: FloatArray,
    normals: FloatArray,
    rgb: FloatArray,
    places: list[StandingPlace],
    cfg: CompletionConfig | None = None,
    far_xyz: FloatArray | None = None,
    far_rgb: FloatArray | None = None,
) -> Completion:
    """Completed surfaces of a scene given its observed mesh and splats (module docstring). ``far_xyz``
    (N, 3) with colours ``far_rgb`` (N, 3, in [0, 1]) are points seen too far to fuse: they place walls
    the mesh lacks and colour the planes they lie on."""
    cfg = cfg or CompletionConfig()
    fills: list[tuple[int, str, PlaneFill]] = []
    report: dict[str, Any] = {"inpainter": cfg.inpainter, "cell_m": cfg.cell_m}
    if cfg.footprints and places:
        fp, rep = footprint_fills(places, xyz, normals, rgb, cfg)
        fills += [(COMPLETED_FOOTPRINT, f"footprint{k}", f) for k, f in enumerate(fp)]
        report["footprints"] = rep
    room = detect_structure(mesh, cfg.structure_cfg, far_xyz) if cfg.structure else None
    if room is not None:
        fills += [
            (COMPLETED_STRUCTURE, label, f)
            for label, f in structure_fills(room, xyz, rgb, cfg, far_xyz, far_rgb)
        ]
        report["structure"] = {
            "yaw_deg": round(float(np.degrees(room.yaw)), 2),
            "floor_z": round(room.floor_z, 3),
            "ceiling_z": None if room.ceiling_z is None else round(room.ceiling_z, 3),
            "ceiling_observed": room.ceiling_observed,
            "bounds": [round(b, 3) for b in room.bounds],
            "walls": [
                {
                    "offset_m": round(w.offset_m, 3),
                    "area_m2": round(w.area_m2, 2),
                    "outer": w.outer,
                    "top_z": round(w.top_z, 2),
                }
                for w in room.walls
            ],
        }
    report["splats"] = {label: len(f.xyz) for _, label, f in fills}
    return Completion(fills, room, report)


def standing_places(
    object_points: dict[tuple[str, int], FloatArray], min_points: int = 30
) -> list[StandingPlace]:
    """One :class:`StandingPlace` per (object, navigation segment) with enough points; points far from
    the object's median (mask edges that caught the background's depth) are dropped."""
    out = []
    for (name, _), p in sorted(object_points.items()):
        if len(p) < min_points:
            continue
        med = np.median(p, axis=0)
        r = np.linalg.norm(p[:, :2] - med[:2], axis=1)
        keep = r <= np.percentile(r, 95) * 1.2
        out.append(StandingPlace(name, p[keep]))
    return out


def erode(mask: BoolArray, px: int) -> BoolArray:
    return np.asarray(ndimage.binary_erosion(mask, iterations=px) if px > 0 else mask, dtype=bool)


def vertex_provenance(mesh: trimesh.Trimesh) -> NDArray[np.uint8]:
    """Per-vertex provenance of a scene mesh loaded from a world's ``scene_mesh.ply`` (trimesh keeps the
    PLY's extra vertex properties in ``metadata["_ply_raw"]``); all :data:`OBSERVED` without one."""
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = getattr(getattr(raw, "dtype", None), "names", None) or ()
    if raw is None or "provenance" not in names or len(raw) != len(mesh.vertices):
        return np.zeros(len(mesh.vertices), dtype=np.uint8)
    return np.asarray(raw["provenance"], dtype=np.uint8)


def without_completed_floor(
    mesh: trimesh.Trimesh, provenance: NDArray[np.uint8], floor_max_z_m: float = 0.15
) -> trimesh.Trimesh:
    """``mesh`` without its completed floor: faces with a completed vertex that face up below
    ``floor_max_z_m`` (completed walls, ceiling and support surfaces stay: they are obstacles or
    surfaces to place on, not ground to drive on)."""
    completed = np.isin(provenance[mesh.faces], (COMPLETED_STRUCTURE, COMPLETED_FOOTPRINT)).any(axis=1)
    floor = (mesh.face_normals[:, 2] > 0.9) & (mesh.triangles_center[:, 2] < floor_max_z_m)
    out = mesh.copy()
    out.update_faces(~(completed & floor))
    out.remove_unreferenced_vertices()
    return out


@dataclass(frozen=True)
class WorldMeshes:
    """A scene mesh split for planning: ``surfaces`` (observed and completed: support surfaces, rays) and
    ``frontier`` (the closure of unobserved space, :mod:`services.reconstruction.unobserved`; empty when the
    world has none or it was left out). The collider is both
    (:func:`services.planning.collision_world.scene_collider`)."""

    surfaces: trimesh.Trimesh
    frontier: trimesh.Trimesh


def planning_meshes(
    mesh: trimesh.Trimesh, completed_floor: bool = True, unobserved_obstacles: bool = True
) -> WorldMeshes:
    """``mesh`` (a world's ``scene_mesh.ply`` as loaded, its provenance in the PLY) split into surfaces and
    the unobserved frontier; without ``completed_floor`` the completed floor is dropped
    (:func:`without_completed_floor`), without ``unobserved_obstacles`` the frontier."""
    prov = vertex_provenance(mesh)
    frontier_face = (prov[mesh.faces] == UNOBSERVED).any(axis=1)

    def part(keep: NDArray[np.bool_]) -> tuple[trimesh.Trimesh, NDArray[np.uint8]]:
        used = np.unique(mesh.faces[keep])
        remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        colours = getattr(mesh.visual, "vertex_colors", None)
        kept = None if colours is None or len(colours) != len(mesh.vertices) else np.asarray(colours)[used]
        out = trimesh.Trimesh(mesh.vertices[used], remap[mesh.faces[keep]], vertex_colors=kept, process=False)
        return out, prov[used]

    surfaces, surfaces_prov = part(~frontier_face)
    if not completed_floor:
        surfaces = without_completed_floor(surfaces, surfaces_prov)
    frontier, _ = part(frontier_face & unobserved_obstacles)
    return WorldMeshes(surfaces, frontier)
