"""Settings and failure of foreground object reconstruction (:mod:`services.reconstruction.objects`): the
knobs of every step, pixels to points, tracking, fusion, and the per-frame tracking outcomes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from services.reconstruction.camera_poses import ReconstructionInputError
from services.spec import ReconstructionSpec

FrameStatus = Literal["icp", "no_points", "ill_conditioned", "poor_fitness", "jump", "untracked"]
FALLBACK_REASONS: tuple[FrameStatus, ...] = ("no_points", "ill_conditioned", "poor_fitness", "jump")


class ObjectReconstructionError(ReconstructionInputError):
    """An object cannot be reconstructed from the bundle (no masks, no depth, unknown object); the message
    says what to record or pass instead."""


@dataclass(frozen=True)
class ObjectReconstructionConfig:
    """Knobs of :func:`reconstruct_objects` (lengths in metres, angles in degrees)."""

    objects: tuple[str, ...] | None = None  # reconstruct only these objects (default: every contact object)
    cameras: tuple[str, ...] | None = None  # cameras to use (default: every camera with depth)
    # --- pixels -> points
    mask_erode_px: int = 1  # drop mask boundary pixels (mixed foreground/background depth)
    depth_edge_m: float = 0.03  # drop pixels whose 3x3 depth range exceeds this (flying pixels)
    depth_outlier_mad: float = 4.0  # drop depths farther than this many robust sigmas from the median ...
    depth_outlier_min_m: float = 0.10  # ... but never closer than this
    max_depth_m: float = 3.0
    min_points: int = 40  # a frame with fewer object points (after voxelling) is not registered
    min_model_points: int = 200  # the model starts at the first frame with at least this many points
    depth_noise_per_z2: float = 1.7  # stereo depth noise model sigma ~ sigma0 + k z^2 / f (k in px, z in m)
    depth_noise_sigma0_m: float = 0.001
    # --- model and ICP
    model_voxel_m: float = 0.004  # frame clouds and the model are voxel-averaged at this size
    normal_neighbours: int = 16
    max_icp_points: int = 2000
    icp_iterations: int = 30
    icp_max_correspondence_m: float = 0.03
    icp_min_correspondence_m: float = 0.008
    huber_m: float = 0.004
    inlier_m: float = 0.01
    min_fitness: float = 0.5  # fraction of points within inlier_m after ICP, else fall back
    degenerate_eigenvalue: float = 0.03  # normalised eigenvalue below which a direction keeps the prior
    max_correction_m: float = 0.05  # ICP moving the object farther than this from the prediction: reject
    max_correction_deg: float = 25.0
    keyframe_novel_m: float = 0.008
    keyframe_novel_fraction: float = 0.15
    symmetry_axis_obj: tuple[float, float, float] = (0.0, 0.0, 1.0)  # symmetric objects spin about this
    # --- motion prior
    grasp_closure_min: float = 0.4  # gripper closure (0 open .. 1 closed) counted as holding
    near_hand_m: float = 0.06  # end-effector frame within this of the object's model: it is held
    # --- fusion
    voxel_m: float = 0.0025
    max_voxels: int = 1_000_000  # the voxel grows beyond voxel_m for large objects to stay below this
    trunc_voxels: float = 4.0
    pad_m: float = 0.02
    max_fused_frames: int = 40  # fuse at most this many registered frames (evenly spread, keyframes first)
    mesh_min_weight: float = 2.0
    mesh_keep_components: int | None = 1
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("model_voxel_m", "voxel_m", "inlier_m", "huber_m", "icp_min_correspondence_m", "pad_m")
        problems = [f"{name} must be > 0" for name in positive if getattr(self, name) <= 0]
        if self.icp_max_correspondence_m < self.icp_min_correspondence_m:
            problems.append("icp_max_correspondence_m must be >= icp_min_correspondence_m")
        if self.max_fused_frames < 1:
            problems.append("max_fused_frames must be >= 1")
        if self.min_points < 6 or self.min_model_points < self.min_points:
            problems.append("min_points must be >= 6 (ICP needs them) and min_model_points >= min_points")
        if problems:
            raise ObjectReconstructionError(f"invalid ObjectReconstructionConfig: {'; '.join(problems)}")

    @classmethod
    def from_spec(cls, spec: ReconstructionSpec, seed: int) -> ObjectReconstructionConfig:
        """The object settings of the task spec's ``reconstruction`` section; ``seed`` seeds the tracker."""
        return cls(voxel_m=spec.object_voxel_m, seed=seed)
