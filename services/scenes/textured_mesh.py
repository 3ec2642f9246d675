"""Textured triangle meshes as files: :class:`TexturedMesh` (one material's triangles with uv and normals),
its :class:`Material`, and :func:`write_obj` (Wavefront OBJ + MTL). The simulator builds its houses from
them; the foreground renderer writes reconstructed objects with them.

Frames: vertices and normals in the mesh's own frame (world for static bodies, object frame for objects);
uv in [0, 1], OpenGL convention (v up).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Material:
    """A procedural texture (``textures.TEXTURE_SPECS`` key) and its variant (palette/noise seed)."""

    texture: str
    variant: int = 0

    @property
    def key(self) -> str:
        """File-name-safe identifier, e.g. ``"plaster_3"``."""
        return f"{self.texture}_{self.variant}"


@dataclass(frozen=True)
class TexturedMesh:
    """Triangles with per-vertex texture coordinates and normals, all of one material.

    ``vertices`` (N, 3) and ``normals`` (N, 3) are in the mesh's frame (world for static bodies,
    object frame for objects); ``uv`` (N, 2) is in [0, 1], OpenGL convention (v up).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    material: Material

    def area(self) -> float:
        v = self.vertices[self.faces]
        return float(0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum())


def write_obj(mesh: TexturedMesh, path: Path, texture_file: Path) -> Path:
    """Write ``mesh`` as ``path`` (.obj) plus ``path.with_suffix('.mtl')`` with one material whose
    ``map_Kd`` points at ``texture_file`` (stored relative to the OBJ's folder when possible)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mtl = path.with_suffix(".mtl")
    try:
        tex = Path(texture_file).resolve().relative_to(path.parent.resolve()).as_posix()
    except ValueError:
        tex = str(Path(texture_file).resolve())
    name = mesh.material.key
    mtl.write_text(
        f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0.05 0.05 0.05\nNs 10\nd 1\nillum 2\nmap_Kd {tex}\n"
    )
    f = mesh.faces + 1
    lines = [f"# wanda simulated house mesh, material {name}", f"mtllib {mtl.name}", f"o {path.stem}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in mesh.uv]
    lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in mesh.normals]
    lines.append(f"usemtl {name}")
    lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return path
