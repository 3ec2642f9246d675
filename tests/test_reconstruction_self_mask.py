"""Robot self-masks rendered from recorded joints, checked against the simulated demo.

Ground truth here is (1) the recorded depth (the simulated camera saw the same robot) and (2) the
recorder's own scene re-rendered at the true state, whose segmentation says which pixels really are
robot. Only a subset of frames is rendered (every ``FRAME_STEP``-th).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from services.demo.reader import Bundle, open_bundle
from services.demo.schema import Intrinsics
from services.demo.sim.record import load_ground_truth
from services.demo.sim.render_worker import CameraSetup, FrameJob, RobotScene, WorkerConfig
from services.reconstruction.camera_poses import ReconstructionInputError
from services.reconstruction.self_mask import (
    RobotFrameState,
    SelfMask,
    SelfMasker,
    dilate,
    frame_states,
    visible_robot,
)
from services.robots.model import load_robot

FRAME_STEP = 25
DEPTH_TOL_M = 0.02
WRISTS = {"left_wrist": "left", "right_wrist": "right"}


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@dataclass
class Rendered:
    bundle: Bundle
    frames: list[int]
    states: list[RobotFrameState]
    masker: SelfMasker
    measured: dict[tuple[str, int], SelfMask] = field(default_factory=dict)
    true_joints: dict[tuple[str, int], SelfMask] = field(default_factory=dict)
    gt_robot: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # pixels that are robot
    gt_object: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # pixels of a task object
    ms_per_frame: dict[str, float] = field(default_factory=dict)


def _ground_truth_segmentation(
    bundle: Bundle, gt_dir: Path, frames: list[int], states: list[RobotFrameState], asset_dir: Path
) -> tuple[dict[tuple[str, int], np.ndarray], dict[tuple[str, int], np.ndarray]]:
    """Robot and object pixels from the recorder's scene (layout + robot) posed at the true state."""
    meta, gt = load_ground_truth(gt_dir)
    robot = load_robot(bundle.manifest.robot_id)
    cams = tuple(
        CameraSetup(name, robot.camera(name).model_copy(update={"width": c.width, "height": c.height}))
        for name, c in bundle.manifest.cameras.items()
    )
    cfg = WorkerConfig(
        robot.id, meta["config"]["layout"], meta["config"]["seed"], str(asset_dir), cams, 0, False
    )
    objects = [k.split("/", 1)[1] for k in gt if k.startswith("T_world_obj/")]
    robot_px, object_px = {}, {}
    # EGL allows one live client per process (a second one breaks the first's renders): close this
    # scene before the masker under test starts
    scene = RobotScene(cfg)
    try:
        bodies = {**scene.world.static, **scene.world.objects}
        task_ids = [bodies[o] for o in bundle.manifest.object_names() if o in bodies]
        for f, st in zip(frames, states, strict=True):
            poses = {o: gt[f"T_world_obj/{o}"][f] for o in objects if o in scene.world.objects}
            scene.set_state(FrameJob(f, gt["base_world"][f], gt["joints_true"][f], st.grippers, poses, {}))
            for cam in cams:
                _, _, seg = scene.render_camera(cam, gt[f"T_world_cam/{cam.name}"][f])
                robot_px[cam.name, f] = seg == scene.robot_body
                object_px[cam.name, f] = np.isin(seg, task_ids)
    finally:
        scene.close()
    return robot_px, object_px


@pytest.fixture(scope="module")
def rendered(
    recorded_demo: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Rendered]:
    bundle_dir, gt_dir = recorded_demo
    bundle = open_bundle(bundle_dir)
    robot = load_robot(bundle.manifest.robot_id)
    frames = list(range(0, bundle.n_frames, FRAME_STEP))
    states = frame_states(bundle, robot, frames)
    gt_robot, gt_object = _ground_truth_segmentation(
        bundle, gt_dir, frames, states, tmp_path_factory.mktemp("selfmask-scene")
    )
    _, gt = load_ground_truth(gt_dir)
    with SelfMasker(robot, bundle.manifest.cameras) as masker:
        out = Rendered(bundle, frames, states, masker, gt_robot=gt_robot, gt_object=gt_object)
        for cam in bundle.manifest.cameras:
            t0 = time.perf_counter()
            for f, st in zip(frames, states, strict=True):
                out.measured[cam, f] = masker.masks(st, cam)
            out.ms_per_frame[cam] = (time.perf_counter() - t0) / len(frames) * 1e3
            for f, st in zip(frames, states, strict=True):
                out.true_joints[cam, f] = masker.masks(
                    RobotFrameState(gt["joints_true"][f], st.grippers), cam
                )
        print(
            "self-mask render ms/frame:",
            {c: round(v, 1) for c, v in out.ms_per_frame.items()},
            "egl" if masker.uses_egl else "tiny",
        )
        yield out


def test_wrist_cameras_see_the_hand_in_a_stable_region(rendered: Rendered) -> None:
    for cam, arm in WRISTS.items():
        masks = np.stack([rendered.measured[cam, f].mask for f in rendered.frames])
        always = masks.all(axis=0)
        closures = np.array([st.grippers[arm] for st in rendered.states])
        assert always.mean() > 0.1, cam  # palm and finger roots never leave the image
        assert masks.any(axis=0).mean() < 0.5, cam  # the rest of the view is the scene
        rows = np.flatnonzero(always.any(axis=1))
        print(f"{cam}: always-robot {always.mean():.3f} of the image, rows {rows.min()}..{rows.max()}")
        if arm == "right":  # the right hand grasps the can: open and closed both sampled
            assert closures.min() < 0.05 and closures.max() > 0.95


def test_mask_depth_agrees_with_recorded_depth(rendered: Rendered) -> None:
    """Where the mask says robot and the sensor has a reading, the reading is the rendered robot surface
    (excluding pixels where a held object occludes the hand); it never lies behind the robot."""
    b = rendered.bundle
    for cam in b.manifest.cameras:
        good = total = behind = valid = 0
        for f, st in zip(rendered.frames, rendered.states, strict=True):
            sm = rendered.measured[cam, f]
            d = b.depth_m(cam, f)
            sel = sm.mask & np.isfinite(d)
            behind += int((d[sel] > sm.depth[sel] + DEPTH_TOL_M).sum())
            valid += int(sel.sum())
            if cam in WRISTS and st.grippers[WRISTS[cam]] > 0.05:
                continue  # this hand holds (or closes on) the can, which hides its fingers
            for obj in b.manifest.object_names():
                obj_mask = b.mask(cam, obj, f) if b.has_mask(cam, obj, f) else None
                if obj_mask is not None:
                    sel &= ~obj_mask
            good += int((np.abs(d[sel] - sm.depth[sel]) < DEPTH_TOL_M).sum())
            total += int(sel.sum())
        print(
            f"{cam}: depth within {DEPTH_TOL_M * 100:.0f} cm on {good / total:.4f} of {total} px, "
            f"behind the robot {behind / valid:.4f}"
        )
        assert total > 1000 and good / total >= 0.9, cam
        assert behind / valid < 0.01, cam


def test_no_robot_outside_the_mask(rendered: Rendered) -> None:
    """Outside the mask the camera sees no robot (true segmentation); inside it sees robot or what the
    hand holds."""
    for cam in rendered.bundle.manifest.cameras:
        missed = robot_px = extra = masked = 0
        for f in rendered.frames:
            g, sm = rendered.gt_robot[cam, f], rendered.measured[cam, f]
            missed += int((g & ~dilate(sm, 1).mask).sum())
            robot_px += int(g.sum())
            extra += int((sm.mask & ~g & ~rendered.gt_object[cam, f]).sum())
            masked += int(sm.mask.sum())
        print(
            f"{cam}: robot px outside the 1-px-dilated mask {missed}/{robot_px}, "
            f"masked px neither robot nor held object {extra}/{masked}"
        )
        assert robot_px > 0 and missed / robot_px < 0.002, cam
        assert extra / masked < 0.01, cam


def test_wrong_joints_do_not_explain_the_recorded_depth(rendered: Rendered) -> None:
    """Negative control: the arms 0.2 rad off in the shoulder no longer match the head camera's depth."""
    b, masker, robot = rendered.bundle, rendered.masker, rendered.masker.robot
    good = total = 0
    for f, st in zip(rendered.frames, rendered.states, strict=True):
        if rendered.measured["head", f].mask.mean() < 0.02:
            continue
        joints = st.joints.copy()
        joints[robot.joint_indices(["arm_left_2_joint", "arm_right_2_joint"])] += 0.2
        wrong = masker.masks(RobotFrameState(joints, st.grippers), "head")
        d = b.depth_m("head", f)
        sel = wrong.mask & np.isfinite(d)
        good += int((np.abs(d[sel] - wrong.depth[sel]) < DEPTH_TOL_M).sum())
        total += int(sel.sum())
    assert total > 1000 and good / total < 0.5


def test_head_camera_sees_the_raised_arm_and_measured_joints_match_true_ones(rendered: Rendered) -> None:
    b = rendered.bundle
    contact = [
        f
        for f in rendered.frames
        if any(s.kind == "contact" and s.start <= f < s.end for s in b.manifest.segments)
    ]
    head_fraction = {f: rendered.measured["head", f].mask.mean() for f in contact}
    best = max(head_fraction, key=lambda f: head_fraction[f])
    assert head_fraction[best] > 0.05  # the arm reaching for the can fills part of the head view
    ious = []
    for (cam, f), true_mask in rendered.true_joints.items():
        if true_mask.mask.sum() >= 100:
            ious.append(iou(rendered.measured[cam, f].mask, true_mask.mask))
            assert ious[-1] > 0.9, (cam, f)
    print(
        f"head frame {best}: {head_fraction[best]:.3f} of the image is robot; "
        f"IoU measured vs true joints min {min(ious):.4f} median {np.median(ious):.4f}"
    )


def test_visible_robot_gives_back_held_object_pixels(rendered: Rendered) -> None:
    cam = "right_wrist"
    held = [f for f, st in zip(rendered.frames, rendered.states, strict=True) if st.grippers["right"] > 0.95]
    assert held
    raw, vis = [], []
    for f in held:
        sm, g = rendered.measured[cam, f], rendered.gt_robot[cam, f]
        raw.append(iou(sm.mask, g))
        vis.append(iou(visible_robot(sm, rendered.bundle.depth_m(cam, f), margin_m=0.01), g))
    print(
        f"right wrist holding the can: IoU with true robot pixels raw {np.mean(raw):.3f}, "
        f"visible {np.mean(vis):.3f}"
    )
    assert np.mean(vis) > np.mean(raw)


def test_dilate_grows_the_mask_by_its_margin(rendered: Rendered) -> None:
    sm = rendered.measured["left_wrist", rendered.frames[0]]
    grown = dilate(sm, 3)
    assert np.all(grown.mask >= sm.mask) and grown.mask.sum() > sm.mask.sum()
    assert np.all(grown.depth[sm.mask] <= sm.depth[sm.mask])
    assert np.all(np.isfinite(grown.depth[grown.mask])) and np.all(np.isinf(grown.depth[~grown.mask]))
    from scipy import ndimage

    dist = ndimage.distance_transform_edt(~sm.mask)
    assert dist[grown.mask].max() <= 3.5 and np.all(grown.mask[dist <= 3.0])
    assert dilate(sm, 0) is sm


def test_tiny_renderer_fallback_agrees_with_egl(rendered: Rendered) -> None:
    if not rendered.masker.uses_egl:
        pytest.skip("EGL is not available: the masks under test are TinyRenderer's already")
    b = rendered.bundle
    ious = []
    # one live EGL client per process is fine; TinyRenderer clients may sit beside it
    with SelfMasker(rendered.masker.robot, b.manifest.cameras, renderer="tiny") as tiny:
        for f, st in list(zip(rendered.frames, rendered.states, strict=True))[::3]:
            for cam in b.manifest.cameras:
                ref = rendered.measured[cam, f].mask
                if ref.sum() >= 100:
                    ious.append(iou(tiny.masks(st, cam).mask, ref))
    print(f"TinyRenderer vs EGL mask IoU: mean {np.mean(ious):.3f} min {np.min(ious):.3f}")
    assert np.mean(ious) > 0.95 and np.min(ious) > 0.9


def test_distorted_camera_is_refused(rendered: Rendered) -> None:
    cam = rendered.bundle.manifest.cameras["head"]
    distorted = cam.model_copy(
        update={"intrinsics": Intrinsics(**{**cam.intrinsics.model_dump(), "distortion": (0.1, 0, 0, 0, 0)})}
    )
    with pytest.raises(ReconstructionInputError, match="undistort"):
        SelfMasker(rendered.masker.robot, {"head": distorted}, renderer="tiny")
