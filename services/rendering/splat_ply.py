"""3D Gaussian Splatting PLY files (the layout of the reference 3DGS implementation), numpy only.

A splat file is a binary little-endian PLY with one ``vertex`` element whose float32 properties are,
in order: x, y, z, nx, ny, nz, f_dc_0..2, f_rest_0..44, opacity, scale_0..2, rot_0..3.
``f_dc`` holds degree-0 spherical-harmonic colour, ``rgb = 0.5 + SH_C0 * f_dc``; ``opacity`` is a
logit; ``scale_*`` are natural logs of the per-axis standard deviations (metres) in the Gaussian's
own frame; ``rot_*`` is its orientation as a quaternion (w, x, y, z), world <- Gaussian.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.rendering.sh import SH_C0

N_REST = 45  # degree-3 SH: 15 coefficients x 3 colour channels

SPLAT_PROPERTIES: tuple[str, ...] = (
    ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    + tuple(f"f_rest_{i}" for i in range(N_REST))
    + ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


class PlyError(ValueError):
    """A PLY file this reader cannot parse (not binary, list properties, truncated, ...)."""


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients of colours ``rgb`` in [0, 1]."""
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh_dc_to_rgb(f_dc: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] (unclipped) of degree-0 SH coefficients."""
    return 0.5 + SH_C0 * np.asarray(f_dc, dtype=np.float64)


def write_splats_ply(
    path: Path,
    xyz: np.ndarray,
    normals: np.ndarray,
    rgb: np.ndarray,
    opacity: np.ndarray,
    scales: np.ndarray,
    quat_wxyz: np.ndarray,
    extra: dict[str, np.ndarray] | None = None,
) -> int:
    """Write Gaussians as a 3DGS PLY: positions/normals (N, 3) in the world frame, colours (N, 3) in
    [0, 1], opacity (N,) in (0, 1), standard deviations ``scales`` (N, 3) in metres, rotations (N, 4)
    as (w, x, y, z). Stores logit opacity and log scales as 3DGS does; ``extra`` per-Gaussian values
    (e.g. ``provenance``) follow the 3DGS properties; returns N."""
    props: dict[str, np.ndarray] = dict(extra or {})
    for i, axis in enumerate("xyz"):
        props[axis] = xyz[:, i]
        props[f"n{axis}"] = normals[:, i]
    f_dc = rgb_to_sh_dc(rgb)
    for i in range(3):
        props[f"f_dc_{i}"] = f_dc[:, i]
        props[f"scale_{i}"] = np.log(scales[:, i])
    op = np.clip(np.asarray(opacity, dtype=np.float64), 1e-6, 1 - 1e-6)
    props["opacity"] = np.log(op / (1.0 - op))
    for i in range(4):
        props[f"rot_{i}"] = quat_wxyz[:, i]
    return write_splat_properties(path, props)


def write_splat_properties(path: Path, props: dict[str, np.ndarray]) -> int:
    """Write a splat property dict in the layout :func:`read_splats_ply` returns (raw 3DGS values:
    ``f_dc``/``f_rest`` SH, logit opacity, log scales, wxyz) as a 3DGS PLY with every property of
    :data:`SPLAT_PROPERTIES`; missing normals and ``f_rest`` are written as 0. Other properties (e.g.
    ``provenance``) follow them as float32, so 3DGS readers that look properties up by name ignore them.
    Returns N."""
    n = len(props["x"])
    names = SPLAT_PROPERTIES + tuple(sorted(k for k in props if k not in SPLAT_PROPERTIES))
    data = np.zeros(n, dtype=np.dtype([(name, "<f4") for name in names]))
    for name in names:
        if name in props:
            data[name] = props[name]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment wanda splats",
        f"element vertex {n}",
    ]
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
    return n


def read_ply_elements(path: Path) -> dict[str, np.ndarray]:
    """Every element of a binary PLY with scalar properties, as structured arrays by element name."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    byte_order = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if tok[1] not in ("binary_little_endian", "binary_big_endian"):
                raise PlyError(f"{path}: only binary PLY is supported, got format {tok[1]!r}")
            byte_order = "<" if tok[1] == "binary_little_endian" else ">"
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if tok[1] == "list":
                raise PlyError(f"{path}: list property {tok[-1]!r} is not supported")
            if not elements or tok[1] not in _PLY_TYPES:
                raise PlyError(f"{path}: bad property line {line!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    if byte_order is None:
        raise PlyError(f"{path}: missing format line")
    out: dict[str, np.ndarray] = {}
    offset = body_start
    for name, count, props in elements:
        dtype = np.dtype([(p, byte_order + t) for p, t in props])
        size = dtype.itemsize * count
        if offset + size > len(raw):
            raise PlyError(f"{path}: element {name!r} truncated ({len(raw) - offset} of {size} bytes)")
        out[name] = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        offset += size
    return out


def read_splats_ply(path: Path) -> dict[str, np.ndarray]:
    """The ``vertex`` properties of a splat PLY as float arrays by name (``"x"``, ``"f_dc_0"``, ...)."""
    elements = read_ply_elements(path)
    if "vertex" not in elements:
        raise PlyError(f"{path}: no 'vertex' element")
    vertex = elements["vertex"]
    assert vertex.dtype.names is not None
    return {name: np.asarray(vertex[name]) for name in vertex.dtype.names}
