"""CPU z-buffer rasterizer of rigid triangle meshes (the mesh foreground), compiled with numba.

A scene is a :class:`PartSet`: rigid parts (a robot link's visual, a task object), each a triangle
mesh in its own frame with one colour and one shading normal per face, concatenated into flat arrays.
A render takes one pose per part (``T_cam_part``, OpenCV camera frame: x right, y down, z forward),
drops the parts whose bounding sphere is outside the view frustum (numpy), and runs one compiled loop
over the remaining triangles: vertices into the camera frame, back faces culled, near-plane clipping
(Sutherland-Hodgman against ``z = near``), projection with the OpenCV ``K`` (pixel centres at integer
coordinates, so pixel ``(i, j)`` samples ``u = i, v = j``), edge functions with the top-left fill rule,
a z-buffer on depth interpolated perspective-correctly (``1/z`` is affine in the image), and one
flat-shaded colour and label per triangle. Depth out is metres along the optical axis (``inf`` where
nothing is hit, and beyond ``far``).

Shading copies pybullet's OpenGL renderer (``GLInstancingRenderer``'s shadow-map instancing shader,
the path ``PybulletForegroundRenderer`` uses through EGL), so that either backend draws the same colours:
``getCameraImage``'s ``lightDirection`` is that shader's light *position*; the diffuse term uses its
normalised direction ``l``: ``i = 0.5 + 0.5 n.l`` (times 0.7 where ``n.l < 0``), ``c = 0.5 + 0.5 i``;
the specular term (only where ``n.l >= 0``) is ``0.5 max(0, e.reflect(-s, n))^41`` with ``s`` the unit
vector from the surface to the light position and ``e`` the one to the renderer's *default* camera
eye (pybullet never moves it to the camera passed in: 1.5 m from the world origin at yaw -80 deg,
pitch -10 deg, :data:`PYBULLET_EYE_WORLD`); the colour is ``clip(albedo (c + specular), 0, 1)``.
Ambient, diffuse and specular coefficients passed to pybullet do not reach that shader, and neither
do they here. pybullet's shadow map is not modelled: its depth range starts a metre from the light
position, so with a unit ``lightDirection`` only geometry behind the plane through the world origin
facing the light can be shadowed (with the robot 6 m from the origin on that side, the mean colour
difference measured stays below 1/255). The shading is evaluated once per triangle at its centroid,
with the part's shading normal of the face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

AMBIENT = 0.5  # GLInstancingRenderer's vertex shader: ambient = vec3(0.5)
UNLIT_FACTOR = 0.7  # its fragment shader: the unlit side keeps 0.7 of the intensity (no shadow visibility)
SPECULAR = 0.5  # default material specular colour (0.5, 0.5, 0.5) x light specular intensity (1, 1, 1)
SHININESS = 41.0  # default material shininess


def _pybullet_default_eye() -> FloatArray:
    # EGLRendererVisualShapeConverter's camera: distance 1.5, yaw -80 deg, pitch -10 deg, target the
    # origin, z up (SimpleCamera::update: eye = Rz(yaw) Rx(pitch) (0, -distance, 0) + target)
    yaw, pitch, dist = math.radians(-80.0), math.radians(-10.0), 1.5
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0, 0, 1.0]])
    rx = np.array(
        [[1.0, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]]
    )
    return np.asarray(rz @ rx @ np.array([0.0, -dist, 0.0]), dtype=np.float64)


PYBULLET_EYE_WORLD = _pybullet_default_eye()
CLEAR_RGB = (178, 178, 204)  # pybullet's clear colour (0.7, 0.7, 0.8), where nothing is hit


@dataclass(frozen=True)
class MeshPart:
    """One rigid mesh in its own frame: ``vertices`` (V, 3) metres, ``faces`` (F, 3) vertex indices
    counter-clockwise seen from outside (the side drawn), ``face_normals`` (F, 3) unit shading normals,
    ``face_rgb`` (F, 3) albedo in [0, 1], ``label`` of every pixel it covers."""

    vertices: FloatArray
    faces: NDArray[np.int64]
    face_normals: FloatArray
    face_rgb: FloatArray
    label: int


class PartSet:
    """Parts concatenated for the kernel; part ``p`` owns vertices ``vert_start[p]:vert_start[p+1]`` and
    faces ``face_start[p]:face_start[p+1]`` (face indices are into the concatenated vertices). The
    bounding sphere of each part (``centre`` in the part frame, ``radius``) drives frustum culling."""

    def __init__(self, parts: list[MeshPart]):
        if not parts:
            raise ValueError("a part set needs at least one part")
        nv = np.array([len(p.vertices) for p in parts], dtype=np.int64)
        nf = np.array([len(p.faces) for p in parts], dtype=np.int64)
        self.vert_start = np.concatenate([[0], np.cumsum(nv)]).astype(np.int64)
        self.face_start = np.concatenate([[0], np.cumsum(nf)]).astype(np.int64)
        self.vertices = np.ascontiguousarray(np.concatenate([p.vertices for p in parts]), dtype=np.float64)
        self.faces = np.ascontiguousarray(
            np.concatenate(
                [
                    np.asarray(p.faces, dtype=np.int64) + s
                    for p, s in zip(parts, self.vert_start[:-1], strict=True)
                ]
            ),
            dtype=np.int64,
        )
        self.face_normals = np.ascontiguousarray(np.concatenate([p.face_normals for p in parts]), np.float64)
        self.face_rgb = np.ascontiguousarray(np.concatenate([p.face_rgb for p in parts]), dtype=np.float64)
        self.labels = np.array([p.label for p in parts], dtype=np.uint8)
        self.centre = np.zeros((len(parts), 3))
        self.radius = np.zeros(len(parts))
        for k, p in enumerate(parts):
            if len(p.vertices):
                lo, hi = p.vertices.min(axis=0), p.vertices.max(axis=0)
                self.centre[k] = 0.5 * (lo + hi)
                self.radius[k] = float(np.linalg.norm(p.vertices - self.centre[k], axis=1).max())
        self._scratch = np.empty_like(self.vertices)

    @property
    def n_parts(self) -> int:
        return len(self.labels)

    @property
    def n_faces(self) -> int:
        return int(self.face_start[-1])


def frustum_planes(K: FloatArray, width: int, height: int) -> FloatArray:
    """(4, 3) unit inward normals of the side planes (through the optical centre) of the pyramid that
    the image's outer pixel *edges* span (OpenCV ``K``: edges at ``u = -0.5`` and ``u = width - 0.5``);
    a camera-frame point ``p`` projects into the image iff ``planes @ p >= 0`` and ``z > 0``."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    planes = np.array(
        [
            [fx, 0.0, cx + 0.5],  # u >= -0.5
            [-fx, 0.0, width - 0.5 - cx],  # u <= width - 0.5
            [0.0, fy, cy + 0.5],
            [0.0, -fy, height - 0.5 - cy],
        ]
    )
    return np.asarray(planes / np.linalg.norm(planes, axis=1, keepdims=True), dtype=np.float64)


def spheres_in_view(
    centres_cam: FloatArray,
    radii: FloatArray,
    K: FloatArray,
    width: int,
    height: int,
    near: float,
    far: float,
) -> NDArray[np.bool_]:
    """Which spheres (camera-frame centres (P, 3), radii (P,)) may touch the view frustum between
    ``near`` and ``far`` (conservative: a sphere cut by two planes near a frustum edge counts)."""
    c = np.asarray(centres_cam, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    inside = (c @ frustum_planes(K, width, height).T >= -r[:, None]).all(axis=1)
    return np.asarray(inside & (c[:, 2] + r >= near) & (c[:, 2] - r <= far))


def shade_pybullet(
    albedo: FloatArray, normal: FloatArray, point: FloatArray, light_pos: FloatArray, eye: FloatArray
) -> FloatArray:
    """Colour in [0, 1] of surfaces (N, 3) with unit ``normal`` (N, 3) at ``point`` (N, 3) as pybullet's
    OpenGL renderer shades them (see the module docstring); any common frame, ``light_pos`` the
    ``lightDirection`` given to pybullet in that frame, ``eye`` :data:`PYBULLET_EYE_WORLD` in it.
    The vectorised twin of the kernel's per-triangle shading (for tests and tools)."""
    lp = np.asarray(light_pos, dtype=np.float64)
    ldir = lp / np.linalg.norm(lp)
    n = np.asarray(normal, dtype=np.float64)
    ndl = np.clip(n @ ldir, -1.0, 1.0)
    inten = 0.5 + 0.5 * ndl
    inten = np.where(ndl < 0.0, UNLIT_FACTOR * inten, inten)
    s = lp - point
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    e = np.asarray(eye) - point
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    refl = -s + 2.0 * (s * n).sum(axis=1, keepdims=True) * n  # reflect(-s, n)
    spec = SPECULAR * np.maximum(0.0, (e * refl).sum(axis=1)) ** SHININESS
    spec = np.where(ndl < 0.0, 0.0, spec)
    c = inten * (1.0 - AMBIENT) + AMBIENT + spec
    return np.asarray(np.clip(np.asarray(albedo) * c[:, None], 0.0, 1.0), dtype=np.float64)


# ---- compiled kernel ---------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _raster_triangle(
    u0: float,
    v0: float,
    z0: float,
    u1: float,
    v1: float,
    z1: float,
    u2: float,
    v2: float,
    z2: float,
    r: int,
    g: int,
    b: int,
    label: int,
    far: float,
    rgb: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray,
) -> None:
    # front faces have a negative signed area in (u right, v down); reorder to a positive one
    area = (u1 - u0) * (v2 - v0) - (v1 - v0) * (u2 - u0)
    if area >= 0.0:
        return
    u1, v1, z1, u2, v2, z2 = u2, v2, z2, u1, v1, z1
    area = -area
    height, width = depth.shape
    i0 = max(0, int(math.ceil(min(u0, u1, u2))))
    i1 = min(width - 1, int(math.floor(max(u0, u1, u2))))
    j0 = max(0, int(math.ceil(min(v0, v1, v2))))
    j1 = min(height - 1, int(math.floor(max(v0, v1, v2))))
    if i0 > i1 or j0 > j1:
        return
    # edge a opposite vertex 0 (1 -> 2), b opposite 1 (2 -> 0), c opposite 2 (0 -> 1); top-left rule for
    # this orientation: an edge whose v decreases, or a horizontal one whose u increases, owns its pixels
    tl_a = (v2 - v1) < 0.0 or ((v2 - v1) == 0.0 and (u2 - u1) > 0.0)
    tl_b = (v0 - v2) < 0.0 or ((v0 - v2) == 0.0 and (u0 - u2) > 0.0)
    tl_c = (v1 - v0) < 0.0 or ((v1 - v0) == 0.0 and (u1 - u0) > 0.0)
    # perspective-correct depth: 1/z = (ea / z0 + eb / z1 + ec / z2) / area
    ka = 1.0 / (area * z0)
    kb = 1.0 / (area * z1)
    kc = 1.0 / (area * z2)
    for j in range(j0, j1 + 1):
        py = float(j)
        # the row's span: each edge function is affine in u (slope v_from - v_to); the bounds are
        # widened by a pixel and every pixel in them is tested exactly (the fill rule stays exact)
        lo = float(i0)
        hi = float(i1)
        for s_u0, s_v0, s_u1, s_v1 in ((u1, v1, u2, v2), (u2, v2, u0, v0), (u0, v0, u1, v1)):
            slope = s_v0 - s_v1
            const = s_u0 * (s_v1 - py) - s_u1 * (s_v0 - py)
            if slope > 0.0:
                lo = max(lo, -const / slope - 1.0)
            elif slope < 0.0:
                hi = min(hi, -const / slope + 1.0)
            elif const < 0.0:
                hi = lo - 1.0
        if hi < lo:
            continue
        for i in range(int(math.ceil(lo)), int(math.floor(hi)) + 1):
            px = float(i)
            ea = (u1 - px) * (v2 - py) - (v1 - py) * (u2 - px)
            if ea < 0.0 or (ea == 0.0 and not tl_a):
                continue
            eb = (u2 - px) * (v0 - py) - (v2 - py) * (u0 - px)
            if eb < 0.0 or (eb == 0.0 and not tl_b):
                continue
            ec = (u0 - px) * (v1 - py) - (v0 - py) * (u1 - px)
            if ec < 0.0 or (ec == 0.0 and not tl_c):
                continue
            inv_z = ea * ka + eb * kb + ec * kc
            if inv_z <= 0.0:
                continue
            z = 1.0 / inv_z
            if z > far or z >= depth[j, i]:
                continue
            depth[j, i] = z
            rgb[j, i, 0] = r
            rgb[j, i, 1] = g
            rgb[j, i, 2] = b
            labels[j, i] = label


@numba.njit(cache=True, nogil=True)
def _raster_parts(
    vertices: np.ndarray,  # (V, 3) part frames
    faces: np.ndarray,  # (F, 3) int64 into vertices
    face_normals: np.ndarray,  # (F, 3) part frames
    face_rgb: np.ndarray,  # (F, 3) albedo in [0, 1]
    vert_start: np.ndarray,  # (P + 1,)
    face_start: np.ndarray,  # (P + 1,)
    part_label: np.ndarray,  # (P,) uint8
    part_on: np.ndarray,  # (P,) bool
    T_cam_part: np.ndarray,  # (P, 4, 4)
    light_dir: np.ndarray,  # (3,) unit, camera frame (diffuse)
    light_pos: np.ndarray,  # (3,) camera frame (specular)
    eye: np.ndarray,  # (3,) camera frame
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    near: float,
    far: float,
    vcam: np.ndarray,  # (V, 3) scratch
    rgb: np.ndarray,  # (H, W, 3) uint8, cleared here
    depth: np.ndarray,  # (H, W) float32, cleared here
    labels: np.ndarray,  # (H, W) uint8, cleared here
) -> int:
    height, width = depth.shape
    for j in range(height):
        for i in range(width):
            rgb[j, i, 0] = CLEAR_RGB[0]
            rgb[j, i, 1] = CLEAR_RGB[1]
            rgb[j, i, 2] = CLEAR_RGB[2]
            depth[j, i] = np.inf
            labels[j, i] = 0
    lx, ly, lz = light_dir[0], light_dir[1], light_dir[2]
    px_ = np.empty(4)
    py_ = np.empty(4)
    pz_ = np.empty(4)
    qx = np.empty(4)
    qy = np.empty(4)
    qz = np.empty(4)
    drawn = 0
    for p in range(len(part_on)):
        if not part_on[p]:
            continue
        T = T_cam_part[p]
        for v in range(vert_start[p], vert_start[p + 1]):
            x, y, z = vertices[v, 0], vertices[v, 1], vertices[v, 2]
            vcam[v, 0] = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
            vcam[v, 1] = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
            vcam[v, 2] = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        label = part_label[p]
        for f in range(face_start[p], face_start[p + 1]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            ax, ay, az = vcam[a, 0], vcam[a, 1], vcam[a, 2]
            bx, by, bz = vcam[b, 0], vcam[b, 1], vcam[b, 2]
            cx_, cy_, cz = vcam[c, 0], vcam[c, 1], vcam[c, 2]
            if az < near and bz < near and cz < near:
                continue
            if az > far and bz > far and cz > far:
                continue
            # back face (its outside turned away from the optical centre), or degenerate
            e1x, e1y, e1z = bx - ax, by - ay, bz - az
            e2x, e2y, e2z = cx_ - ax, cy_ - ay, cz - az
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            if nx * ax + ny * ay + nz * az >= 0.0:
                continue
            # flat shading at the centroid (camera frame), pybullet's formula
            sx, sy, sz = face_normals[f, 0], face_normals[f, 1], face_normals[f, 2]
            mx = T[0, 0] * sx + T[0, 1] * sy + T[0, 2] * sz
            my = T[1, 0] * sx + T[1, 1] * sy + T[1, 2] * sz
            mz = T[2, 0] * sx + T[2, 1] * sy + T[2, 2] * sz
            ndl = min(1.0, max(-1.0, mx * lx + my * ly + mz * lz))
            inten = 0.5 + 0.5 * ndl
            spec = 0.0
            if ndl < 0.0:
                inten *= UNLIT_FACTOR
            else:
                ox, oy, oz = (ax + bx + cx_) / 3.0, (ay + by + cy_) / 3.0, (az + bz + cz) / 3.0
                tx, ty, tz = light_pos[0] - ox, light_pos[1] - oy, light_pos[2] - oz
                tn = math.sqrt(tx * tx + ty * ty + tz * tz)
                wx, wy, wz = eye[0] - ox, eye[1] - oy, eye[2] - oz
                wn = math.sqrt(wx * wx + wy * wy + wz * wz)
                if tn > 0.0 and wn > 0.0:
                    tx, ty, tz = tx / tn, ty / tn, tz / tn
                    sn = 2.0 * (tx * mx + ty * my + tz * mz)
                    rx, ry, rz = -tx + sn * mx, -ty + sn * my, -tz + sn * mz
                    d = (wx * rx + wy * ry + wz * rz) / wn
                    if d > 0.0:
                        spec = SPECULAR * d**SHININESS
            shade = inten * (1.0 - AMBIENT) + AMBIENT + spec
            r = int(min(1.0, face_rgb[f, 0] * shade) * 255.0 + 0.5)
            g = int(min(1.0, face_rgb[f, 1] * shade) * 255.0 + 0.5)
            bl = int(min(1.0, face_rgb[f, 2] * shade) * 255.0 + 0.5)
            drawn += 1
            if az >= near and bz >= near and cz >= near:
                _raster_triangle(
                    fx * ax / az + cx,
                    fy * ay / az + cy,
                    az,
                    fx * bx / bz + cx,
                    fy * by / bz + cy,
                    bz,
                    fx * cx_ / cz + cx,
                    fy * cy_ / cz + cy,
                    cz,
                    r,
                    g,
                    bl,
                    label,
                    far,
                    rgb,
                    depth,
                    labels,
                )
                continue
            # clip against z = near: the triangle becomes a triangle or a quadrilateral (a fan)
            px_[0], py_[0], pz_[0] = ax, ay, az
            px_[1], py_[1], pz_[1] = bx, by, bz
            px_[2], py_[2], pz_[2] = cx_, cy_, cz
            n = 0
            for k in range(3):
                k1 = (k + 1) % 3
                in0 = pz_[k] >= near
                in1 = pz_[k1] >= near
                if in0:
                    qx[n], qy[n], qz[n] = px_[k], py_[k], pz_[k]
                    n += 1
                if in0 != in1:
                    t = (near - pz_[k]) / (pz_[k1] - pz_[k])
                    qx[n] = px_[k] + t * (px_[k1] - px_[k])
                    qy[n] = py_[k] + t * (py_[k1] - py_[k])
                    qz[n] = near
                    n += 1
            for k in range(1, n - 1):
                _raster_triangle(
                    fx * qx[0] / qz[0] + cx,
                    fy * qy[0] / qz[0] + cy,
                    qz[0],
                    fx * qx[k] / qz[k] + cx,
                    fy * qy[k] / qz[k] + cy,
                    qz[k],
                    fx * qx[k + 1] / qz[k + 1] + cx,
                    fy * qy[k + 1] / qz[k + 1] + cy,
                    qz[k + 1],
                    r,
                    g,
                    bl,
                    label,
                    far,
                    rgb,
                    depth,
                    labels,
                )
    return drawn


@dataclass(frozen=True)
class RasterResult:
    """``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres along the optical axis (``inf`` where
    nothing is hit), ``labels`` (H, W) uint8 (0 where nothing is hit); ``parts_drawn`` survived culling
    and ``triangles_drawn`` faced the camera in front of the near plane."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    labels: NDArray[np.uint8]
    parts_drawn: int
    triangles_drawn: int


def render_parts(
    parts: PartSet,
    T_cam_part: FloatArray,
    K: FloatArray,
    width: int,
    height: int,
    near: float,
    far: float,
    T_cam_world: FloatArray,
    light_pos_world: FloatArray,
    eye_world: FloatArray = PYBULLET_EYE_WORLD,
    part_on: NDArray[np.bool_] | None = None,
) -> RasterResult:
    """Render ``parts`` posed by ``T_cam_part`` (P, 4, 4: part frame -> OpenCV camera frame) with the
    pinhole ``K`` at ``width`` x ``height``. Shading (module docstring) happens in the camera frame:
    ``T_cam_world`` takes pybullet's light position ``light_pos_world`` (the ``lightDirection`` given to
    pybullet; its normalised direction is the diffuse light) and eye ``eye_world`` there. ``part_on``
    (P,) switches parts off; frustum culling by bounding sphere is applied on top."""
    T = np.ascontiguousarray(T_cam_part, dtype=np.float64)
    if T.shape != (parts.n_parts, 4, 4):
        raise ValueError(f"T_cam_part has shape {T.shape}, expected {(parts.n_parts, 4, 4)}")
    centres = np.einsum("pij,pj->pi", T[:, :3, :3], parts.centre) + T[:, :3, 3]
    on = spheres_in_view(centres, parts.radius, K, width, height, near, far)
    if part_on is not None:
        on &= np.asarray(part_on, dtype=bool)
    R, t = np.asarray(T_cam_world, dtype=np.float64)[:3, :3], np.asarray(T_cam_world, dtype=np.float64)[:3, 3]
    lp = np.asarray(light_pos_world, dtype=np.float64)
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    depth = np.empty((height, width), dtype=np.float32)
    labels = np.empty((height, width), dtype=np.uint8)
    drawn = _raster_parts(
        parts.vertices,
        parts.faces,
        parts.face_normals,
        parts.face_rgb,
        parts.vert_start,
        parts.face_start,
        parts.labels,
        np.ascontiguousarray(on),
        T,
        np.ascontiguousarray(R @ (lp / np.linalg.norm(lp))),
        np.ascontiguousarray(R @ lp + t),
        np.ascontiguousarray(R @ np.asarray(eye_world, dtype=np.float64) + t),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        float(near),
        float(far),
        parts._scratch,
        rgb,
        depth,
        labels,
    )
    return RasterResult(rgb, depth, labels, int(on.sum()), int(drawn))
