"""Dense TSDF fusion of RGB-D frames and coloured mesh extraction, in numpy (no open3d).

Frames and units
----------------
* World frame: z up, metres (as everywhere in WANDA).
* Camera poses are ``T_world_cam`` (4x4, camera -> world) in the **OpenCV optical frame**:
  x right, y down, z forward.
* Intrinsics ``K`` are 3x3 pinhole matrices in pixels, OpenCV convention: pixel centres at
  integer coordinates, (0, 0) the centre of the top-left pixel, so a centred camera has
  ``cx = (W - 1) / 2`` (see :func:`services.robots.model.camera_intrinsics`). Lens distortion
  is not modelled: pass undistorted images.
* Depth is z-depth along the optical axis in metres (``HxW`` float), ``0`` or NaN = no reading.
  RGB is ``HxWx3`` uint8.

Volume
------
A dense axis-aligned grid: voxel ``(i, j, k)`` has its centre at
``bounds_min + voxel_m * (i + 0.5, j + 0.5, k + 0.5)``. Three grids are kept: ``tsdf``
(float32, truncated signed distance / ``trunc_m``, in [-1, 1], positive in free space),
``weight`` (float32, 0 = never observed) and ``colour`` (``(nx, ny, nz, 3)``, float32 by
default or float16 to halve it).

Memory is ``voxels * (4 + 4 + 3 * colour bytes)``: 20 bytes per voxel with float32 colour, 14 with
float16. An 8 x 6 x 2.6 m room at 2 cm is 15.6 M voxels (16.5 M after rounding up to whole blocks):
331 MB with float32 colour, 232 MB with float16. :class:`TSDFVolume` refuses more than
``max_voxels`` (default 60 M, ~1.2 GB) with a :class:`TSDFError` that says how to fix it.
Integration works on chunks of at most ``chunk_voxels`` voxels (whole ``BLOCK``^3 cubes that pass
a frustum test), so its scratch memory is bounded (~60 bytes per chunk voxel, ~16 MB at the default
262 k; larger chunks were slower). Grid dimensions are rounded up to whole blocks (multiples of 8
voxels), so ``bounds_max`` grows by up to 8 voxels.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from skimage.measure import marching_cubes

FloatArray = NDArray[np.float64]

__all__ = [
    "TSDFError",
    "TSDFVolume",
    "bounds_from_frames",
    "extract_mesh",
    "fuse_frames",
    "intrinsics_matrix",
]


BLOCK = 8  # frustum culling works on cubes of BLOCK^3 voxels
_BLOCK_OFFSETS = np.stack(np.meshgrid(*([np.arange(BLOCK)] * 3), indexing="ij"), -1).reshape(-1, 3)


class TSDFError(ValueError):
    """A volume or frame the caller asked for cannot be built or fused; the message says what to fix."""


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> FloatArray:
    """3x3 pinhole ``K`` (OpenCV convention, pixels) from ``fx, fy, cx, cy``
    (e.g. the fields of :class:`services.demo.schema.Intrinsics`)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _check_pose(T: ArrayLike, what: str = "T_world_cam") -> FloatArray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise TSDFError(f"{what} must be a finite 4x4 matrix, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise TSDFError(f"{what} must be a rigid transform (its 3x3 block is not a rotation)")
    return M


def _check_K(K: ArrayLike) -> FloatArray:
    M = np.asarray(K, dtype=np.float64)
    if M.shape != (3, 3) or M[0, 0] <= 0 or M[1, 1] <= 0 or not np.all(np.isfinite(M)):
        raise TSDFError(f"K must be a 3x3 pinhole matrix with fx, fy > 0, got {M.tolist()}")
    return M


def _valid_depth(depth: ArrayLike, max_depth_m: float) -> NDArray[np.float32]:
    """Depth as float32 metres with every invalid reading (0, NaN, inf, negative, beyond range) set to 0."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise TSDFError(f"depth must be HxW metres, got shape {d.shape}")
    ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
    return np.where(ok, d, np.float32(0.0))


def bounds_from_frames(
    frames: Iterable[tuple[ArrayLike, ArrayLike, ArrayLike]],
    *,
    max_depth_m: float = 6.0,
    stride: int = 4,
    percentiles: tuple[float, float] = (0.5, 99.5),
    pad_m: float = 0.15,
) -> tuple[FloatArray, FloatArray]:
    """World-frame axis-aligned bounds ``(bounds_min, bounds_max)`` (metres, z up) enclosing the
    observed surfaces of ``frames``, an iterable of ``(depth, K, T_world_cam)``.

    Valid depth (see the module docstring; every ``stride``-th pixel, up to ``max_depth_m``) is
    back-projected through the OpenCV pinhole ``K`` and the camera pose ``T_world_cam`` (OpenCV
    optical frame, camera -> world); the per-axis ``percentiles`` of those points reject flying
    pixels and outliers, the camera centres are included (the free space in front of the surfaces
    is part of the scene), and ``pad_m`` is added on every side.
    """
    points: list[NDArray[np.float64]] = []
    for depth, K, T in frames:
        Km, Tm = _check_K(K), _check_pose(T)
        d = _valid_depth(depth, max_depth_m)[::stride, ::stride]
        v, u = np.nonzero(d > 0)
        z = d[v, u].astype(np.float64)
        x = (u * stride - Km[0, 2]) / Km[0, 0] * z
        y = (v * stride - Km[1, 2]) / Km[1, 1] * z
        p_cam = np.stack([x, y, z], axis=1)
        points.append(p_cam @ Tm[:3, :3].T + Tm[:3, 3])
        points.append(Tm[None, :3, 3])
    if not points or sum(len(p) for p in points) < 2:
        raise TSDFError("no frames with valid depth: cannot size the volume; pass bounds explicitly")
    allp = np.concatenate(points)
    lo = np.percentile(allp, percentiles[0], axis=0) - pad_m
    hi = np.percentile(allp, percentiles[1], axis=0) + pad_m
    return lo, hi


class TSDFVolume:
    """Dense truncated signed distance volume over the world-frame box ``[bounds_min, bounds_max]``
    (metres, z up), fused from posed RGB-D frames by projective integration.

    ``trunc_m`` (default 4 voxels) is the truncation distance; ``max_depth_m`` ignores farther
    readings; ``max_weight`` caps the per-voxel weight so late frames still count;
    ``colour_dtype`` is ``np.float32`` or ``np.float16``. See the module docstring for memory.
    """

    def __init__(
        self,
        bounds_min: ArrayLike,
        bounds_max: ArrayLike,
        voxel_m: float = 0.02,
        trunc_m: float | None = None,
        max_depth_m: float = 6.0,
        max_weight: float = 64.0,
        colour_dtype: type[np.floating[Any]] = np.float32,
        max_voxels: int = 60_000_000,
        chunk_voxels: int = 1 << 18,
    ):
        lo = np.asarray(bounds_min, dtype=np.float64).reshape(3)
        hi = np.asarray(bounds_max, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise TSDFError(f"bounds must be finite with max > min, got {lo.tolist()} .. {hi.tolist()}")
        if voxel_m <= 0:
            raise TSDFError(f"voxel_m must be > 0, got {voxel_m}")
        if np.dtype(colour_dtype) not in (np.dtype(np.float32), np.dtype(np.float16)):
            raise TSDFError("colour_dtype must be np.float32 or np.float16")
        # whole blocks of BLOCK voxels per axis, so integration never needs a bounds check
        dims = np.maximum(np.ceil((hi - lo) / voxel_m / BLOCK).astype(np.int64), 1) * BLOCK
        n = int(np.prod(dims))
        if n > max_voxels:
            raise TSDFError(
                f"{dims.tolist()} = {n / 1e6:.1f} M voxels at {voxel_m * 100:.1f} cm exceeds max_voxels "
                f"({max_voxels / 1e6:.1f} M): use a larger voxel_m, tighter bounds, or raise max_voxels"
            )
        self.voxel_m = float(voxel_m)
        self.trunc_m = float(trunc_m) if trunc_m is not None else 4.0 * self.voxel_m
        if self.trunc_m <= 0:
            raise TSDFError(f"trunc_m must be > 0, got {trunc_m}")
        self.max_depth_m = float(max_depth_m)
        self.max_weight = float(max_weight)
        self.chunk_voxels = int(chunk_voxels)
        self.bounds_min = lo
        self.dims: tuple[int, int, int] = (int(dims[0]), int(dims[1]), int(dims[2]))
        self.bounds_max = lo + dims * self.voxel_m
        self.tsdf = np.ones(self.dims, dtype=np.float32)
        self.weight = np.zeros(self.dims, dtype=np.float32)
        self.colour = np.zeros((*self.dims, 3), dtype=colour_dtype)
        self.n_frames = 0
        self.integrate_s = 0.0

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.dims))

    @property
    def nbytes(self) -> int:
        """Bytes held by the three grids."""
        return int(self.tsdf.nbytes + self.weight.nbytes + self.colour.nbytes)

    @property
    def origin(self) -> FloatArray:
        """World position (metres) of the centre of voxel (0, 0, 0)."""
        return np.asarray(self.bounds_min + 0.5 * self.voxel_m, dtype=np.float64)

    def _frustum_blocks(
        self, K: FloatArray, T_cam_world: FloatArray, shape: tuple[int, int], far_m: float
    ) -> NDArray[np.int64]:
        """Index origins ``(n, 3)`` of the ``BLOCK``-voxel cubes that may hold voxels inside the camera
        frustum between the camera and ``far_m`` (conservative bounding-sphere test per block)."""
        h, w = shape
        nb = [int(np.ceil(n / BLOCK)) for n in self.dims]
        grid = np.stack(np.meshgrid(*(np.arange(n) * BLOCK for n in nb), indexing="ij"), -1).reshape(-1, 3)
        centre_world = self.origin + self.voxel_m * (grid + (BLOCK - 1) / 2.0)
        c = centre_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        r = self.voxel_m * BLOCK * np.sqrt(3.0) / 2.0 + self.voxel_m
        z = c[:, 2]
        keep = (z + r > 0) & (z - r < far_m)
        far_enough = z - r > 1e-3  # blocks reaching the camera plane are kept without the image test
        zr = np.where(far_enough, z - r, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * c[:, 0] / z + K[0, 2]
            v = K[1, 1] * c[:, 1] / z + K[1, 2]
        pad_u = K[0, 0] * r / zr + 1.0
        pad_v = K[1, 1] * r / zr + 1.0
        in_image = (u + pad_u >= -0.5) & (u - pad_u <= w - 0.5) & (v + pad_v >= -0.5) & (v - pad_v <= h - 0.5)
        keep &= ~far_enough | in_image
        return np.asarray(grid[keep], dtype=np.int64)

    def integrate(
        self,
        depth: ArrayLike,
        rgb: ArrayLike,
        K: ArrayLike,
        T_world_cam: ArrayLike,
        ignore: ArrayLike | None = None,
        weight: float = 1.0,
    ) -> int:
        """Fuse one RGB-D frame; returns the number of voxels updated.

        ``depth``: ``HxW`` z-depth in metres along the optical axis (0 / NaN = no reading);
        ``rgb``: ``HxWx3`` uint8; ``K``: 3x3 OpenCV pinhole (pixel centres at integer coordinates);
        ``T_world_cam``: 4x4 camera -> world in the OpenCV optical frame (x right, y down,
        z forward); ``ignore``: optional ``HxW`` bool, True = pixel to drop (robot, objects).

        Each voxel centre in the frame's frustum is projected to its nearest pixel; voxels with a
        valid reading there and a projective signed distance ``depth - z >= -trunc_m`` get the
        truncated value ``min(1, (depth - z) / trunc_m)`` and the pixel colour averaged in with
        ``weight`` (the running weight is capped at ``max_weight``). Voxels behind the surface by
        more than ``trunc_m`` stay unobserved. Vectorised over chunks of ``BLOCK``^3-voxel cubes
        that survive a frustum test.
        """
        t0 = time.perf_counter()
        Km, T = _check_K(K), _check_pose(T_world_cam)
        d = _valid_depth(depth, self.max_depth_m)
        h, w = d.shape
        colour_img = np.asarray(rgb)
        if colour_img.shape != (h, w, 3):
            raise TSDFError(f"rgb must be {h}x{w}x3 to match depth, got shape {colour_img.shape}")
        if ignore is not None:
            ign = np.asarray(ignore, dtype=bool)
            if ign.shape != (h, w):
                raise TSDFError(f"ignore mask must be {h}x{w} bool to match depth, got shape {ign.shape}")
            d[ign] = 0.0
        if weight <= 0:
            raise TSDFError(f"weight must be > 0, got {weight}")
        if not np.any(d > 0):
            return 0
        T_cam_world = np.asarray(np.linalg.inv(T), dtype=np.float64)
        blocks = self._frustum_blocks(Km, T_cam_world, (h, w), float(d.max()) + self.trunc_m)
        depth_flat = d.ravel()
        rgb_flat = colour_img.reshape(-1, 3)
        tsdf_flat, weight_flat = self.tsdf.reshape(-1), self.weight.reshape(-1)
        colour_flat = self.colour.reshape(-1, 3)
        # camera coordinates are affine in the voxel indices: p_cam = b + E @ (i, j, k), split into the
        # block origin's part and the in-block offset's part so each voxel costs one add per axis
        E = T_cam_world[:3, :3] * self.voxel_m
        b = T_cam_world[:3, :3] @ self.origin + T_cam_world[:3, 3]
        p_block = (blocks @ E.T + b).astype(np.float32)  # (n_blocks, 3)
        p_offset = (_BLOCK_OFFSETS @ E.T).astype(np.float32)  # (BLOCK^3, 3)
        strides = np.array([self.dims[1] * self.dims[2], self.dims[2], 1], dtype=np.intp)
        g_block = blocks.astype(np.intp) @ strides
        g_offset = _BLOCK_OFFSETS.astype(np.intp) @ strides
        fx, fy = np.float32(Km[0, 0]), np.float32(Km[1, 1])
        cx, cy = np.float32(Km[0, 2] + 0.5), np.float32(Km[1, 2] + 0.5)  # +0.5: floor() rounds to nearest
        trunc = np.float32(self.trunc_m)
        w_obs = np.float32(weight)
        per_chunk = max(1, self.chunk_voxels // BLOCK**3)
        updated = 0
        for s in range(0, len(blocks), per_chunk):
            pb = p_block[s : s + per_chunk]
            z = (pb[:, 2, None] + p_offset[None, :, 2]).ravel()
            with np.errstate(divide="ignore", invalid="ignore"):
                inv_z = np.float32(1.0) / z
                u = np.floor((pb[:, 0, None] + p_offset[None, :, 0]).ravel() * inv_z * fx + cx)
                v = np.floor((pb[:, 1, None] + p_offset[None, :, 1]).ravel() * inv_z * fy + cy)
            cand = np.flatnonzero((z > np.float32(1e-3)) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
            if not len(cand):
                continue
            pix = v[cand].astype(np.intp) * w + u[cand].astype(np.intp)
            dz = depth_flat[pix]
            sdf = dz - z[cand]
            keep = np.flatnonzero((dz > 0) & (sdf >= -trunc))
            if not len(keep):
                continue
            sel = cand[keep]
            g = g_block[s + sel // BLOCK**3] + g_offset[sel % BLOCK**3]
            w_old = weight_flat[g]
            w_new = w_old + w_obs
            t_obs = np.minimum(sdf[keep] / trunc, np.float32(1.0))
            tsdf_flat[g] = (tsdf_flat[g] * w_old + t_obs * w_obs) / w_new
            c_obs = rgb_flat[pix[keep]].astype(np.float32)
            c_old = colour_flat[g].astype(np.float32)
            colour_flat[g] = c_old * (w_old / w_new)[:, None] + c_obs * (w_obs / w_new)[:, None]
            weight_flat[g] = np.minimum(w_new, np.float32(self.max_weight))
            updated += len(g)
        self.n_frames += 1
        self.integrate_s += time.perf_counter() - t0
        return updated

    def world_to_index(self, p_world: ArrayLike) -> FloatArray:
        """Continuous voxel index coordinates of world points (metres, z up): voxel centres are integers."""
        return np.asarray((np.asarray(p_world, dtype=np.float64) - self.origin) / self.voxel_m)


def _observed_cubes(observed: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Mask for skimage's marching cubes: a cube is meshed only if all 8 corners are observed.

    skimage (0.26) tests the mask at a cube's far corner ``(x + 1, y + 1, z + 1)``, so the AND of a
    cube's 8 corners is stored there (tests/test_reconstruction_tsdf.py pins this convention).
    """
    o = observed
    cube = o[:-1, :-1, :-1] & o[1:, :-1, :-1] & o[:-1, 1:, :-1] & o[:-1, :-1, 1:]
    cube &= o[1:, 1:, :-1] & o[1:, :-1, 1:] & o[:-1, 1:, 1:] & o[1:, 1:, 1:]
    mask = np.zeros_like(o)
    mask[1:, 1:, 1:] = cube
    return mask


def _vertex_colours(
    volume: TSDFVolume, verts_idx: FloatArray, observed: NDArray[np.bool_]
) -> NDArray[np.uint8]:
    """Trilinear colour at vertex index coordinates over observed corners only (RGBA uint8)."""
    hi = np.array(volume.dims) - 1
    base = np.clip(np.floor(verts_idx).astype(np.int64), 0, hi - 1)
    frac = np.clip(verts_idx - base, 0.0, 1.0)
    acc = np.zeros((len(verts_idx), 3))
    wsum = np.zeros(len(verts_idx))
    for corner in np.ndindex(2, 2, 2):
        idx = base + np.array(corner)
        wc = np.prod(np.where(np.array(corner)[None, :] == 1, frac, 1.0 - frac), axis=1)
        wc = wc * observed[idx[:, 0], idx[:, 1], idx[:, 2]]
        acc += wc[:, None] * volume.colour[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
        wsum += wc
    rgb = acc / np.maximum(wsum, 1e-9)[:, None]
    out = np.full((len(verts_idx), 4), 255, dtype=np.uint8)
    out[:, :3] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return out


def extract_mesh(
    volume: TSDFVolume,
    min_weight: float = 1.0,
    keep_largest_components: int | None = None,
    min_component_faces: int = 50,
) -> trimesh.Trimesh:
    """The zero level set of ``volume`` as a vertex-coloured triangle mesh in world metres (z up).

    Marching cubes (scikit-image, Lewiner) runs only in cubes whose 8 corners have weight
    ``>= min_weight``, so no surface is made against unobserved space. Faces are oriented with
    normals towards free space (positive TSDF, i.e. towards the cameras). Connected components
    with fewer than ``min_component_faces`` faces are dropped (floating specks); if
    ``keep_largest_components`` is set, only that many of the largest remain. Vertex colours are
    RGBA uint8 (``mesh.visual.vertex_colors``), trilinear over the observed voxels.

    ``mesh.metadata["tsdf"]`` reports ``watertight`` (the whole mesh), ``n_components``,
    ``n_watertight_components``, ``dropped_components`` / ``dropped_faces`` and ``extract_s``. A
    room scanned from inside is open where it was never seen, so ``watertight`` is usually False.
    An empty mesh is returned when nothing was observed.
    """
    t0 = time.perf_counter()
    observed = volume.weight >= np.float32(min_weight)
    mask = _observed_cubes(observed)
    report: dict[str, Any] = {"voxel_m": volume.voxel_m, "min_weight": float(min_weight)}
    try:
        verts_idx, faces, _, _ = marching_cubes(
            volume.tsdf, level=0.0, mask=mask, allow_degenerate=False, method="lewiner"
        )
    except (RuntimeError, ValueError):  # no zero crossing among the observed cubes
        mesh = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
        report.update(
            watertight=False,
            n_components=0,
            n_watertight_components=0,
            dropped_components=0,
            dropped_faces=0,
            extract_s=time.perf_counter() - t0,
        )
        mesh.metadata["tsdf"] = report
        return mesh
    verts_idx = verts_idx.astype(np.float64)
    # skimage's default (gradient_direction="descent") winds faces so their normals point towards
    # increasing values: towards free space (tests pin this)
    faces = faces.astype(np.int64)
    colours = _vertex_colours(volume, verts_idx, observed)
    verts = volume.origin + verts_idx * volume.voxel_m
    mesh = trimesh.Trimesh(verts, faces, vertex_colors=colours, process=False)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    counts = np.bincount(labels) if len(labels) else np.zeros(0, dtype=np.int64)
    keep_labels = np.flatnonzero(counts >= min_component_faces)
    if keep_largest_components is not None:
        keep_labels = keep_labels[np.argsort(counts[keep_labels])[::-1][:keep_largest_components]]
    keep_face = np.isin(labels, keep_labels)
    report["dropped_components"] = int(len(counts) - len(keep_labels))
    report["dropped_faces"] = int((~keep_face).sum())
    mesh.update_faces(keep_face)
    mesh.remove_unreferenced_vertices()
    # a component is closed when each of its edges is shared by exactly two of its faces
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inverse, edge_uses = np.unique(
        edges[:, 0] * len(mesh.vertices) + edges[:, 1], return_inverse=True, return_counts=True
    )
    open_face = np.any((edge_uses[inverse] != 2).reshape(-1, 3), axis=1)
    labels = labels[keep_face]
    comp_ids, labels = np.unique(labels, return_inverse=True)
    open_comp = np.bincount(labels, weights=open_face, minlength=len(comp_ids)) > 0
    report["n_components"] = len(comp_ids)
    report["n_watertight_components"] = int((~open_comp).sum())
    report["watertight"] = bool(len(mesh.faces) > 0 and not open_face.any())
    report["extract_s"] = time.perf_counter() - t0
    mesh.metadata["tsdf"] = report
    return mesh


def fuse_frames(
    volume: TSDFVolume,
    frames: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike, ArrayLike | None]],
) -> int:
    """Integrate ``(depth, rgb, K, T_world_cam, ignore)`` tuples (conventions of
    :meth:`TSDFVolume.integrate`) into ``volume``; returns the total voxel updates."""
    return sum(volume.integrate(d, c, K, T, ignore) for d, c, K, T, ignore in frames)
