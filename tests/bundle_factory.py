"""Build small, valid demo bundles for tests, with the ground truth that went into them.

``make_bundle(tmp_path / "b")`` writes a tiago_dual bundle: cameras ``head``
(32x24, H.264 video, depth, PNG masks) and ``right_wrist`` (32x24, PNG frames,
depth, RLE masks), 12 frames at 10 fps, one navigation segment ``[0, 6)`` and
one contact segment ``[6, 12)`` of the right arm on ``bottle``, with a mask of
the bottle in every contact frame of both cameras.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from services.demo import schema
from services.demo.schema import CameraInfo, Intrinsics, Manifest, Mount, ObjectInfo, Segment
from services.demo.states import StatesTable
from services.demo.writer import BundleWriter
from services.robots.model import load_robot

ROBOT = "tiago_dual"
WIDTH, HEIGHT = 32, 24


@dataclass
class FactoryBundle:
    """A written bundle and the exact arrays written into it (frame-major)."""

    path: Path
    manifest: Manifest
    states: StatesTable
    rgb: dict[str, NDArray[np.uint8]] = field(default_factory=dict)  # camera -> (N, H, W, 3)
    depth_mm: dict[str, NDArray[np.uint16]] = field(default_factory=dict)  # camera -> (N, H, W)
    masks: dict[tuple[str, str], dict[int, NDArray[np.bool_]]] = field(default_factory=dict)


def camera_info(
    frame: str,
    rgb: Literal["video", "frames"],
    mask_format: Literal["png", "rle"],
    depth: bool = True,
    width: int = WIDTH,
    height: int = HEIGHT,
) -> CameraInfo:
    return CameraInfo(
        width=width,
        height=height,
        intrinsics=Intrinsics(fx=30.0, fy=30.0, cx=width / 2, cy=height / 2),
        mount=Mount(frame=frame),
        rgb=rgb,
        depth=depth,
        mask_format=mask_format,
    )


def make_manifest(
    n_frames: int = 12,
    fps: float = 10.0,
    head_rgb: Literal["video", "frames"] = "video",
    head_masks: Literal["png", "rle"] = "png",
) -> Manifest:
    robot = load_robot(ROBOT)
    half = n_frames // 2
    return Manifest(
        robot_id=ROBOT,
        task_instruction="pick up the bottle from the table",
        fps=fps,
        n_frames=n_frames,
        joint_names=list(robot.joint_names),
        arms=["right", "left"],
        cameras={
            "head": camera_info("xtion_rgb_optical_frame", head_rgb, head_masks),
            "right_wrist": camera_info("wrist_right_ft_tool_link", "frames", "rle"),
        },
        head_camera="head",
        objects=[ObjectInfo(name="bottle"), ObjectInfo(name="table", description="support surface")],
        segments=[
            Segment(kind="navigation", start=0, end=half, label="approach the table"),
            Segment(kind="contact", start=half, end=n_frames, arms=["right"], object="bottle", label="grasp"),
        ],
        source={"recorder": "tests/bundle_factory.py"},
    )


def make_states(manifest: Manifest) -> StatesTable:
    """Neutral posture with the right arm's first joint and the torso moving within limits."""
    robot = load_robot(manifest.robot_id)
    n = manifest.n_frames
    s = np.linspace(0.0, 1.0, n)
    joints = np.tile(robot.neutral_joints(), (n, 1))
    joints[:, robot.joint_index("arm_right_1_joint")] = 0.5 * np.sin(np.pi * s)
    joints[:, robot.joint_index("torso_lift_joint")] = 0.1 + 0.2 * s
    base = np.stack([1.5 * s, 0.25 * s**2, 0.3 * s - 0.1], axis=1)
    right = np.clip((np.arange(n) - n // 2) / max(1, n // 4), 0.0, 1.0)
    return StatesTable(
        joint_names=list(manifest.joint_names),
        timestamps=np.arange(n) / manifest.fps,
        base=base,
        joints=joints,
        grippers={"right": right, "left": np.zeros(n)},
    )


def smooth_rgb(n: int, height: int, width: int, seed: int = 0) -> NDArray[np.uint8]:
    """Frames an H.264 encoder reproduces closely: colour gradients plus a moving bright square."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    out = np.empty((n, height, width, 3), dtype=np.uint8)
    phase = rng.uniform(0, 2 * np.pi, 3)
    for i in range(n):
        img = np.stack(
            [
                128 + 60 * np.sin(xx / width * 2 * np.pi + phase[0] + 0.2 * i),
                128 + 60 * np.cos(yy / height * 2 * np.pi + phase[1]),
                100 + 3 * i + 0 * xx,
            ],
            axis=2,
        )
        x0 = 2 + i % (width - 10)
        img[8:16, x0 : x0 + 8] = 230
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def object_masks(n: int, height: int, width: int) -> NDArray[np.bool_]:
    masks = np.zeros((n, height, width), dtype=bool)
    for i in range(n):
        masks[i, 6 : 6 + 8 + i % 4, 4 + i : 14 + i] = True
    return masks


def make_bundle(
    out_dir: Path,
    *,
    n_frames: int = 12,
    head_rgb: Literal["video", "frames"] = "video",
    head_masks: Literal["png", "rle"] = "png",
    seed: int = 0,
) -> FactoryBundle:
    """Write a valid bundle to ``out_dir`` and return it with its ground truth."""
    manifest = make_manifest(n_frames=n_frames, head_rgb=head_rgb, head_masks=head_masks)
    states = make_states(manifest)
    rng = np.random.default_rng(seed)
    fb = FactoryBundle(path=out_dir, manifest=manifest, states=states)
    with BundleWriter(out_dir, manifest) as writer:
        for k, (name, cam) in enumerate(manifest.cameras.items()):
            fb.rgb[name] = smooth_rgb(n_frames, cam.height, cam.width, seed=seed + k)
            depth = rng.integers(300, 6000, size=(n_frames, cam.height, cam.width), dtype=np.uint16)
            depth[:, :2, :3] = 0  # no reading
            fb.depth_mm[name] = depth
            masks = object_masks(n_frames, cam.height, cam.width)
            fb.masks[(name, "bottle")] = {}
            for i in range(n_frames):
                writer.write_rgb(name, i, fb.rgb[name][i])
                writer.write_depth(name, i, depth[i])
            for seg in manifest.segments:
                if seg.kind == "contact" and seg.object is not None:
                    for i in range(seg.start, seg.end):
                        writer.write_mask(name, seg.object, i, masks[i])
                        fb.masks[(name, seg.object)][i] = masks[i]
        writer.write_states(states)
    return fb


def edit_manifest(path: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    """Rewrite a bundle's manifest JSON through ``edit`` (tests corrupt bundles with it)."""
    raw = json.loads((path / schema.MANIFEST).read_text())
    edit(raw)
    (path / schema.MANIFEST).write_text(json.dumps(raw))


def edit_states(path: Path, edit: Callable[[dict[str, np.ndarray]], object]) -> None:
    """Rewrite a bundle's states table through ``edit`` on its columns."""
    table = pq.read_table(path / schema.STATES)
    cols = {name: table.column(name).to_numpy().copy() for name in table.column_names}
    edit(cols)
    pq.write_table(pa.table(cols), path / schema.STATES)
