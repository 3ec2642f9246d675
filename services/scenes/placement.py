"""Sampling initial object placements on proposed regions, and a top-down picture of them.

Frames and units: world frame (z up, metres). A :class:`Placement` is ``T_world_obj``: a yaw about world
z and a translation, because the object frame is z-up-aligned at the source. The object rests on its
region: ``z = region.height - bottom_z_obj + lift_m``.

A candidate pose is accepted when

* the rotated footprint (object-frame convex hull of the mesh in xy) lies inside the region outline
  shrunk by ``edge_margin_m`` (the whole bottom is over the surface),
* it is at least ``object_clearance_m`` in xy from every object placed before (objects at different
  heights are kept apart too, so nothing starts beneath another object where the robot cannot reach it),
* the object mesh does not collide with the scene mesh. The check runs with the object raised by
  ``scene_margin_m``: the resting contact (``lift_m`` below the object) stays out while walls and
  furniture beside it must be ``scene_margin_m`` away,
* (with a scene) nothing is inside the other. Mesh-vs-mesh tests are surface tests
  (:mod:`services.scenes.mesh_collision`), blind to full containment, so the convex hull of the object
  mesh, as a solid, must not touch the scene (a small scene item swallowed by a bin), and a vertical ray
  through the object's origin from its mid-height must first meet, going up, no triangle seen from
  behind (an up-facing one: the object would be inside a closed solid, such as a box on the table), and
  going down, an up-facing triangle within ``support_tol_m`` of the region height (stable: the bottom
  is on the surface, not over a hole in a non-convex top). This assumes scene face normals point into
  free space, as support detection does; regions must lie on the scene mesh.

Candidate centres are drawn uniformly in the region outline shrunk by the edge margin plus the
footprint's inner radius (no accepted centre lies outside it), in batches, and tested in order, so the
result equals one-at-a-time rejection sampling with ``max_tries`` tries.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import coal
import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry

from services.scenes.mesh_collision import MeshBody, coal_transform
from services.scenes.regions import ObjectFootprint, Region
from services.scenes.support import SupportSurface

# (n, 2) world xy -> (n,) yaw (rad): the yaw an object should have there (sample_placement)
YawField = Callable[[NDArray[np.float64]], NDArray[np.float64]]

FloatArray = NDArray[np.float64]

_BATCH = 32


@dataclass(frozen=True)
class Placement:
    """One object's initial pose (world frame)."""

    object: str
    region_id: str
    T_world_obj: FloatArray  # (4, 4): yaw about world z, resting on the region
    yaw: float  # rad; 0 for a symmetric object (yaw irrelevant)


class PlacementError(ValueError):
    """Bad placement input (duplicate object names, nonsensical margins)."""


@dataclass(frozen=True)
class PlacementConfig:
    """Placement margins and effort (metres)."""

    edge_margin_m: float = 0.03  # footprint this far inside the region outline
    object_clearance_m: float = 0.05  # xy gap between placed objects' footprints
    scene_margin_m: float = 0.005  # gap to scene geometry beside and above the object
    lift_m: float = 0.002  # placed this far above the surface so the resting contact is not a collision
    max_tries: int = 200  # candidate poses per placement
    yaw_field_jitter_rad: float = 0.17  # +- about a yaw field's yaw (sample_placement)
    support_tol_m: float = 0.02  # the surface under the object's origin is this close to the region height

    def __post_init__(self) -> None:
        margins = (self.edge_margin_m, self.object_clearance_m, self.scene_margin_m, self.lift_m)
        if min(margins) < 0 or self.max_tries < 1 or self.support_tol_m <= 0:
            raise PlacementError(f"margins must be >= 0, max_tries >= 1 and support_tol_m > 0, got {self}")


def pose_on_region(
    footprint: ObjectFootprint, height: float, x: float, y: float, yaw: float, lift_m: float
) -> FloatArray:
    """``T_world_obj`` of the object resting on a surface at ``height`` with its origin over (x, y)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, height - footprint.bottom_z_obj + lift_m]
    return T


def footprint_world(footprint: ObjectFootprint, T_world_obj: FloatArray) -> FloatArray:
    """The footprint outline (K, 2) in world xy at ``T_world_obj`` (yaw about z + translation)."""
    T = np.asarray(T_world_obj, dtype=np.float64)
    return footprint.polygon_obj @ T[:2, :2].T + T[:2, 3]


def _inner_radius(footprint: ObjectFootprint) -> float:
    """Radius of the largest disc about the object origin inside its footprint (0 if the origin is out)."""
    poly = Polygon(footprint.polygon_obj)
    origin = Point(0.0, 0.0)
    return float(poly.exterior.distance(origin)) if poly.contains(origin) else 0.0


@dataclass(frozen=True)
class _Site:
    """A region prepared for one object: where the footprint must stay and where centres are drawn."""

    region: Region
    allowed: BaseGeometry  # region outline shrunk by the edge margin (a multipolygon if it is not convex)
    triangles: FloatArray  # (T, 3, 2) triangulation of the centre-sampling area
    cum_area: FloatArray  # (T,) cumulative triangle areas
    area: float


def _sites(footprint: ObjectFootprint, regions: Sequence[Region], cfg: PlacementConfig) -> list[_Site]:
    r_in = _inner_radius(footprint)
    out = []
    for region in regions:
        allowed = Polygon(region.polygon).buffer(-cfg.edge_margin_m)
        centres = allowed.buffer(-r_in) if r_in > 0 else allowed
        if region.centres:
            centres = centres.intersection(shapely.union_all([Polygon(c) for c in region.centres]))
        if allowed.is_empty or centres.is_empty or centres.area <= 0:
            continue
        parts = shapely.get_parts(shapely.constrained_delaunay_triangles(centres))
        tri = np.array([np.asarray(p.exterior.coords)[:3] for p in parts], dtype=np.float64)
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        areas = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        if areas.sum() <= 0:
            continue
        out.append(_Site(region, allowed, tri, np.cumsum(areas), float(areas.sum())))
    return out


def usable_sites(footprint: ObjectFootprint, regions: Sequence[Region], cfg: PlacementConfig) -> int:
    """How many of ``regions`` have room for the footprint's centre at all (0: the object fits nowhere)."""
    return len(_sites(footprint, regions, cfg))


def _draw_centres(site: _Site, n: int, rng: np.random.Generator) -> FloatArray:
    """``n`` points uniform in the site's centre-sampling area (area-weighted triangle, barycentric)."""
    k = np.minimum(np.searchsorted(site.cum_area, rng.random(n) * site.cum_area[-1]), len(site.cum_area) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    t = site.triangles[k]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _hull_solid(mesh: MeshBody) -> coal.ConvexBase:
    """The convex hull of the object mesh as a coal solid (catches scene parts entirely inside it)."""
    pts = coal.StdVec_Vec3s()
    pts.extend(list(np.asarray(mesh.mesh.vertices, dtype=np.float64)))
    return coal.Convex.convexHull(pts, False, "")


def _collides(a: coal.CollisionObject, b: coal.CollisionObject, margin_m: float) -> bool:
    # as mesh_collision.collide, on collision objects prepared once per sampling call (a big scene's
    # coal object costs ~0.25 ms to build)
    req = coal.CollisionRequest()
    req.security_margin = float(margin_m)
    return bool(coal.collide(a, b, req, coal.CollisionResult()) > 0)


class SceneCheck:
    """The scene tests of the module docstring for one object, with the coal objects built once (also what
    object state expansion checks a perturbed object with)."""

    def __init__(self, scene: MeshBody, object_mesh: MeshBody | None, cfg: PlacementConfig) -> None:
        self.scene = scene
        self.scene_obj = scene.placed()
        self.top = float(scene.mesh.bounds[1, 2])
        self.cfg = cfg
        self.body = object_mesh
        self.hull = _hull_solid(object_mesh) if object_mesh is not None else None
        self.vertices = np.asarray(scene.mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(scene.mesh.faces, dtype=np.int64)

    def accepts(self, footprint: ObjectFootprint, height: float, T_world_obj: FloatArray) -> bool:
        """Collision-free beside and above (mesh, raised by the margin), nothing of the scene inside the
        object's hull, on an up-facing surface at ``height`` and not inside a solid."""
        cfg = self.cfg
        if self.body is not None and self.hull is not None:
            T_check = T_world_obj.copy()
            T_check[2, 3] += cfg.scene_margin_m
            if _collides(self.body.placed(T_check), self.scene_obj, cfg.scene_margin_m):
                return False
            if _collides(coal.CollisionObject(self.hull, coal_transform(T_world_obj)), self.scene_obj, 0.0):
                return False
        x, y = float(T_world_obj[0, 3]), float(T_world_obj[1, 3])
        mid = height + cfg.lift_m + 0.5 * footprint.height_m
        z, nz = self.vertical_hits(x, y, mid, max(self.top, mid) + 1.0)
        if len(z) and nz[np.argmin(z)] > 0:  # the first surface above is seen from behind: inside a solid
            return False
        z, nz = self.vertical_hits(x, y, height - 2 * cfg.support_tol_m - 0.05, mid)
        if len(z) == 0:
            return False
        first = z >= z.max() - 1e-4  # coincident faces (a box standing on a top): all must face up
        return bool(np.all(nz[first] > 0) and abs(z.max() - height) <= cfg.support_tol_m)

    def vertical_hits(self, x: float, y: float, z0: float, z1: float) -> tuple[FloatArray, FloatArray]:
        """Heights and normal z of the scene triangles that the vertical segment (x, y, z0..z1) crosses
        (world frame), steep triangles (|n_z| < 0.1) left out; found with a needle box on the BVH."""
        req = coal.CollisionRequest()
        req.num_max_contacts = 4096
        req.enable_contact = True
        res = coal.CollisionResult()
        T = np.eye(4)
        T[:3, 3] = [x, y, 0.5 * (z0 + z1)]
        needle = coal.CollisionObject(coal.Box(1e-7, 1e-7, abs(z1 - z0)), coal_transform(T))
        coal.collide(needle, self.scene_obj, req, res)
        ids = np.unique(np.array([c.b2 for c in res.getContacts()], dtype=np.int64))
        if len(ids) == 0:
            return np.zeros(0), np.zeros(0)
        tri = self.vertices[self.faces[ids]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        flat = np.abs(n[:, 2]) >= 0.1
        tri, n = tri[flat], n[flat]
        z = tri[:, 0, 2] - (n[:, 0] * (x - tri[:, 0, 0]) + n[:, 1] * (y - tri[:, 0, 1])) / n[:, 2]
        return z, n[:, 2]


def sample_placement(
    request_object: ObjectFootprint,
    regions: list[Region],
    rng: np.random.Generator,
    scene: MeshBody | None,
    object_mesh: MeshBody | None,
    others: Sequence[tuple[ObjectFootprint, FloatArray]] = (),
    cfg: PlacementConfig | None = None,
    yaw_field: YawField | None = None,
) -> Placement | None:
    """A resting pose (world frame) for ``request_object`` on one of ``regions``, or ``None``.

    The region is drawn with weight ``score * area where its centre can stand``; the centre uniformly in
    that area; yaw uniformly in [-pi, pi) (symmetric objects: yaw = 0, as yaw is irrelevant), or with a
    ``yaw_field`` its yaw at the centre give or take ``cfg.yaw_field_jitter_rad`` (an object the robot
    must face from one side, turned with that side to open floor). The
    acceptance tests are in the module docstring; ``others`` are already placed objects as
    ``(footprint, T_world_obj)``; ``scene`` ``None`` skips the scene tests, ``object_mesh`` ``None`` the
    mesh and hull ones (the ray tests still run with a scene). Returns
    ``None`` after ``cfg.max_tries`` rejected candidates or when no region has room.
    """
    cfg = cfg or PlacementConfig()
    sites = _sites(request_object, regions, cfg)
    if not sites:
        return None
    weights = np.array([max(s.region.score, 0.0) * s.area for s in sites])
    if weights.sum() <= 0:
        return None
    weights /= weights.sum()
    other_polys = [Polygon(footprint_world(fp, T)) for fp, T in others]
    check = SceneCheck(scene, object_mesh, cfg) if scene is not None else None
    tries = 0
    while tries < cfg.max_tries:
        n = min(_BATCH, cfg.max_tries - tries)
        tries += n
        which = rng.choice(len(sites), size=n, p=weights)
        yaw = np.zeros(n) if request_object.symmetric else rng.uniform(-np.pi, np.pi, size=n)
        xy = np.empty((n, 2))
        for j in np.unique(which):
            xy[which == j] = _draw_centres(sites[j], int((which == j).sum()), rng)
        if yaw_field is not None:  # the uniform draw kept (the stream unchanged), scaled to the jitter
            yaw = np.asarray(yaw_field(xy)) + yaw / np.pi * cfg.yaw_field_jitter_rad
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)
        ring = np.einsum("nij,kj->nki", R, request_object.polygon_obj) + xy[:, None, :]
        polys = shapely.polygons(ring)
        ok = np.zeros(n, dtype=bool)
        for j in np.unique(which):
            sel = which == j
            ok[sel] = shapely.contains(sites[j].allowed, polys[sel])
        for other in other_polys:
            ok &= shapely.distance(polys, other) >= cfg.object_clearance_m
        for i in np.flatnonzero(ok):
            site = sites[int(which[i])]
            T = pose_on_region(
                request_object, site.region.height, xy[i, 0], xy[i, 1], float(yaw[i]), cfg.lift_m
            )
            if check is not None and not check.accepts(request_object, site.region.height, T):
                continue
            return Placement(request_object.name, site.region.id, T, float(yaw[i]))
    return None


def sample_configurations(
    objects: list[tuple[ObjectFootprint, list[Region], MeshBody | None]],
    n: int,
    rng: np.random.Generator,
    scene: MeshBody | None,
    cfg: PlacementConfig | None = None,
    max_attempts: int | None = None,
    yaw_fields: Mapping[str, YawField] | None = None,
) -> tuple[list[dict[str, Placement]], dict[str, int]]:
    """Up to ``n`` joint configurations (world frame): every object placed, each avoiding those before it.

    ``objects`` are ``(footprint, ranked regions, object mesh or None)`` in placement order (list larger
    objects first: they are harder to fit). Attempts stop at ``n`` configurations or ``max_attempts``
    (default ``2 n``) attempts. A configuration that cannot place every object is skipped and counted by
    cause: ``"no_free_spot"`` (``max_tries`` candidates all rejected) or ``"no_region"`` (an object has no
    region with room for it; as every attempt would fail the same way, sampling stops at once and counts
    1). Returns ``(configurations, failures)``; object names must be unique.
    """
    cfg = cfg or PlacementConfig()
    failures = {"no_region": 0, "no_free_spot": 0}
    names = [fp.name for fp, _, _ in objects]
    if len(set(names)) != len(names):
        raise PlacementError(f"object names must be unique, got {names}")
    if any(usable_sites(fp, regions, cfg) == 0 for fp, regions, _ in objects):
        failures["no_region"] = 1
        return [], failures
    attempts = 2 * n if max_attempts is None else max_attempts
    configurations: list[dict[str, Placement]] = []
    for _ in range(attempts):
        if len(configurations) >= n:
            break
        placed: dict[str, Placement] = {}
        others: list[tuple[ObjectFootprint, FloatArray]] = []
        for fp, regions, mesh in objects:
            p = sample_placement(fp, regions, rng, scene, mesh, others, cfg, (yaw_fields or {}).get(fp.name))
            if p is None:
                failures["no_free_spot"] += 1
                break
            placed[fp.name] = p
            others.append((fp, p.T_world_obj))
        else:
            configurations.append(placed)
    return configurations, failures


_COLOURS_BGR = [(200, 80, 0), (0, 140, 255), (60, 170, 0), (180, 0, 180), (0, 200, 200), (120, 60, 200)]


def _nice_length(span: float) -> float:
    """A 1/2/5 x 10^k length near a fifth of ``span``."""
    target = max(span / 5.0, 1e-6)
    base = 10.0 ** np.floor(np.log10(target))
    return float(min((m * base for m in (1.0, 2.0, 5.0, 10.0)), key=lambda v: abs(v - target)))


def placements_plot(
    surfaces: Sequence[SupportSurface],
    regions: Sequence[Region],
    configurations: Sequence[Mapping[str, Placement]],
    path: Path,
    scene_vertices: FloatArray | None = None,
    footprints: Mapping[str, ObjectFootprint] | None = None,
    size_px: int = 800,
) -> Path:
    """Top-down PNG (``size_px`` square, world x right, world y up) of the scene and sampled placements.

    Scene vertices are grey dots, support surfaces grey outlines, regions translucent red fills, each
    placement its rotated footprint outline (a cross with a yaw tick when ``footprints`` lacks the
    object) in a colour per object; a legend and a scale bar in metres. Returns ``path``.
    """
    pts = [np.asarray(s.polygon, dtype=np.float64) for s in surfaces] + [
        np.asarray(r.polygon) for r in regions
    ]
    for cfg in configurations:
        pts += [p.T_world_obj[None, :2, 3] for p in cfg.values()]
    if scene_vertices is not None and len(scene_vertices):
        pts.append(np.asarray(scene_vertices, dtype=np.float64)[:, :2])
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 0.1))
    centre = (lo + hi) / 2.0
    margin = 40
    scale = (size_px - 2 * margin) / span  # pixels per metre

    def to_px(xy: FloatArray) -> NDArray[np.int32]:
        u = (xy[..., 0] - centre[0]) * scale + size_px / 2.0
        v = size_px / 2.0 - (xy[..., 1] - centre[1]) * scale
        return np.stack([u, v], -1).round().astype(np.int32)

    img = np.full((size_px, size_px, 3), 255, dtype=np.uint8)
    if scene_vertices is not None and len(scene_vertices):
        uv = to_px(np.asarray(scene_vertices, dtype=np.float64)[:, :2])
        inside = np.all((uv >= 0) & (uv < size_px), axis=1)
        img[uv[inside, 1], uv[inside, 0]] = (170, 170, 170)
    overlay = img.copy()
    for r in regions:
        cv2.fillPoly(overlay, [to_px(np.asarray(r.polygon))], (60, 60, 230))
    img = np.asarray(cv2.addWeighted(overlay, 0.35, img, 0.65, 0.0), dtype=np.uint8)
    for s in surfaces:
        cv2.polylines(img, [to_px(np.asarray(s.polygon))], True, (90, 90, 90), 1, cv2.LINE_AA)
    for r in regions:
        c = to_px(np.asarray(r.polygon).mean(axis=0))
        cv2.putText(
            img, r.id, (int(c[0]), int(c[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 40, 160), 1, cv2.LINE_AA
        )
    names = sorted({name for cfg in configurations for name in cfg})
    colour = {name: _COLOURS_BGR[i % len(_COLOURS_BGR)] for i, name in enumerate(names)}
    for cfg in configurations:
        for name, p in cfg.items():
            fp = footprints.get(name) if footprints else None
            if fp is not None:
                cv2.polylines(
                    img, [to_px(footprint_world(fp, p.T_world_obj))], True, colour[name], 1, cv2.LINE_AA
                )
            else:
                o = p.T_world_obj[:2, 3]
                tip = o + 0.05 * p.T_world_obj[:2, 0]
                cv2.drawMarker(img, tuple(int(a) for a in to_px(o)), colour[name], cv2.MARKER_CROSS, 6)
                cv2.line(
                    img, tuple(int(a) for a in to_px(o)), tuple(int(a) for a in to_px(tip)), colour[name], 1
                )
    for i, name in enumerate(names):
        y = 20 + 18 * i
        cv2.rectangle(img, (10, y - 10), (22, y + 2), colour[name], -1)
        label = f"{name} ({sum(name in c for c in configurations)})"
        cv2.putText(img, label, (28, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    bar = _nice_length(span)
    x0, y0 = margin, size_px - 15
    cv2.line(img, (x0, y0), (x0 + int(round(bar * scale)), y0), (0, 0, 0), 2)
    cv2.putText(img, f"{bar:g} m", (x0, y0 - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path
