"""Simulated house layouts as pure data: primitive parts, furniture, objects and the anchors a recorder needs.

Frames and units: the world frame is z up, metres, with the floor top at z = 0. Every pose here is
"xyz + yaw about z" (``Pose``); ``Pose.matrix()`` gives the 4x4 homogeneous transform. Static parts
are posed in the world frame; an object's parts are posed in the object frame, whose origin is the
object's geometric centre (so an upright object resting on a surface at height ``z`` has its frame at
``z + extents[2] / 2``).

Layout 0 is the demo house (fixed geometry; ``seed`` only varies the textures). Layouts 1, 2, ... are
other rooms generated deterministically from ``(layout_id, seed)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.scenes.textured_mesh import Material

PartShape = Literal["box", "cylinder"]
BodyKind = Literal["floor", "ceiling", "wall", "table", "bin", "shelf"]

FLOOR_THICKNESS = 0.05
CEILING_THICKNESS = 0.05
WALL_THICKNESS = 0.10
TABLE_TOP_THICKNESS = 0.04
TABLE_LEG_SIZE = 0.05
BIN_WALL_THICKNESS = 0.01
SHELF_PANEL_THICKNESS = 0.02
SHELF_BACK_THICKNESS = 0.01
DOOR_HEIGHT = 2.05

# Semantic names shared with the recorder (services/demo/sim/record.py).
CAN = "cola_can"
BOX = "box"
DINING_TABLE = "dining_table"
SIDE_TABLE = "side_table"
BIN = "bin"
SHELF = "shelf"


class LayoutError(ValueError):
    """A layout id/seed that cannot be built (e.g. a negative id)."""


@dataclass(frozen=True)
class Pose:
    """A pose as translation ``xyz`` (metres) plus rotation ``yaw`` (radians) about the parent z axis."""

    xyz: tuple[float, float, float]
    yaw: float = 0.0

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform parent <- this frame."""
        return pose_matrix(self.xyz, self.yaw)


def pose_matrix(xyz: tuple[float, float, float] | np.ndarray, yaw: float) -> np.ndarray:
    """4x4 transform with rotation ``yaw`` about z and translation ``xyz`` (z up, metres)."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = xyz
    return T


@dataclass(frozen=True)
class Part:
    """A primitive solid posed in its parent frame.

    ``size`` is the full extent along the part's own x, y, z axes. A cylinder's axis is its z axis,
    so its radius is ``size[0] / 2`` (``size[0] == size[1]``) and its height ``size[2]``.
    ``hidden_faces`` names box faces that are never seen (``"+x"``, ``"-z"``, ...): meshes and
    splats skip them, the collision shape keeps them.
    """

    shape: PartShape
    size: tuple[float, float, float]
    pose: Pose
    hidden_faces: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if min(self.size) <= 0:
            raise LayoutError(f"part size must be positive, got {self.size}")
        if self.shape == "cylinder" and not math.isclose(self.size[0], self.size[1]):
            raise LayoutError(f"a cylinder needs size[0] == size[1] (the diameter), got {self.size}")

    @property
    def radius(self) -> float:
        return self.size[0] / 2.0

    @property
    def half_extents(self) -> np.ndarray:
        return np.asarray(self.size, dtype=float) / 2.0

    def footprint(self, T_world_parent: np.ndarray | None = None) -> np.ndarray:
        """(4, 2) xy corners (counter-clockwise) of the part's bounding rectangle in the world frame.

        ``T_world_parent`` poses the parent frame (identity for static parts). A cylinder's footprint is
        its bounding square, which is conservative for overlap tests.
        """
        T = self.pose.matrix() if T_world_parent is None else T_world_parent @ self.pose.matrix()
        hx, hy, _ = self.half_extents
        local = np.array([[-hx, -hy, 0, 1], [hx, -hy, 0, 1], [hx, hy, 0, 1], [-hx, hy, 0, 1]])
        return (local @ T.T)[:, :2]

    def z_range(self, T_world_parent: np.ndarray | None = None) -> tuple[float, float]:
        """(bottom, top) world z of an upright part (parent frames are yaw-only)."""
        z0 = self.pose.xyz[2] + (0.0 if T_world_parent is None else float(T_world_parent[2, 3]))
        return z0 - self.size[2] / 2.0, z0 + self.size[2] / 2.0


@dataclass(frozen=True)
class StaticBody:
    """A fixed body (floor, wall, table, bin, shelf): parts in the world frame, one material."""

    name: str
    kind: BodyKind
    parts: tuple[Part, ...]
    material: Material


@dataclass(frozen=True)
class Surface:
    """A horizontal rectangular support surface: top height ``z``, centre ``center`` (world xy), full
    ``size`` along its own x/y axes, rotated by ``yaw`` about world z."""

    name: str
    z: float
    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0

    def polygon(self, inset: float = 0.0) -> np.ndarray:
        """(4, 2) world xy corners, counter-clockwise, shrunk by ``inset`` metres on every side."""
        return rect_corners(self.center, (self.size[0] - 2 * inset, self.size[1] - 2 * inset), self.yaw)

    def contains(self, xy: np.ndarray, inset: float = 0.0) -> np.ndarray:
        """Whether world xy points (..., 2) lie on the surface, at least ``inset`` from its edges."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        d = np.asarray(xy, dtype=float) - np.asarray(self.center)
        lx = d[..., 0] * c + d[..., 1] * s
        ly = -d[..., 0] * s + d[..., 1] * c
        return (np.abs(lx) <= self.size[0] / 2 - inset) & (np.abs(ly) <= self.size[1] / 2 - inset)


@dataclass(frozen=True)
class Bin:
    """An open-top bin: world xy centre, rim height, inner (opening) size, inner floor height, yaw."""

    name: str
    center: tuple[float, float]
    rim_z: float
    inner_size: tuple[float, float]
    floor_z: float
    yaw: float = 0.0

    def opening(self) -> Surface:
        """The opening as a surface at rim height (world frame)."""
        return Surface(self.name, self.rim_z, self.center, self.inner_size, self.yaw)


@dataclass(frozen=True)
class Shelf:
    """A shelf unit: world xy centre, outer size (width, depth, height), yaw (front faces the shelf's
    local -y), and the usable boards as support surfaces (top of each board, bottom to top)."""

    name: str
    center: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float
    boards: tuple[Surface, ...]


@dataclass(frozen=True)
class ObjectSpec:
    """A movable rigid object.

    ``parts`` are in the object frame (origin at the geometric centre, z up when upright);
    ``pose`` is its initial pose in the world frame (``T_world_obj``). ``extents`` is the full
    axis-aligned size in the object frame. ``symmetric`` marks objects whose yaw is unobservable
    (a can). ``support`` names the surface it initially rests on.
    """

    name: str
    symmetric: bool
    parts: tuple[Part, ...]
    material: Material
    pose: Pose
    mass: float
    extents: tuple[float, float, float]
    support: str
    friction: float = 0.9

    @property
    def T_world_obj(self) -> np.ndarray:
        """Initial 4x4 pose of the object frame in the world frame."""
        return self.pose.matrix()

    @property
    def bottom_z(self) -> float:
        """World z of the object's lowest point at its initial (upright) pose."""
        return self.pose.xyz[2] - self.extents[2] / 2.0


@dataclass(frozen=True)
class WorldLayout:
    """One simulated room: static bodies, movable objects and semantic anchors, world frame (z up, m).

    ``room_bounds`` is the inner floor rectangle ``(xmin, ymin, xmax, ymax)`` between the outer walls.
    ``robot_start`` is the robot base pose ``(x, y, yaw)`` on the floor.
    """

    layout_id: int
    seed: int
    name: str
    room_bounds: tuple[float, float, float, float]
    wall_height: float
    static: tuple[StaticBody, ...]
    tables: dict[str, Surface]
    bin: Bin
    shelf: Shelf
    objects: dict[str, ObjectSpec]
    robot_start: tuple[float, float, float]

    def static_body(self, name: str) -> StaticBody:
        for body in self.static:
            if body.name == name:
                return body
        raise KeyError(
            f"layout {self.layout_id} has no static body {name!r}; have {[b.name for b in self.static]}"
        )

    def materials(self) -> list[Material]:
        """Every material used by static bodies and objects, in first-use order, without duplicates."""
        seen: dict[str, Material] = {}
        for m in [b.material for b in self.static] + [o.material for o in self.objects.values()]:
            seen.setdefault(m.key, m)
        return list(seen.values())

    def support_surfaces(self) -> dict[str, Surface]:
        """Tables by name and shelf boards (``shelf/0`` ... bottom to top; the last is the shelf's top)."""
        return {**self.tables, **{board.name: board for board in self.shelf.boards}}


# ---------------------------------------------------------------------------------------------------
# Geometry helpers (pure, used by the generator and its tests).


def rect_corners(
    center: tuple[float, float] | np.ndarray, size: tuple[float, float], yaw: float
) -> np.ndarray:
    """(4, 2) counter-clockwise corners of a rectangle with full ``size`` rotated by ``yaw`` (world xy)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hx, hy = size[0] / 2.0, size[1] / 2.0
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center, dtype=float)


def convex_overlap_depth(a: np.ndarray, b: np.ndarray) -> float:
    """Penetration depth of two convex polygons (N, 2) and (M, 2): the smallest overlap of their
    projections over all edge normals (separating axis theorem); <= 0 means they are apart or touch."""
    depth = math.inf
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        pa, pb = a @ normals.T, b @ normals.T
        overlap = np.minimum(pa.max(0), pb.max(0)) - np.maximum(pa.min(0), pb.min(0))
        depth = min(depth, float(overlap.min()))
    return depth


def _free(candidate: np.ndarray, placed: list[np.ndarray], clearance: float) -> bool:
    """Whether a footprint stays ``clearance`` metres away from every placed footprint (conservative)."""
    grown = _grow(candidate, clearance)
    return all(convex_overlap_depth(grown, other) <= 0.0 for other in placed)


def _grow(poly: np.ndarray, margin: float) -> np.ndarray:
    """A rectangle's corners pushed outward by ``margin`` along both of its edge directions."""
    centre = poly.mean(axis=0)
    ex = poly[1] - poly[0]
    ey = poly[3] - poly[0]
    ux, uy = ex / np.linalg.norm(ex), ey / np.linalg.norm(ey)
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    half = np.array([np.linalg.norm(ex), np.linalg.norm(ey)]) / 2 + margin
    return centre + (signs[:, :1] * half[0]) * ux + (signs[:, 1:] * half[1]) * uy


# ---------------------------------------------------------------------------------------------------
# Builders: furniture and room shells as parts.


def _box(
    size: tuple[float, float, float], xyz: tuple[float, float, float], yaw: float = 0.0, hidden: str = ""
) -> Part:
    return Part("box", size, Pose(xyz, yaw), frozenset(hidden.split()) if hidden else frozenset())


def _local_to_world(center: tuple[float, float], yaw: float, lx: float, ly: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return center[0] + c * lx - s * ly, center[1] + s * lx + c * ly


def make_table(
    name: str,
    center: tuple[float, float],
    size: tuple[float, float],
    height: float,
    yaw: float,
    material: Material,
) -> tuple[StaticBody, Surface]:
    """A four-legged table with its top surface at ``height`` (world frame)."""
    top_z = height - TABLE_TOP_THICKNESS / 2
    parts = [_box((size[0], size[1], TABLE_TOP_THICKNESS), (*center, top_z), yaw)]
    leg_h = height - TABLE_TOP_THICKNESS
    inset = 0.06 + TABLE_LEG_SIZE / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = _local_to_world(center, yaw, sx * (size[0] / 2 - inset), sy * (size[1] / 2 - inset))
            parts.append(
                _box((TABLE_LEG_SIZE, TABLE_LEG_SIZE, leg_h), (x, y, leg_h / 2), yaw, hidden="+z -z")
            )
    body = StaticBody(name, "table", tuple(parts), material)
    return body, Surface(name, height, center, size, yaw)


def make_bin(
    name: str,
    center: tuple[float, float],
    inner: tuple[float, float],
    rim_z: float,
    yaw: float,
    material: Material,
) -> tuple[StaticBody, Bin]:
    """An open-top rectangular bin: walls of ``BIN_WALL_THICKNESS`` around ``inner``, and a floor plate."""
    t = BIN_WALL_THICKNESS
    ox = inner[0] + 2 * t
    parts = [_box((inner[0], inner[1], t), (*center, t / 2), yaw, hidden="-z")]
    for sy in (-1, 1):
        x, y = _local_to_world(center, yaw, 0.0, sy * (inner[1] / 2 + t / 2))
        parts.append(_box((ox, t, rim_z), (x, y, rim_z / 2), yaw, hidden="-z"))
    for sx in (-1, 1):
        x, y = _local_to_world(center, yaw, sx * (inner[0] / 2 + t / 2), 0.0)
        parts.append(_box((t, inner[1], rim_z), (x, y, rim_z / 2), yaw, hidden="-z"))
    return StaticBody(name, "bin", tuple(parts), material), Bin(name, center, rim_z, inner, t, yaw)


def make_shelf(
    name: str,
    center: tuple[float, float],
    size: tuple[float, float, float],
    yaw: float,
    board_tops: tuple[float, ...],
    material: Material,
) -> tuple[StaticBody, Shelf]:
    """An open shelf unit (two side panels, a back panel, boards; the top panel is the last board).

    The front is the local -y side. ``board_tops`` are the world z of the board tops, bottom to top.
    """
    w, d, h = size
    t, tb = SHELF_PANEL_THICKNESS, SHELF_BACK_THICKNESS
    parts = []
    for sx in (-1, 1):
        x, y = _local_to_world(center, yaw, sx * (w / 2 - t / 2), 0.0)
        parts.append(_box((t, d, h), (x, y, h / 2), yaw, hidden="-z"))
    x, y = _local_to_world(center, yaw, 0.0, d / 2 - tb / 2)
    parts.append(_box((w - 2 * t, tb, h), (x, y, h / 2), yaw, hidden="-z"))
    bw, bd = w - 2 * t, d - tb
    bx, by = _local_to_world(center, yaw, 0.0, -tb / 2)
    boards = []
    for i, z_top in enumerate(board_tops):
        parts.append(_box((bw, bd, t), (bx, by, z_top - t / 2), yaw))
        boards.append(Surface(f"{name}/{i}", z_top, (bx, by), (bw, bd), yaw))
    body = StaticBody(name, "shelf", tuple(parts), material)
    return body, Shelf(name, center, size, yaw, tuple(boards))


def make_room_shell(
    bounds: tuple[float, float, float, float],
    wall_height: float,
    floor_material: Material,
    wall_material: Material,
) -> list[StaticBody]:
    """Floor slab (top at z = 0), four outer walls enclosing ``bounds`` and a ceiling slab resting on
    them (so upward-looking cameras see a room, not the void); the north/south walls run over the
    corners so that no two walls overlap."""
    xmin, ymin, xmax, ymax = bounds
    t = WALL_THICKNESS
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    lx, ly = xmax - xmin, ymax - ymin
    h = wall_height
    floor = StaticBody(
        "floor",
        "floor",
        (_box((lx, ly, FLOOR_THICKNESS), (cx, cy, -FLOOR_THICKNESS / 2), hidden="-z +x -x +y -y"),),
        floor_material,
    )
    walls = [
        StaticBody(
            "wall_south",
            "wall",
            (_box((lx + 2 * t, t, h), (cx, ymin - t / 2, h / 2), hidden="-y -z"),),
            wall_material,
        ),
        StaticBody(
            "wall_north",
            "wall",
            (_box((lx + 2 * t, t, h), (cx, ymax + t / 2, h / 2), hidden="+y -z"),),
            wall_material,
        ),
        StaticBody(
            "wall_west", "wall", (_box((t, ly, h), (xmin - t / 2, cy, h / 2), hidden="-x -z"),), wall_material
        ),
        StaticBody(
            "wall_east", "wall", (_box((t, ly, h), (xmax + t / 2, cy, h / 2), hidden="+x -z"),), wall_material
        ),
    ]
    ceiling = StaticBody(
        "ceiling",
        "ceiling",
        (_box((lx, ly, CEILING_THICKNESS), (cx, cy, h + CEILING_THICKNESS / 2), hidden="+z +x -x +y -y"),),
        Material("plaster", 9),
    )
    return [floor, *walls, ceiling]


def make_partition(
    x: float, ymin: float, ymax: float, door: tuple[float, float], wall_height: float, material: Material
) -> StaticBody:
    """An interior wall along y at ``x`` from ``ymin`` to ``ymax`` with a doorway ``door = (y0, y1)``
    (floor to ``DOOR_HEIGHT``) and a lintel above it."""
    t, h = WALL_THICKNESS, wall_height
    y0, y1 = door
    parts = [
        _box((t, y0 - ymin, h), (x, (ymin + y0) / 2, h / 2), hidden="-z"),
        _box((t, ymax - y1, h), (x, (y1 + ymax) / 2, h / 2), hidden="-z"),
        _box((t, y1 - y0, h - DOOR_HEIGHT), (x, (y0 + y1) / 2, (DOOR_HEIGHT + h) / 2)),
    ]
    return StaticBody("partition", "wall", tuple(parts), material)


def make_can(name: str, xy: tuple[float, float], support_z: float, support: str, variant: int) -> ObjectSpec:
    """A 330 ml cola can: cylinder r 0.033 m, h 0.122 m, upright on a surface at ``support_z``."""
    r, h = 0.033, 0.122
    return ObjectSpec(
        name=name,
        symmetric=True,
        parts=(Part("cylinder", (2 * r, 2 * r, h), Pose((0.0, 0.0, 0.0))),),
        material=Material("cola_label", variant),
        pose=Pose((xy[0], xy[1], support_z + h / 2), 0.0),
        mass=0.37,
        extents=(2 * r, 2 * r, h),
        support=support,
    )


def make_box(
    name: str, xy: tuple[float, float], yaw: float, support_z: float, support: str, variant: int
) -> ObjectSpec:
    """A 0.30 x 0.22 x 0.15 m cardboard box (every face printed differently) resting on a surface."""
    size = (0.30, 0.22, 0.15)
    return ObjectSpec(
        name=name,
        symmetric=False,
        parts=(Part("box", size, Pose((0.0, 0.0, 0.0))),),
        material=Material("cardboard", variant),
        pose=Pose((xy[0], xy[1], support_z + size[2] / 2), yaw),
        mass=0.6,
        extents=size,
        support=support,
    )


# ---------------------------------------------------------------------------------------------------
# Layouts.


def house_layout(layout_id: int, seed: int = 0) -> WorldLayout:
    """Build layout ``layout_id`` (0 = the demo house) deterministically from ``(layout_id, seed)``.

    All coordinates are in the world frame (z up, metres, floor top at z = 0).
    """
    if layout_id < 0:
        raise LayoutError(f"layout_id must be >= 0, got {layout_id}")
    if seed < 0:
        raise LayoutError(f"seed must be >= 0, got {seed}")
    if layout_id == 0:
        return _demo_house(seed)
    return _generated_room(layout_id, seed)


def _demo_house(seed: int) -> WorldLayout:
    """The demo house: 8 x 6 m, a partition with a doorway at x = 1.6, dining and side tables ~3.6 m
    apart, a bin ~2.2 m from the can, a shelf on the north wall; the robot starts 1.8 m south of the
    dining table, facing it (+y)."""
    v = seed
    bounds = (-4.0, -3.0, 4.0, 3.0)
    wall_h = 2.5
    static = make_room_shell(bounds, wall_h, Material("wood_floor", v), Material("plaster", v))
    static.append(make_partition(1.6, bounds[1], bounds[3], (-2.3, -1.3), wall_h, Material("wallpaper", v)))
    dining, dining_top = make_table(
        DINING_TABLE, (-1.0, 1.6), (1.2, 0.8), 0.74, 0.0, Material("table_wood", v)
    )
    side, side_top = make_table(
        SIDE_TABLE, (-2.9, -1.5), (0.8, 0.5), 0.62, math.pi / 2, Material("table_wood", v + 1)
    )
    bin_body, bin_ = make_bin(BIN, (1.0, 0.2), (0.35, 0.35), 0.45, 0.0, Material("metal_bin", v))
    shelf_body, shelf = make_shelf(
        SHELF, (0.8, 2.8), (0.9, 0.35, 1.6), 0.0, (0.07, 0.47, 0.87, 1.27, 1.60), Material("shelf", v)
    )
    static += [dining, side, bin_body, shelf_body]
    can = make_can(CAN, (-0.85, 1.32), dining_top.z, DINING_TABLE, v)
    box = make_box(BOX, (-2.82, -1.5), math.pi / 2, side_top.z, SIDE_TABLE, v)
    return WorldLayout(
        layout_id=0,
        seed=seed,
        name="demo_house",
        room_bounds=bounds,
        wall_height=wall_h,
        static=tuple(static),
        tables={DINING_TABLE: dining_top, SIDE_TABLE: side_top},
        bin=bin_,
        shelf=shelf,
        objects={CAN: can, BOX: box},
        robot_start=(-1.0, -0.6, math.pi / 2),
    )


_CLEARANCE = 0.8  # free floor kept around furniture so the robot base (r 0.28 m) and its arms fit


def _generated_room(layout_id: int, seed: int) -> WorldLayout:
    for attempt in range(100):
        rng = np.random.default_rng([layout_id, seed, attempt])
        layout = _try_room(rng, layout_id, seed)
        if layout is not None:
            return layout
    raise LayoutError(f"could not place furniture for layout {layout_id} seed {seed}")  # pragma: no cover


def _try_room(rng: np.random.Generator, layout_id: int, seed: int) -> WorldLayout | None:
    """One attempt at a random room; None when the furniture does not fit."""
    lx, ly = round(float(rng.uniform(5.0, 9.0)), 2), round(float(rng.uniform(4.2, 6.5)), 2)
    wall_h = round(float(rng.uniform(2.4, 2.9)), 2)
    bounds = (-lx / 2, -ly / 2, lx / 2, ly / 2)

    def variant() -> int:
        return int(rng.integers(0, 1000))

    floor_tex = str(rng.choice(["wood_floor", "tile_floor"]))
    wall_tex, part_tex = ("plaster", "wallpaper") if rng.random() < 0.5 else ("wallpaper", "plaster")
    static = make_room_shell(bounds, wall_h, Material(floor_tex, variant()), Material(wall_tex, variant()))

    # Obstacles the furniture must keep clear of: footprints of walls (and the doorway's approach).
    t = WALL_THICKNESS
    blocked = [
        rect_corners((0.0, bounds[1] - t / 2), (lx + 2 * t, t), 0.0),
        rect_corners((0.0, bounds[3] + t / 2), (lx + 2 * t, t), 0.0),
        rect_corners((bounds[0] - t / 2, 0.0), (t, ly), 0.0),
        rect_corners((bounds[2] + t / 2, 0.0), (t, ly), 0.0),
    ]
    area = bounds
    if lx >= 6.0 and rng.random() < 0.7:
        xp = round(bounds[0] + lx * float(rng.uniform(0.62, 0.75)), 2)
        dy = round(float(rng.uniform(bounds[1] + 0.7, bounds[3] - 1.7)), 2)
        door = (dy, dy + 1.0)
        static.append(make_partition(xp, bounds[1], bounds[3], door, wall_h, Material(part_tex, variant())))
        blocked.append(rect_corners((xp, 0.0), (t, ly), 0.0))
        blocked.append(rect_corners((xp - 0.6, dy + 0.5), (1.2, 1.0), 0.0))  # keep the doorway reachable
        area = (bounds[0], bounds[1], xp - t / 2, bounds[3])

    placed: list[np.ndarray] = []

    def sample_free(size: tuple[float, float], yaw: float, min_wall: float) -> tuple[float, float] | None:
        half = np.abs(rect_corners((0.0, 0.0), size, yaw)).max(axis=0)
        for _ in range(300):
            c = (
                float(rng.uniform(area[0] + half[0] + min_wall, area[2] - half[0] - min_wall)),
                float(rng.uniform(area[1] + half[1] + min_wall, area[3] - half[1] - min_wall)),
            )
            fp = rect_corners(c, size, yaw)
            if _free(fp, placed, _CLEARANCE) and _free(fp, blocked, min_wall):
                return c
        return None

    # Shelf against a random outer wall of the main area, front facing into the room.
    sw, sd, sh = float(rng.uniform(0.7, 1.1)), float(rng.uniform(0.3, 0.4)), float(rng.uniform(1.4, 1.9))
    wall = int(rng.integers(0, 3))  # 0 north, 1 south, 2 west
    yaw_s = (0.0, math.pi, -math.pi / 2)[wall]
    along = float(rng.uniform(area[0] + sw / 2 + 0.3, area[2] - sw / 2 - 0.3))
    across = float(rng.uniform(area[1] + sw / 2 + 0.3, area[3] - sw / 2 - 0.3))
    gap = 0.02 + sd / 2
    shelf_c = [(along, area[3] - gap), (along, area[1] + gap), (area[0] + gap, across)][wall]
    n_boards = int(sh // 0.4)
    tops = tuple(round(0.07 + i * (sh - 0.07) / n_boards, 3) for i in range(n_boards + 1))
    shelf_fp = rect_corners(shelf_c, (sw, sd), yaw_s)
    if not _free(shelf_fp, blocked[4:], _CLEARANCE):
        return None
    shelf_body, shelf = make_shelf(
        SHELF, shelf_c, (sw, sd, tops[-1]), yaw_s, tops, Material("shelf", variant())
    )
    placed.append(shelf_fp)

    def yaw_jitter() -> float:
        return float(rng.choice([0.0, math.pi / 2])) + float(rng.uniform(-0.25, 0.25))

    a_size = (round(float(rng.uniform(1.0, 1.6)), 2), round(float(rng.uniform(0.7, 0.9)), 2))
    a_h, a_yaw = round(float(rng.uniform(0.70, 0.78)), 3), yaw_jitter()
    a_c = sample_free(a_size, a_yaw, 0.7)
    if a_c is None:
        return None
    dining, dining_top = make_table(DINING_TABLE, a_c, a_size, a_h, a_yaw, Material("table_wood", variant()))
    placed.append(rect_corners(a_c, a_size, a_yaw))

    b_size = (round(float(rng.uniform(0.6, 0.9)), 2), round(float(rng.uniform(0.45, 0.6)), 2))
    b_h, b_yaw = round(float(rng.uniform(0.55, 0.66)), 3), yaw_jitter()
    b_c = sample_free(b_size, b_yaw, 0.7)
    if b_c is None or not 2.0 <= math.dist(a_c, b_c) <= 5.0:
        return None
    side, side_top = make_table(SIDE_TABLE, b_c, b_size, b_h, b_yaw, Material("table_wood", variant()))
    placed.append(rect_corners(b_c, b_size, b_yaw))

    inner = round(float(rng.uniform(0.3, 0.4)), 3)
    rim = round(float(rng.uniform(0.4, 0.5)), 3)
    bin_yaw = float(rng.uniform(-math.pi, math.pi))
    bin_c = sample_free((inner + 0.02, inner + 0.02), bin_yaw, 0.5)
    if bin_c is None or not 1.5 <= math.dist(a_c, bin_c) <= 3.5:
        return None
    bin_body, bin_ = make_bin(BIN, bin_c, (inner, inner), rim, bin_yaw, Material("metal_bin", variant()))
    placed.append(rect_corners(bin_c, (inner + 0.02, inner + 0.02), bin_yaw))

    # Robot start: free floor 1.5-2.5 m from the dining table, facing it.
    start = None
    for _ in range(400):
        p = (
            float(rng.uniform(area[0] + 0.8, area[2] - 0.8)),
            float(rng.uniform(area[1] + 0.8, area[3] - 0.8)),
        )
        base = rect_corners(p, (0.56, 0.56), 0.0)  # the base disc's bounding square
        if 1.5 <= math.dist(p, a_c) <= 2.5 and _free(base, placed + blocked, 0.7):
            start = (p[0], p[1], math.atan2(a_c[1] - p[1], a_c[0] - p[0]))
            break
    if start is None:
        return None

    # The can near the dining-table edge closest to the robot; the box on the side table.
    c, s = math.cos(a_yaw), math.sin(a_yaw)
    d = np.array(start[:2]) - np.array(a_c)
    local = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])
    half = np.array(a_size) / 2 - 0.12
    scale = float(np.min(half / np.maximum(np.abs(local), 1e-9)))
    can_local = np.clip(local * scale, -half, half)
    can_local[np.argmin(half / np.maximum(np.abs(local), 1e-9)) ^ 1] += float(rng.uniform(-0.1, 0.1))
    can_local = np.clip(can_local, -half, half)
    can_xy = _local_to_world(a_c, a_yaw, float(can_local[0]), float(can_local[1]))
    can = make_can(CAN, can_xy, a_h, DINING_TABLE, variant())
    box_xy = _local_to_world(b_c, b_yaw, float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05)))
    box = make_box(BOX, box_xy, b_yaw + float(rng.choice([0.0, math.pi / 2])), b_h, SIDE_TABLE, variant())
    if not side_top.contains(_box_corners(box), inset=0.02).all():
        return None

    static += [dining, side, bin_body, shelf_body]
    return WorldLayout(
        layout_id=layout_id,
        seed=seed,
        name=f"room_{layout_id}_{seed}",
        room_bounds=bounds,
        wall_height=wall_h,
        static=tuple(static),
        tables={DINING_TABLE: dining_top, SIDE_TABLE: side_top},
        bin=bin_,
        shelf=shelf,
        objects={CAN: can, BOX: box},
        robot_start=start,
    )


def _box_corners(obj: ObjectSpec) -> np.ndarray:
    return rect_corners(obj.pose.xyz[:2], obj.extents[:2], obj.pose.yaw)
