"""Textured triangle meshes of layout parts: OBJ/MTL files for pybullet, trimesh objects and arrays.

Frames: static bodies are meshed in the world frame (z up, metres); objects in their object frame
(origin at the geometric centre). Triangles wind counter-clockwise seen from outside.

Texture coordinates follow OBJ/OpenGL (v up). Metric materials (``TextureSpec.tile_m``) get UVs in
metres / tile_m projected from world coordinates, so the texel density is the same everywhere; faces
are split at tile boundaries so that every triangle's UVs lie inside [0, 1] (no wrap mode needed by
any renderer, and a scene atlas stays possible). Fitted materials wrap once around a can or give each
box face its own atlas cell. Every UV is inset by half a texel.

Each OBJ file holds one material (one ``usemtl``), because coal mis-loads OBJs with many materials;
the combined scene is also available as plain arrays (``scene_arrays``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from services.demo.sim.layout import ObjectSpec, Part, StaticBody, WorldLayout
from services.demo.sim.textures import (
    CARDBOARD_ATLAS,
    default_texture_root,
    load_texture,
    texture_dir,
    texture_spec,
)
from services.scenes.textured_mesh import Material, TexturedMesh, write_obj

CYLINDER_SEGMENTS = 48
_INSIDE_TOL = 1e-6

# Box faces: label, normal axis, sign. Order fixes the cardboard atlas cell of each face.
BOX_FACES: tuple[tuple[str, int, int], ...] = (
    ("+x", 0, 1),
    ("-x", 0, -1),
    ("+y", 1, 1),
    ("-y", 1, -1),
    ("+z", 2, 1),
    ("-z", 2, -1),
)


@dataclass(frozen=True)
class SceneArrays:
    """A whole layout as one triangle soup (world frame, z up, metres).

    ``face_material[i]`` indexes ``materials``; ``face_body[i]`` indexes ``body_names``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    face_material: np.ndarray
    face_body: np.ndarray
    materials: list[Material]
    body_names: list[str]


# ---------------------------------------------------------------------------------------------------
# Patch generation.

Chunk = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # vertices, faces, uv, normals


def _breakpoints(a: float, b: float, step_count: int = 1) -> np.ndarray:
    """Sorted params from ``a`` to ``b`` including every integer in between (tile boundaries) and
    ``step_count`` uniform steps."""
    inner = np.arange(math.floor(a) + 1, math.ceil(b))
    uniform = np.linspace(a, b, step_count + 1)
    pts = np.unique(np.concatenate([uniform, inner[(inner > a + 1e-9) & (inner < b - 1e-9)]]))
    return pts


def _inset(uv: np.ndarray, size: int) -> np.ndarray:
    """Map [0, 1] onto texel centres [0.5/size, 1 - 0.5/size]."""
    return (0.5 + uv * (size - 1)) / size


def _patch(
    us: np.ndarray,
    vs: np.ndarray,
    pos_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    normal_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    uv_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Quads on the (u, v) grid ``us`` x ``vs``, two triangles each, four own vertices each.

    With ``uv_fn`` None the params are tile units and each quad's texture coordinates are its params
    minus the tile it lies in; otherwise ``uv_fn(u, v)`` gives them directly.
    """
    ii, jj = np.meshgrid(np.arange(len(us) - 1), np.arange(len(vs) - 1), indexing="ij")
    i, j = ii.ravel(), jj.ravel()
    U = np.stack([us[i], us[i + 1], us[i + 1], us[i]], axis=1)  # (K, 4)
    V = np.stack([vs[j], vs[j], vs[j + 1], vs[j + 1]], axis=1)
    if uv_fn is None:
        fu = np.floor((us[i] + us[i + 1]) / 2)[:, None]
        fv = np.floor((vs[j] + vs[j + 1]) / 2)[:, None]
        uv = np.stack([np.clip(U - fu, 0, 1), np.clip(V - fv, 0, 1)], axis=-1)
    else:
        uv = uv_fn(U, V)
    pos, nrm = pos_fn(U, V), normal_fn(U, V)
    k = len(i)
    base = (np.arange(k) * 4)[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0)
    return pos.reshape(-1, 3), faces, uv.reshape(-1, 2), nrm.reshape(-1, 3)


def _box_face_axes(n_local: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (t1, t2) of a face with outward normal ``R @ n_local``, t1 x t2 = normal:
    on horizontal faces t1 follows the part's x axis; on vertical faces t2 is world up."""
    n_w = R @ n_local
    if abs(n_w[2]) > 0.5:
        x_w = R[:, 0]
        t1 = x_w - n_w * (x_w @ n_w)
        t1 /= np.linalg.norm(t1)
        return t1, np.cross(n_w, t1)
    t2 = np.array([0.0, 0.0, 1.0])
    t1 = np.cross(t2, n_w)
    return t1 / np.linalg.norm(t1), t2


def _affine_face(
    c: np.ndarray, t1: np.ndarray, t2: np.ndarray, su: float, sv: float, ou: float, ov: float
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Position on a planar face: ``c + (u - ou) su t1 + (v - ov) sv t2``."""

    def pos(U: np.ndarray, V: np.ndarray) -> np.ndarray:
        return c + ((U - ou) * su)[..., None] * t1 + ((V - ov) * sv)[..., None] * t2

    return pos


def _constant_normal(n: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def normal(U: np.ndarray, V: np.ndarray) -> np.ndarray:
        return np.broadcast_to(n, U.shape + (3,))

    return normal


def _atlas_cell_uv(index: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """UVs of face params in [-1, 1]^2 mapped into cell ``index`` (row-major from the top-left) of the
    cardboard atlas, with a 2 % margin."""
    ncol, nrow = CARDBOARD_ATLAS
    col, row = index % ncol, index // ncol
    margin = 0.02

    def uv(U: np.ndarray, V: np.ndarray) -> np.ndarray:
        fu = margin + (U + 1) / 2 * (1 - 2 * margin)
        fv = margin + (V + 1) / 2 * (1 - 2 * margin)
        return np.stack([(col + fu) / ncol, 1.0 - (row + 1 - fv) / nrow], axis=-1)

    return uv


def _box_chunks(part: Part, T: np.ndarray, material: Material) -> list[Chunk]:
    spec = texture_spec(material.texture)
    R, t = T[:3, :3], T[:3, 3]
    h = part.half_extents
    chunks: list[Chunk] = []
    for index, (label, axis, sign) in enumerate(BOX_FACES):
        if label in part.hidden_faces:
            continue
        n_local = np.zeros(3)
        n_local[axis] = sign
        c_w = t + R @ (n_local * h[axis])
        t1, t2 = _box_face_axes(n_local, R)
        # half sizes of the face along t1, t2 (faces are aligned with the part axes)
        a1 = float(np.abs(R.T @ t1) @ h)
        a2 = float(np.abs(R.T @ t2) @ h)
        uv_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None
        if spec.tile_m is not None:
            tile = spec.tile_m
            uc, vc = float(c_w @ t1) / tile, float(c_w @ t2) / tile
            us = _breakpoints(uc - a1 / tile, uc + a1 / tile)
            vs = _breakpoints(vc - a2 / tile, vc + a2 / tile)
            pos = _affine_face(c_w, t1, t2, tile, tile, uc, vc)
            uv_fn = None
        else:
            us, vs = np.array([-1.0, 1.0]), np.array([-1.0, 1.0])
            pos = _affine_face(c_w, t1, t2, a1, a2, 0.0, 0.0)
            uv_fn = _atlas_cell_uv(index)
        v, f, uv, nn = _patch(us, vs, pos, _constant_normal(R @ n_local), uv_fn)
        chunks.append((v, f, _inset(uv, spec.size), nn))
    return chunks


def _cylinder_chunks(part: Part, T: np.ndarray, material: Material) -> list[Chunk]:
    spec = texture_spec(material.texture)
    R, t = T[:3, :3], T[:3, 3]
    r, hh = part.radius, part.size[2] / 2
    z0 = float(t[2])

    def pos(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        local = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=-1)
        return local @ R.T + t

    def radial(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        return np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=-1) @ R.T

    chunks: list[Chunk] = []
    if spec.tile_m is not None:
        tile = spec.tile_m
        # side params: arc length and world height in tile units
        us = _breakpoints(0.0, 2 * math.pi * r / tile, CYLINDER_SEGMENTS)
        vs = _breakpoints((z0 - hh) / tile, (z0 + hh) / tile)
        v, f, uv, nn = _patch(
            us,
            vs,
            lambda U, V: pos(U * tile / r, V * tile - z0),
            lambda U, V: radial(U * tile / r, V),
            None,
        )
    else:
        us = np.linspace(0.0, 1.0, CYLINDER_SEGMENTS + 1)
        vs = np.array([0.0, 1.0])
        v, f, uv, nn = _patch(
            us,
            vs,
            lambda U, V: pos(U * 2 * math.pi, V * 2 * hh - hh),
            lambda U, V: radial(U * 2 * math.pi, V),
            lambda U, V: np.stack([U, V], axis=-1),
        )
    chunks.append((v, f, _inset(uv, spec.size), nn))

    theta = np.linspace(0.0, 2 * math.pi, CYLINDER_SEGMENTS + 1)[:-1]
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # unit circle, local xy
    for label, sign in (("+z", 1.0), ("-z", -1.0)):
        if label in part.hidden_faces:
            continue
        local = np.concatenate([[[0.0, 0.0]], ring * r], axis=0)
        verts = np.concatenate([local, np.full((len(local), 1), sign * hh)], axis=1) @ R.T + t
        k = np.arange(CYLINDER_SEGMENTS)
        fan = np.stack([np.zeros_like(k), 1 + k, 1 + (k + 1) % CYLINDER_SEGMENTS], axis=1)
        if sign < 0:
            fan = fan[:, [0, 2, 1]]
        if spec.tile_m is not None:
            xy = verts[:, :2] / spec.tile_m
            span = max(2 * r / spec.tile_m, 1e-12)
            cap_uv = (xy - np.floor(xy.min(axis=0))) if span < 1 else (xy - xy.min(axis=0)) / span
        else:  # a small patch of the silver rim band (v > 0.92 top, v < 0.06 bottom)
            v_c = 0.965 if sign > 0 else 0.025
            cap_uv = np.stack([0.5 + 0.45 * local[:, 0] / r, v_c + 0.012 * local[:, 1] / r], axis=1)
        normal = np.broadcast_to(R @ np.array([0.0, 0.0, sign]), verts.shape)
        chunks.append((verts, fan, _inset(np.clip(cap_uv, 0, 1), spec.size), normal))
    return chunks


def _inside(points: np.ndarray, part: Part, tol: float = _INSIDE_TOL) -> np.ndarray:
    """Whether world points (..., 3) lie inside or on a static part (world-posed)."""
    T = part.pose.matrix()
    local = (points - T[:3, 3]) @ T[:3, :3]
    h = part.half_extents + tol
    if part.shape == "box":
        return np.all(np.abs(local) <= h, axis=-1)
    return (np.hypot(local[..., 0], local[..., 1]) <= part.radius + tol) & (np.abs(local[..., 2]) <= h[2])


def _merge(chunks: Sequence[Chunk], material: Material) -> TexturedMesh:
    verts, faces, uvs, normals = [], [], [], []
    offset = 0
    for v, f, uv, n in chunks:
        verts.append(v)
        faces.append(f + offset)
        uvs.append(uv)
        normals.append(n)
        offset += len(v)
    if not verts:
        empty = np.zeros((0, 3))
        return TexturedMesh(empty, np.zeros((0, 3), dtype=np.int64), np.zeros((0, 2)), empty, material)
    return TexturedMesh(
        np.concatenate(verts),
        np.concatenate(faces).astype(np.int64),
        np.concatenate(uvs),
        np.concatenate(normals),
        material,
    )


def _cull(mesh: TexturedMesh, occluders: Sequence[Part]) -> TexturedMesh:
    """Drop triangles lying wholly inside or on one occluding part, then unused vertices."""
    if not occluders or len(mesh.faces) == 0:
        return mesh
    tri = mesh.vertices[mesh.faces]  # (M, 3, 3)
    hidden = np.zeros(len(mesh.faces), dtype=bool)
    for part in occluders:
        hidden |= _inside(tri, part).all(axis=1)
    faces = mesh.faces[~hidden]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return TexturedMesh(mesh.vertices[used], remap[faces], mesh.uv[used], mesh.normals[used], mesh.material)


def part_mesh(part: Part, material: Material, T_frame_parent: np.ndarray | None = None) -> TexturedMesh:
    """Textured mesh of one part, in the frame ``T_frame_parent`` maps the part's parent into (by
    default the parent frame itself: world for static parts, object frame for object parts).

    Metric UVs are computed from the output-frame coordinates.
    """
    T = part.pose.matrix() if T_frame_parent is None else T_frame_parent @ part.pose.matrix()
    chunks = _box_chunks(part, T, material) if part.shape == "box" else _cylinder_chunks(part, T, material)
    return _merge(chunks, material)


def body_mesh(body: StaticBody, layout: WorldLayout | None = None) -> TexturedMesh:
    """Textured mesh of a static body in the world frame; faces buried in other static parts of
    ``layout`` (or of the body itself) are dropped."""
    others = [p for b in (layout.static if layout is not None else (body,)) for p in b.parts]
    meshes = []
    for part in body.parts:
        occluders = [p for p in others if p is not part]
        meshes.append(_cull(part_mesh(part, body.material), occluders))
    return _merge([(m.vertices, m.faces, m.uv, m.normals) for m in meshes], body.material)


def object_textured_mesh(obj: ObjectSpec) -> TexturedMesh:
    """Textured mesh of a movable object in its object frame (origin at the geometric centre)."""
    meshes = [_cull(part_mesh(p, obj.material), [q for q in obj.parts if q is not p]) for p in obj.parts]
    return _merge([(m.vertices, m.faces, m.uv, m.normals) for m in meshes], obj.material)


# ---------------------------------------------------------------------------------------------------
# Files and trimesh objects.


@dataclass(frozen=True)
class LayoutAssets:
    """Files written for a layout: OBJ per static body / object (by name) and PNG per material key."""

    folder: Path
    static_obj: dict[str, Path]
    object_obj: dict[str, Path]
    textures: dict[str, Path]


def write_layout_assets(layout: WorldLayout, asset_dir: Path) -> LayoutAssets:
    """Write textures and one OBJ+MTL per static body (world frame) and per object (object frame)
    under ``asset_dir/layout<id>_seed<seed>/``; returns the paths."""
    folder = Path(asset_dir) / f"layout{layout.layout_id}_seed{layout.seed}"
    tex_dir = texture_dir(layout, folder / "textures")
    textures = {m.key: tex_dir / f"{m.key}.png" for m in layout.materials()}
    static_obj = {
        b.name: write_obj(body_mesh(b, layout), folder / f"{b.name}.obj", textures[b.material.key])
        for b in layout.static
    }
    object_obj = {
        o.name: write_obj(object_textured_mesh(o), folder / f"object_{o.name}.obj", textures[o.material.key])
        for o in layout.objects.values()
    }
    return LayoutAssets(folder, static_obj, object_obj, textures)


def scene_arrays(layout: WorldLayout, include_objects: bool = False) -> SceneArrays:
    """The static scene (plus, optionally, the objects at their initial poses) as one triangle soup in
    the world frame, with per-face material and body indices."""
    meshes: list[tuple[str, TexturedMesh]] = [(b.name, body_mesh(b, layout)) for b in layout.static]
    if include_objects:
        for o in layout.objects.values():
            T = o.T_world_obj
            m = object_textured_mesh(o)
            meshes.append(
                (
                    o.name,
                    TexturedMesh(
                        m.vertices @ T[:3, :3].T + T[:3, 3],
                        m.faces,
                        m.uv,
                        m.normals @ T[:3, :3].T,
                        m.material,
                    ),
                )
            )
    materials = [m for m in layout.materials() if m.key in {mesh.material.key for _, mesh in meshes}]
    mat_index = {m.key: i for i, m in enumerate(materials)}
    verts, faces, uvs, normals, fmat, fbody = [], [], [], [], [], []
    offset = 0
    for bi, (_, m) in enumerate(meshes):
        verts.append(m.vertices)
        faces.append(m.faces + offset)
        uvs.append(m.uv)
        normals.append(m.normals)
        fmat.append(np.full(len(m.faces), mat_index[m.material.key]))
        fbody.append(np.full(len(m.faces), bi))
        offset += len(m.vertices)
    return SceneArrays(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int64),
        uv=np.concatenate(uvs),
        normals=np.concatenate(normals),
        face_material=np.concatenate(fmat).astype(np.int64),
        face_body=np.concatenate(fbody).astype(np.int64),
        materials=materials,
        body_names=[name for name, _ in meshes],
    )


def _trimesh_textured(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, normals: np.ndarray, image: Image.Image
) -> trimesh.Trimesh:
    material = trimesh.visual.material.SimpleMaterial(image=image, diffuse=[255, 255, 255, 255])
    visual = trimesh.visual.TextureVisuals(uv=uv, image=image, material=material)
    return trimesh.Trimesh(
        vertices=vertices, faces=faces, vertex_normals=normals, visual=visual, process=False
    )


def layout_scene_mesh(
    layout: WorldLayout,
    include_objects: bool = False,
    texture_root: Path | None = None,
    atlas_scale: float = 0.5,
) -> trimesh.Trimesh:
    """The static scene (optionally with objects at their initial poses) as one textured trimesh in
    the world frame (z up, metres).

    All textures used are packed into one atlas image, each resized by ``atlas_scale`` (so metric
    surfaces keep one texel density, ~3.9 mm at the default 0.5). ``mesh.metadata`` holds
    ``face_material`` / ``materials`` (keys) and ``face_body`` / ``body_names``.
    """
    arrays = scene_arrays(layout, include_objects)
    root = texture_dir(layout, texture_root)
    sizes = [max(1, round(texture_spec(m.texture).size * atlas_scale)) for m in arrays.materials]
    cell = max(sizes)
    ncol = math.ceil(math.sqrt(len(sizes)))
    nrow = math.ceil(len(sizes) / ncol)
    width, height = ncol * cell, nrow * cell
    atlas = Image.new("RGB", (width, height))
    origin = np.zeros((len(sizes), 2))  # top-left pixel of each texture in the atlas
    for i, (m, size) in enumerate(zip(arrays.materials, sizes, strict=True)):
        img = Image.fromarray(load_texture(root, m)).resize((size, size), Image.Resampling.BILINEAR)
        origin[i] = ((i % ncol) * cell, (i // ncol) * cell)
        atlas.paste(img, (int(origin[i, 0]), int(origin[i, 1])))
    vert_mat = np.zeros(len(arrays.vertices), dtype=np.int64)
    vert_mat[arrays.faces.ravel()] = np.repeat(arrays.face_material, 3)
    px = np.asarray(sizes, dtype=float)[vert_mat]
    uv = np.stack(
        [
            (origin[vert_mat, 0] + arrays.uv[:, 0] * px) / width,
            1.0 - (origin[vert_mat, 1] + (1.0 - arrays.uv[:, 1]) * px) / height,
        ],
        axis=1,
    )
    mesh = _trimesh_textured(arrays.vertices, arrays.faces, uv, arrays.normals, atlas)
    mesh.metadata.update(
        face_material=arrays.face_material,
        materials=[m.key for m in arrays.materials],
        face_body=arrays.face_body,
        body_names=arrays.body_names,
    )
    return mesh


def object_mesh(obj: ObjectSpec, texture_root: Path | None = None) -> trimesh.Trimesh:
    """The object's textured trimesh in its object frame (ground truth for object reconstruction)."""
    m = object_textured_mesh(obj)
    root = Path(texture_root) if texture_root is not None else default_texture_root()
    image = Image.fromarray(load_texture(root, m.material))
    return _trimesh_textured(m.vertices, m.faces, m.uv, m.normals, image)
