"""Foreground object reconstruction from one demo: per contact segment, track the manipulated object's
6-DoF pose from masked RGB-D in every camera, fuse it into an object-frame TSDF, extract a coloured mesh.

Frames
------
* ``odom``: the bundle's odometry frame (z up, metres; see :mod:`services.reconstruction.camera_poses`).
  Camera poses ``T_odom_cam`` come from forward kinematics plus recorded odometry, cameras in the OpenCV
  optical convention (x right, y down, z forward). Odometry drifts over a demo, but within one contact
  segment the base barely moves, so the drift is (nearly) a constant offset there.
* ``obj`` (one per contact segment): origin at the centroid of the object's points at the segment's first
  tracked frame (the first with ``min_model_points`` points), axes parallel to ``odom`` (z up). Poses
  are ``T_odom_obj`` (N, 4, 4), one per frame of the segment; the mesh and the tracking model live in
  ``obj``. A rotationally symmetric object is taken
  to be symmetric about ``obj``'s z axis (it stands upright at its first frame, e.g. a can on a table).

Tracking
--------
Each frame's object pixels (mask eroded by ``mask_erode_px``, flying pixels at depth edges and depth
outliers rejected) from all cameras are back-projected into ``odom`` and voxel-averaged. Point-to-plane
ICP (:mod:`services.reconstruction.icp`: Huber weights, shrinking correspondence gate, degenerate
directions left at the prediction) aligns them to a model that grows at keyframes: a frame whose points
are largely new surface (``keyframe_novel_fraction`` farther than ``keyframe_novel_m`` from the model)
adds those new points, so the model is never re-registered frame to frame and drift stays bounded.

The initial guess is a motion prior: while an acting arm's gripper is closed (``grasp_closure_min``) and
its end-effector frame is within ``near_hand_m`` of the object's model, the object moves rigidly with
the end effector, ``T_odom_obj(t) = T_odom_ee(t) inv(T_odom_ee(t-1)) T_odom_obj(t-1)`` (FK of the arm's
registry ``ee_frame`` on the recorded joints and odometry); otherwise it is predicted static. ICP keeps
the prediction along the directions the geometry leaves ill-conditioned (a face seen alone cannot fix
its in-plane slide; such frames count as ``partially_constrained_frames``). A frame falls back to the
prediction entirely when it has too few object points (``no_points``), no direction is constrained
(``ill_conditioned``), its ICP fitness is poor (``poor_fitness``) or ICP jumps farther from the
prediction than a gate (``jump``); the report counts each reason. Rotation about a symmetric object's
axis is unobservable from geometry and is never estimated: it comes from the prior.

Parts
-----
The tracker (:func:`track_rigid_part`) works on one rigid part given its points per frame, so an
articulated object can later be tracked part by part from per-part masks; :class:`ObjectTrack` holds a
list of :class:`PartTrack` (one for a rigid object).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from services.demo.reader import Bundle
from services.demo.schema import Segment
from services.geometry.transforms import invert
from services.reconstruction.camera_poses import (
    base_trajectory,
    camera_trajectories,
    joints_in_model_order,
)
from services.reconstruction.icp import (
    ICPResult,
    estimate_normals,
    point_to_plane_icp,
    rotation_angle_deg,
    transform_points,
)
from services.reconstruction.object_config import (
    FALLBACK_REASONS,
    FrameStatus,
    ObjectReconstructionConfig,
    ObjectReconstructionError,
)
from services.reconstruction.object_points import CameraView, FrameCloud, frame_cloud, object_pixels
from services.reconstruction.self_mask import intrinsics_matrix
from services.reconstruction.tsdf import TSDFVolume, extract_mesh
from services.robots.model import FloatArray, Robot

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

# ---------------------------------------------------------------------------------------------------------
# motion prior


def ee_trajectories(
    bundle: Bundle, robot: Robot, frames: Sequence[int] | IntArray, arms: Sequence[str]
) -> dict[str, FloatArray]:
    """``T_odom_ee`` (N, 4, 4) of each arm's registry end-effector frame (``ee_frame``) at ``frames``:
    recorded odometry ``T_odom_base`` times forward kinematics on the recorded joints."""
    unknown = [a for a in arms if a not in robot.spec.arms]
    if unknown:
        raise ObjectReconstructionError(
            f"arm(s) {', '.join(unknown)} are not arms of robot {robot.id!r} ({sorted(robot.spec.arms)}); "
            "fix the segment's arms in the manifest"
        )
    idx = np.asarray(frames, dtype=np.int64).reshape(-1)
    joints = joints_in_model_order(robot, bundle.states)[idx]
    T_odom_base = base_trajectory(bundle.states.base[idx])
    fids = {a: robot.frame_id(robot.spec.arms[a].ee_frame) for a in arms}
    out = {a: np.empty((len(idx), 4, 4)) for a in arms}
    data = robot.new_data()
    q = robot.q((0.0, 0.0, 0.0), robot.neutral_joints())
    for n, joint_values in enumerate(joints):
        q[4:] = joint_values
        pin.forwardKinematics(robot.model, data, q)
        for a, fid in fids.items():
            out[a][n] = T_odom_base[n] @ pin.updateFramePlacement(robot.model, data, fid).homogeneous
    return out


@dataclass(frozen=True)
class MotionPrior:
    """What moves a part between frames: per acting arm, ``T_odom_ee`` (N, 4, 4) and ``closed`` (N,) bool
    (gripper closure at least the grasp threshold). Empty dicts mean a static prior."""

    T_odom_ee: dict[str, FloatArray] = field(default_factory=dict)
    closed: dict[str, BoolArray] = field(default_factory=dict)

    def predict(
        self, i_from: int, i_to: int, T_odom_part: FloatArray, points_part: FloatArray, near_m: float
    ) -> tuple[FloatArray, str | None]:
        """``T_odom_part`` at frame index ``i_to`` predicted from frame ``i_from`` (adjacent frames,
        either direction): rigid with the nearest arm that holds the part at both frames (gripper closed
        and its end effector within ``near_m`` of the part's points ``points_part``, part frame) at
        ``i_from``, else static. Returns the prediction and the arm used (None: static)."""
        best: tuple[float, str] | None = None
        if self.T_odom_ee and len(points_part):
            p_odom = transform_points(T_odom_part, points_part)
            for arm, T_ee in self.T_odom_ee.items():
                held = self.closed[arm]
                if not (held[i_from] and held[i_to]):
                    continue
                d = float(np.min(np.linalg.norm(p_odom - T_ee[i_from, :3, 3], axis=1)))
                if d <= near_m and (best is None or d < best[0]):
                    best = (d, arm)
        if best is None:
            return T_odom_part, None
        T_ee = self.T_odom_ee[best[1]]
        return T_ee[i_to] @ invert(T_ee[i_from]) @ T_odom_part, best[1]


# ---------------------------------------------------------------------------------------------------------
# model and tracker


class PartModel:
    """The growing model of one rigid part in its own frame: ``points`` (M, 3), unit ``normals`` (M, 3)
    (oriented towards the cameras that saw them), ``viewpoints`` (M, 3), and a KD-tree over the points."""

    def __init__(self, points: FloatArray, viewpoints: FloatArray, k: int):
        self.k = k
        self.points = np.asarray(points, dtype=np.float64)
        self.viewpoints = np.asarray(viewpoints, dtype=np.float64)
        self._refresh()

    def _refresh(self) -> None:
        self.tree = cKDTree(self.points)
        self.normals = estimate_normals(self.points, self.k, self.viewpoints, tree=self.tree)

    def novel(self, points: FloatArray, novel_m: float) -> BoolArray:
        """Which ``points`` (part frame) lie farther than ``novel_m`` from the model."""
        d, _ = self.tree.query(points, k=1, distance_upper_bound=novel_m)
        return np.asarray(~np.isfinite(d), dtype=bool)

    def add(self, points: FloatArray, viewpoints: FloatArray) -> None:
        self.points = np.concatenate([self.points, points])
        self.viewpoints = np.concatenate([self.viewpoints, viewpoints])
        self._refresh()


@dataclass
class PartTrack:
    """One rigid part's track over a segment: ``frames`` (N,) bundle frame indices, ``T_odom_part``
    (N, 4, 4), per-frame ``status`` (``"icp"`` registered, else the fallback reason or ``"untracked"``
    before the first frame with points), ``icp_rms_m`` / ``fitness`` (N,) (NaN where no ICP ran),
    ``prior_arm`` (N,) (the arm the prior moved the part with, ``""`` static), the model ``points_part``
    (M, 3) and ``normals_part`` in the part frame, keyframe indices, ``mesh`` (part frame, filled by
    fusion) and a ``report``."""

    name: str
    frames: IntArray
    T_odom_part: FloatArray
    status: list[FrameStatus]
    icp_rms_m: FloatArray
    fitness: FloatArray
    prior_arm: list[str]
    points_part: FloatArray
    normals_part: FloatArray
    keyframes: list[int]
    mesh: trimesh.Trimesh | None = None
    report: dict[str, Any] = field(default_factory=dict)


def _translation(p: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def track_rigid_part(
    name: str,
    frames: Sequence[int] | IntArray,
    clouds: Sequence[FrameCloud | None],
    prior: MotionPrior,
    cfg: ObjectReconstructionConfig,
    symmetric: bool = False,
) -> PartTrack:
    """Track one rigid part through ``frames`` from its per-frame ``clouds`` (None: no usable points).

    Returns ``T_odom_part`` for every frame: the part frame has its origin at the centroid of the points
    of the first cloud with at least ``cfg.min_model_points`` points (which starts the model), axes
    parallel to ``odom``. Frames before it get the prior propagated backwards from it. ``symmetric``
    locks the rotation about ``cfg.symmetry_axis_obj`` (part frame) to the prior. See the module
    docstring for the prior, keyframes and fallbacks. Raises :class:`ObjectReconstructionError` when no
    frame has enough points.
    """
    idx = np.asarray(frames, dtype=np.int64).reshape(-1)
    n = len(idx)
    if len(clouds) != n:
        raise ObjectReconstructionError(f"{len(clouds)} clouds for {n} frames: pass one (or None) per frame")
    big_enough = [c is not None and len(c.points_odom) >= cfg.min_model_points for c in clouds]
    first = next((i for i, ok in enumerate(big_enough) if ok), None)
    if first is None:
        raise ObjectReconstructionError(
            f"part {name!r} has no frame with at least {cfg.min_model_points} object points with depth in "
            f"frames [{idx[0] if n else 0}, {idx[-1] + 1 if n else 0}); record its masks (and depth) in some "
            "camera, or lower min_model_points"
        )
    rng = np.random.default_rng(cfg.seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    status: list[FrameStatus] = ["untracked"] * n
    rms = np.full(n, np.nan)
    fit = np.full(n, np.nan)
    prior_arm = [""] * n
    ill = 0
    c0 = clouds[first]
    assert c0 is not None
    centre = c0.points_odom.mean(axis=0)
    T[first] = _translation(centre)
    model = PartModel(c0.points_odom - centre, c0.viewpoints_odom - centre, cfg.normal_neighbours)
    status[first] = "icp"
    keyframes = [first]
    locked = [cfg.symmetry_axis_obj] if symmetric else None
    t_icp = 0.0
    for i in range(first + 1, n):
        T_pred, arm = prior.predict(i - 1, i, T[i - 1], model.points, cfg.near_hand_m)
        prior_arm[i] = arm or ""
        cloud = clouds[i]
        if cloud is None:
            T[i], status[i] = T_pred, "no_points"
            continue
        pts, w = cloud.points_odom, cloud.weights
        if len(pts) > cfg.max_icp_points:
            pick = rng.choice(len(pts), cfg.max_icp_points, replace=False)
            pts, w = pts[pick], w[pick]
        t0 = time.perf_counter()
        res: ICPResult = point_to_plane_icp(
            pts,
            model.points,
            model.normals,
            invert(T_pred),
            target_tree=model.tree,
            source_weights=w,
            max_iterations=cfg.icp_iterations,
            max_correspondence_m=cfg.icp_max_correspondence_m,
            min_correspondence_m=cfg.icp_min_correspondence_m,
            huber_m=cfg.huber_m,
            inlier_m=cfg.inlier_m,
            degenerate_eigenvalue=cfg.degenerate_eigenvalue,
            locked_rotation_axes=locked,
        )
        t_icp += time.perf_counter() - t0
        rms[i], fit[i] = res.rms_m, res.fitness
        T_est = invert(res.T_target_source)
        centroid = model.points.mean(axis=0)
        jump_m = float(np.linalg.norm(transform_points(T_est, centroid) - transform_points(T_pred, centroid)))
        jump_deg = float(rotation_angle_deg(T_est[:3, :3] @ T_pred[:3, :3].T))
        if res.degenerate_directions >= (5 if symmetric else 6):
            T[i], status[i] = T_pred, "ill_conditioned"
            continue
        if res.fitness < cfg.min_fitness:
            T[i], status[i] = T_pred, "poor_fitness"
            continue
        if jump_m > cfg.max_correction_m or jump_deg > cfg.max_correction_deg:
            T[i], status[i] = T_pred, "jump"
            continue
        T[i], status[i] = T_est, "icp"
        ill += int(res.degenerate_directions > 0)
        T_part_odom = res.T_target_source
        # new surface? test the ICP sample first (cheap), then take every new point of the frame
        novel_fraction = model.novel(transform_points(T_part_odom, pts), cfg.keyframe_novel_m).mean()
        if novel_fraction > cfg.keyframe_novel_fraction:
            p_part = transform_points(T_part_odom, cloud.points_odom)
            new = model.novel(p_part, cfg.keyframe_novel_m)
            model.add(p_part[new], transform_points(T_part_odom, cloud.viewpoints_odom[new]))
            keyframes.append(i)
    for i in range(first - 1, -1, -1):  # before the part was first seen: the prior, backwards
        T[i], arm = prior.predict(i + 1, i, T[i + 1], model.points, cfg.near_hand_m)
        prior_arm[i] = arm or ""
    counts = {s: status.count(s) for s in ("icp", *FALLBACK_REASONS, "untracked")}
    ok = np.isfinite(rms) & np.array([s == "icp" for s in status])
    report = {
        "frames": n,
        "registered_frames": counts["icp"],
        "fallback_frames": {s: counts[s] for s in FALLBACK_REASONS},
        "untracked_frames": counts["untracked"],
        "partially_constrained_frames": ill,
        "prior_frames": {a: prior_arm.count(a) for a in sorted(set(prior_arm) - {""})},
        "keyframes": len(keyframes),
        "model_points": len(model.points),
        "icp_rms_median_m": float(np.median(rms[ok])) if ok.any() else float("nan"),
        "icp_fitness_median": float(np.median(fit[ok])) if ok.any() else float("nan"),
        "icp_s": round(t_icp, 3),
    }
    return PartTrack(
        name, idx, T, status, rms, fit, prior_arm, model.points, model.normals, keyframes, report=report
    )


# ---------------------------------------------------------------------------------------------------------
# fusion


def fusion_frames(track: PartTrack, max_frames: int) -> list[int]:
    """Indices (into ``track.frames``) of the frames to fuse: the registered (``"icp"``) frames, thinned to
    at most ``max_frames`` evenly spread ones with the keyframes kept first (they hold the new surface)."""
    registered = [i for i, s in enumerate(track.status) if s == "icp"]
    if len(registered) <= max_frames:
        return registered
    keys = [i for i in track.keyframes if track.status[i] == "icp"][:max_frames]
    rest = [i for i in registered if i not in set(keys)]
    n_more = max_frames - len(keys)
    picks = [rest[int(j)] for j in np.linspace(0, len(rest) - 1, n_more).round()] if n_more > 0 else []
    return sorted(set(keys) | set(picks))


def fuse_part(
    track: PartTrack, views: Iterable[tuple[int, list[CameraView]]], cfg: ObjectReconstructionConfig
) -> trimesh.Trimesh:
    """Fuse a part's views into a TSDF in the part frame and extract its mesh.

    ``views`` yields ``(i, views)`` with ``i`` an index into ``track.frames`` (normally the
    :func:`fusion_frames`); each camera view is integrated with ``T_part_cam = inv(T_odom_part)
    T_odom_cam`` and every non-object pixel ignored. The volume spans the model's points (0.5-99.5
    percentiles) padded by ``cfg.pad_m``; its voxel is ``cfg.voxel_m``, grown when needed to stay under
    ``cfg.max_voxels``. Returns a vertex-coloured mesh in the part frame (marching cubes over voxels
    seen at least ``cfg.mesh_min_weight`` times, the largest ``cfg.mesh_keep_components``), with the
    fusion figures in ``mesh.metadata["fusion"]``.
    """
    t0 = time.perf_counter()
    lo = np.percentile(track.points_part, 0.5, axis=0) - cfg.pad_m
    hi = np.percentile(track.points_part, 99.5, axis=0) + cfg.pad_m
    voxel = max(cfg.voxel_m, float(np.prod(hi - lo) / cfg.max_voxels) ** (1.0 / 3.0))
    volume = TSDFVolume(lo, hi, voxel_m=voxel, trunc_m=cfg.trunc_voxels * voxel, max_depth_m=cfg.max_depth_m)
    fused = 0
    for i, frame_views in views:
        T_part_odom = invert(track.T_odom_part[i])
        for view in frame_views:
            if not view.keep.any() or view.rgb is None:
                continue
            # integrate the object's bounding box only (a crop is a pinhole with a shifted principal
            # point), so the frustum test skips the voxels that project elsewhere
            rows, cols = np.flatnonzero(view.keep.any(axis=1)), np.flatnonzero(view.keep.any(axis=0))
            box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            K_box = view.K.copy()
            K_box[0, 2] -= cols[0]
            K_box[1, 2] -= rows[0]
            keep = view.keep[box]
            depth = np.where(keep, view.depth_m[box], np.float32(0.0))
            volume.integrate(depth, view.rgb[box], K_box, T_part_odom @ view.T_odom_cam, ignore=~keep)
        fused += 1
    mesh = extract_mesh(
        volume, min_weight=cfg.mesh_min_weight, keep_largest_components=cfg.mesh_keep_components
    )
    mesh.metadata["fusion"] = {
        "voxel_m": voxel,
        "volume_dims": list(volume.dims),
        "fused_frames": fused,
        "integrate_s": round(volume.integrate_s, 3),
        "fuse_s": round(time.perf_counter() - t0, 3),
    }
    return mesh


# ---------------------------------------------------------------------------------------------------------
# bundle-level API


@dataclass
class ObjectTrack:
    """The reconstruction of the object of one contact segment.

    ``frames`` (N,) the segment's bundle frames; ``T_odom_obj`` (N, 4, 4) object-to-odom poses (object
    frame: origin at the first tracked frame's object-point centroid, axes parallel to odom); ``mesh``
    vertex-coloured, object frame; ``points_obj`` the tracking model (M, 3), object frame; ``parts`` the
    rigid parts (one for a rigid object, its part frame is the object frame); ``report``: per-reason
    fallback counts, ICP rms/fitness, keyframes, fusion figures and ``timings_s``.
    """

    name: str
    segment_index: int
    label: str
    arms: list[str]
    symmetric: bool
    frames: IntArray
    T_odom_obj: FloatArray
    mesh: trimesh.Trimesh
    points_obj: FloatArray
    parts: list[PartTrack]
    report: dict[str, Any]


def _cameras(bundle: Bundle, cfg: ObjectReconstructionConfig) -> list[str]:
    names = list(cfg.cameras) if cfg.cameras is not None else list(bundle.manifest.cameras)
    unknown = [c for c in names if c not in bundle.manifest.cameras]
    if unknown:
        raise ObjectReconstructionError(
            f"no camera(s) {', '.join(unknown)} in the bundle; use some of {sorted(bundle.manifest.cameras)}"
        )
    with_depth = [c for c in names if bundle.has_depth(c)]
    if not with_depth:
        raise ObjectReconstructionError(
            f"none of the cameras {names} has depth: object reconstruction needs RGB-D"
        )
    return with_depth


def _segment_views(
    bundle: Bundle,
    obj: str,
    frames: IntArray,
    cameras: list[str],
    T_odom_cam: dict[str, FloatArray],
    cfg: ObjectReconstructionConfig,
    with_rgb: bool,
    indices: Iterable[int] | None = None,
) -> Iterator[tuple[int, list[CameraView]]]:
    """``(i, views)`` for the segment positions ``indices`` (default: all) of ``frames``."""
    K = {c: intrinsics_matrix(bundle.manifest.cameras[c]) for c in cameras}
    for i in range(len(frames)) if indices is None else indices:
        k = int(frames[i])
        views = []
        for cam in cameras:
            mask = bundle.mask(cam, obj, k)
            if mask is None or not mask.any():
                continue
            keep, depth = object_pixels(mask, bundle.depth_m(cam, k), cfg)
            if not keep.any():
                continue
            rgb = bundle.rgb(cam, k) if with_rgb else None
            views.append(CameraView(cam, keep, depth, rgb, K[cam], T_odom_cam[cam][i]))
        yield i, views


OdomCorrection = Callable[[IntArray], FloatArray]


def reconstruct_segment(
    bundle: Bundle,
    robot: Robot,
    segment_index: int,
    cfg: ObjectReconstructionConfig | None = None,
    odom_correction: OdomCorrection | None = None,
) -> ObjectTrack:
    """Reconstruct the object of contact segment ``segment_index`` of the manifest (see the module
    docstring for frames and method). ``odom_correction(frames)`` (N, 4, 4), when given, is the drift
    correction ``C`` of the recorded odometry at those frames (``T_odom_base = C @ T_odom_base_recorded``,
    e.g. from the background's pose refinement), applied to every camera and end-effector pose so that
    the object sits in the same frame as the drift-corrected scene. Raises
    :class:`ObjectReconstructionError` for a segment that is not a contact segment, an object the
    manifest does not list, or an object without masked depth in any frame of the segment."""
    cfg = cfg or ObjectReconstructionConfig()
    m = bundle.manifest
    if not 0 <= segment_index < len(m.segments):
        raise ObjectReconstructionError(
            f"segment {segment_index} does not exist (the manifest has {len(m.segments)} segments)"
        )
    seg: Segment = m.segments[segment_index]
    if seg.kind != "contact" or seg.object is None:
        raise ObjectReconstructionError(f"segment {segment_index} ({seg.label!r}) is not a contact segment")
    info = {o.name: o for o in m.objects}
    if seg.object not in info:
        raise ObjectReconstructionError(
            f"contact segment {segment_index} names object {seg.object!r}, which manifest.objects does not "
            f"list ({sorted(info)}); add it there"
        )
    t_start = time.perf_counter()
    cameras = _cameras(bundle, cfg)
    frames = np.arange(seg.start, seg.end, dtype=np.int64)
    T_odom_cam = camera_trajectories(bundle, robot, frames=frames, cameras=cameras)
    T_odom_ee = ee_trajectories(bundle, robot, frames, seg.arms)
    if odom_correction is not None:
        C = odom_correction(frames)
        T_odom_cam = {c: C @ T for c, T in T_odom_cam.items()}
        T_odom_ee = {a: C @ T for a, T in T_odom_ee.items()}
    closed = {
        a: np.asarray(bundle.states.grippers[a][frames] >= cfg.grasp_closure_min, dtype=bool)
        if a in bundle.states.grippers
        else np.zeros(len(frames), dtype=bool)
        for a in seg.arms
    }
    prior = MotionPrior(T_odom_ee, closed)
    t_poses = time.perf_counter()
    clouds: list[FrameCloud | None] = []
    pixels = {c: 0 for c in cameras}
    for _, views in _segment_views(bundle, seg.object, frames, cameras, T_odom_cam, cfg, with_rgb=False):
        cloud = frame_cloud(views, cfg)
        clouds.append(cloud)
        for v in views:
            pixels[v.camera] += int(v.keep.sum())
    t_read = time.perf_counter()
    if all(c is None for c in clouds):
        raise ObjectReconstructionError(
            f"object {seg.object!r} has no masked pixels with depth (at least {cfg.min_points} points) in "
            f"any of the cameras {cameras} during contact segment {segment_index} [{seg.start}, {seg.end}); "
            "record its masks in at least one RGB-D camera (RecordConfig.mask_cameras / masks/<object>/)"
        )
    symmetric = bool(info[seg.object].symmetric)
    part = track_rigid_part(seg.object, frames, clouds, prior, cfg, symmetric=symmetric)
    t_track = time.perf_counter()
    fuse_at = fusion_frames(part, cfg.max_fused_frames)
    fuse_views = _segment_views(
        bundle, seg.object, frames, cameras, T_odom_cam, cfg, with_rgb=True, indices=fuse_at
    )
    part.mesh = fuse_part(part, fuse_views, cfg)
    t_fuse = time.perf_counter()
    report = dict(part.report)
    report.update(
        object=seg.object,
        symmetric=symmetric,
        cameras=cameras,
        object_pixels_per_frame={c: round(p / len(frames)) for c, p in pixels.items()},
        mesh_vertices=len(part.mesh.vertices),
        mesh_faces=len(part.mesh.faces),
        fusion=part.mesh.metadata["fusion"],
        timings_s={
            "poses": round(t_poses - t_start, 3),
            "read_points": round(t_read - t_poses, 3),
            "track": round(t_track - t_read, 3),
            "fuse": round(t_fuse - t_track, 3),
            "total": round(t_fuse - t_start, 3),
        },
    )
    part.report = report
    return ObjectTrack(
        name=seg.object,
        segment_index=segment_index,
        label=seg.label,
        arms=list(seg.arms),
        symmetric=symmetric,
        frames=frames,
        T_odom_obj=part.T_odom_part,
        mesh=part.mesh,
        points_obj=part.points_part,
        parts=[part],
        report=report,
    )


def reconstruct_objects(
    bundle: Bundle,
    robot: Robot,
    cfg: ObjectReconstructionConfig | None = None,
    odom_correction: OdomCorrection | None = None,
) -> list[ObjectTrack]:
    """One :class:`ObjectTrack` per contact segment of the bundle (in segment order; only the objects in
    ``cfg.objects`` when set). Poses are ``T_odom_obj`` in the bundle's odometry frame, meshes in each
    segment's object frame (see the module docstring); ``odom_correction`` as in
    :func:`reconstruct_segment`. Raises :class:`ObjectReconstructionError` when a
    segment's object has no masked depth, or ``cfg.objects`` names an object no contact segment has."""
    cfg = cfg or ObjectReconstructionConfig()
    segs = [
        i
        for i, s in enumerate(bundle.manifest.segments)
        if s.kind == "contact" and (cfg.objects is None or s.object in cfg.objects)
    ]
    if cfg.objects is not None:
        have = {bundle.manifest.segments[i].object for i in segs}
        missing = [o for o in cfg.objects if o not in have]
        if missing:
            raise ObjectReconstructionError(
                f"no contact segment acts on {', '.join(missing)}; the bundle's contact objects are "
                f"{sorted({s.object for s in bundle.manifest.segments if s.object})}"
            )
    return [reconstruct_segment(bundle, robot, i, cfg, odom_correction) for i in segs]
