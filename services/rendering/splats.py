"""Gaussian splat scenes and pinhole cameras as torch tensors: the inputs of the splat rasterizers.

A :class:`GaussianScene` holds the raw (pre-activation) parameters of standard 3D Gaussian Splatting,
exactly what a 3DGS PLY stores and what photometric refinement optimises:

* ``means`` (N, 3): centres in the world frame (metres, z up);
* ``log_scales`` (N, 3): natural logs of the per-axis standard deviations in the Gaussian's frame;
* ``quats_wxyz`` (N, 4): orientation, world <- Gaussian, (w, x, y, z); need not be unit (the
  rasterizers normalise, as 3DGS does);
* ``opacity_logits`` (N,): ``opacity = sigmoid(logit)``;
* ``sh`` (N, K, 3): spherical-harmonic colour coefficients, K = (degree + 1)^2, degree <= 3,
  ``sh[:, 0]`` is ``f_dc``.

PLY layout of the higher SH bands. The reference implementation (graphdeco-inria/gaussian-splatting,
``scene/gaussian_model.py``) keeps ``_features_rest`` as (N, K-1, 3) and saves
``_features_rest.transpose(1, 2).flatten(1)``, i.e. channel-major: ``f_rest_0 .. f_rest_{K-2}`` are the
red coefficients of SH index 1..K-1, then green, then blue (``f_rest_0..14`` R, ``15..29`` G,
``30..44`` B for degree 3); ``load_ply`` reshapes to (N, 3, K-1) and transposes back. We read it the
same way: ``sh[:, 1 + j, c] = f_rest_{c * (K - 1) + j}``.

2D Gaussian Splatting files have no ``scale_2`` (a surfel has two axes): they load as flat 3D Gaussians
whose third standard deviation is ``FLAT_SCALE_RATIO`` times the smaller in-plane one (the 2DGS normal
is the rotation's third column, so the thin axis is the normal).

:class:`SplatCamera` is an OpenCV pinhole: ``K`` in pixels with pixel centres at integer coordinates
(pixel column ``i`` is centred at ``u = i``), ``T_world_cam`` maps OpenCV optical camera coordinates
(x right, y down, z forward) to the world frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from services.rendering.sh import MAX_SH_DEGREE
from services.rendering.splat_ply import read_splats_ply

FLAT_SCALE_RATIO = 1e-3  # 2DGS: third standard deviation / smaller in-plane standard deviation


class SplatSceneError(ValueError):
    """Gaussian parameters or a camera the rasterizer cannot use; the message says what to fix."""


class SplatCameraError(SplatSceneError):
    """A camera the rasterizer cannot use (bad K, pose, size or clip range)."""


@dataclass
class GaussianScene:
    """Raw 3DGS parameters (see the module docstring for frames and units); all tensors share one
    dtype and device. Tensors may require grad (photometric refinement)."""

    means: Tensor
    log_scales: Tensor
    quats_wxyz: Tensor
    opacity_logits: Tensor
    sh: Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expected = {
            "means": (self.means, (n, 3)),
            "log_scales": (self.log_scales, (n, 3)),
            "quats_wxyz": (self.quats_wxyz, (n, 4)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (t, shape) in expected.items():
            if tuple(t.shape) != shape:
                raise SplatSceneError(
                    f"{name} must have shape {shape} (N = len(means)), got {tuple(t.shape)}"
                )
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise SplatSceneError(f"sh must have shape (N, K, 3), got {tuple(self.sh.shape)}")
        k = self.sh.shape[1]
        degree = math.isqrt(k) - 1
        if (degree + 1) ** 2 != k or degree > MAX_SH_DEGREE:
            raise SplatSceneError(f"sh must hold K = (degree+1)^2 coefficients, degree <= 3; got K = {k}")
        tensors = (self.means, self.log_scales, self.quats_wxyz, self.opacity_logits, self.sh)
        if len({(t.dtype, t.device) for t in tensors}) != 1:
            raise SplatSceneError("all scene tensors must share one dtype and device")
        if not self.means.is_floating_point():
            raise SplatSceneError(f"scene tensors must be floating point, got {self.means.dtype}")

    @property
    def n(self) -> int:
        """Number of Gaussians."""
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """Spherical-harmonic degree of ``sh`` (0..3)."""
        return math.isqrt(int(self.sh.shape[1])) - 1

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> GaussianScene:
        """The same scene on ``device`` and/or in ``dtype`` (differentiable, like ``Tensor.to``)."""
        return GaussianScene(*(t.to(device=device, dtype=dtype) for t in self.tensors()))

    def detach(self) -> GaussianScene:
        return GaussianScene(*(t.detach() for t in self.tensors()))

    def trimmed_sh(self) -> GaussianScene:
        """The same scene with trailing spherical-harmonic bands that are zero for every Gaussian dropped
        (degree lowered to the highest band with a non-zero coefficient): it renders the same image, and
        a renderer copies and evaluates less. The exported worlds store degree 3 with only the DC term set
        (16 x 3 coefficients per Gaussian, 45 of them zero). Returns ``self`` when nothing can go."""
        degree = self.sh_degree
        with torch.no_grad():
            while degree > 0 and not bool(self.sh[:, degree * degree :].any()):
                degree -= 1
        if degree == self.sh_degree:
            return self
        k = (degree + 1) ** 2
        return GaussianScene(
            self.means, self.log_scales, self.quats_wxyz, self.opacity_logits, self.sh[:, :k].contiguous()
        )

    def tensors(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``(means, log_scales, quats_wxyz, opacity_logits, sh)``."""
        return (self.means, self.log_scales, self.quats_wxyz, self.opacity_logits, self.sh)


@dataclass(frozen=True)
class SplatCamera:
    """OpenCV pinhole camera: ``K`` (3, 3) pixels, pixel centres at integer coordinates;
    ``T_world_cam`` (4, 4) maps optical camera coordinates (x right, y down, z forward) to world;
    Gaussians whose centre depth (camera z) is outside ``(near, far)`` are culled."""

    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int
    near: float = 0.01
    far: float = 1000.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        T = np.asarray(self.T_world_cam, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SplatCameraError(f"K must be a finite 3x3 pinhole matrix with fx, fy > 0, got {K.tolist()}")
        if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
            raise SplatCameraError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise SplatCameraError(f"T_world_cam must be a finite rigid 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise SplatCameraError("T_world_cam's rotation block is not a rotation (orthonormal, det +1)")
        if int(self.width) < 1 or int(self.height) < 1:
            raise SplatCameraError(f"width and height must be >= 1, got {self.width} x {self.height}")
        if not 0.0 < self.near < self.far:
            raise SplatCameraError(f"need 0 < near < far, got near={self.near}, far={self.far}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_world_cam", T)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def T_cam_world(self) -> np.ndarray:
        """World -> camera (OpenCV optical), the inverse rigid transform."""
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out


def _column(d: dict[str, np.ndarray], name: str) -> np.ndarray:
    if name not in d:
        raise SplatSceneError(f"splat PLY has no '{name}' property (has: {sorted(d)[:12]}...)")
    return np.asarray(d[name], dtype=np.float64)


def scene_from_ply_dict(
    d: dict[str, np.ndarray], dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> GaussianScene:
    """A :class:`GaussianScene` from the property dict of :func:`splat_ply.read_splats_ply` (3DGS or
    2DGS layout; positions in the file's world frame). ``f_rest`` is read channel-major (see the
    module docstring); a missing ``scale_2`` makes flat Gaussians."""
    means = np.stack([_column(d, a) for a in ("x", "y", "z")], axis=1)
    f_dc = np.stack([_column(d, f"f_dc_{c}") for c in range(3)], axis=1)
    n_rest = sum(1 for k in d if k.startswith("f_rest_"))
    if n_rest % 3:
        raise SplatSceneError(f"splat PLY has {n_rest} f_rest_* properties, not a multiple of 3")
    k = n_rest // 3 + 1
    degree = math.isqrt(k) - 1
    if (degree + 1) ** 2 != k or degree > MAX_SH_DEGREE:
        raise SplatSceneError(f"{n_rest} f_rest_* properties is not 3 * ((degree+1)^2 - 1) for degree 0..3")
    sh = np.zeros((len(means), k, 3))
    sh[:, 0] = f_dc
    if k > 1:
        rest = np.stack([_column(d, f"f_rest_{i}") for i in range(n_rest)], axis=1)
        sh[:, 1:] = rest.reshape(len(means), 3, k - 1).transpose(0, 2, 1)
    s0, s1 = _column(d, "scale_0"), _column(d, "scale_1")
    s2 = _column(d, "scale_2") if "scale_2" in d else np.minimum(s0, s1) + math.log(FLAT_SCALE_RATIO)
    log_scales = np.stack([s0, s1, s2], axis=1)
    quats = np.stack([_column(d, f"rot_{i}") for i in range(4)], axis=1)
    opacity = _column(d, "opacity")
    arrays = (means, log_scales, quats, opacity, sh)
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise SplatSceneError("splat PLY holds non-finite values (NaN or inf)")
    if np.any(np.linalg.norm(quats, axis=1) < 1e-12):
        raise SplatSceneError("splat PLY holds zero quaternions (rot_0..3 all 0)")
    return GaussianScene(*(torch.as_tensor(a, dtype=dtype, device=device) for a in arrays))


def load_splat_scene(
    path: Path, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> GaussianScene:
    """Read a 3DGS/2DGS PLY (world frame as stored) into a :class:`GaussianScene`."""
    return scene_from_ply_dict(read_splats_ply(Path(path)), dtype=dtype, device=device)


@dataclass
class SplatRender:
    """A rendered view: ``rgb`` (H, W, 3) in [0, 1], ``alpha`` (H, W) accumulated opacity, ``depth``
    (H, W) expected camera-z depth in metres (0 where ``alpha`` is 0); differentiable tensors on the
    scene's device. ``n_visible`` Gaussians reached at least one tile in ``n_pairs`` (tile, Gaussian)
    pairs; ``timings_ms`` splits the wall time by stage."""

    rgb: Tensor
    alpha: Tensor
    depth: Tensor
    backend: str
    n_visible: int = 0
    n_pairs: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)


def background_colour(background: Tensor | Sequence[float] | None, like: Tensor) -> Tensor:
    """The background colour as a (3,) tensor like ``like`` (black by default)."""
    if background is None:
        return torch.zeros(3, dtype=like.dtype, device=like.device)
    bg = torch.as_tensor(background, dtype=like.dtype, device=like.device)
    if bg.shape != (3,):
        raise SplatSceneError(f"background must be 3 colour values in [0, 1], got shape {tuple(bg.shape)}")
    return bg


def active_sh_degree(scene: GaussianScene, sh_degree: int | None) -> int:
    """The SH degree a render evaluates: ``sh_degree``, within the scene's (its own by default)."""
    if sh_degree is None:
        return scene.sh_degree
    if not 0 <= sh_degree <= scene.sh_degree:
        raise SplatSceneError(f"sh_degree must be in 0..{scene.sh_degree} for this scene, got {sh_degree}")
    return sh_degree
