"""Typed robot registry entries.

A robot is data: one YAML file per robot under ``registry/`` validated by
:class:`RobotSpec`. Nothing in the engine branches on a robot's name; a new
robot is a new file.

Frames: ``base`` is the planar base frame (URDF ``base_footprint``, z up, x
forward). Camera frames follow the OpenCV optical convention (x right, y down,
z forward).
"""

from __future__ import annotations

import fnmatch
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Offset(_Strict):
    """A fixed rigid offset: translation in metres, rotation as roll-pitch-yaw (radians, XYZ fixed axes)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


class CameraMount(_Strict):
    """Where a camera sits on the robot.

    ``frame`` is a URDF frame; ``offset`` is ``T_frame_cam`` with the camera
    frame in OpenCV optical convention. For a camera already described by the
    URDF (e.g. the head's ``xtion_rgb_optical_frame``) the offset is identity.
    """

    frame: str
    offset: Offset = Offset()
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    hfov_deg: float = Field(gt=1.0, lt=179.0)
    near_m: float = Field(default=0.05, gt=0.0)
    far_m: float = Field(default=8.0, gt=0.0)
    depth_min_m: float = Field(default=0.15, ge=0.0)
    depth_max_m: float = Field(default=6.0, gt=0.0)


class FrameMount(_Strict):
    """A frame the registry adds to the robot's model: ``offset`` is ``T_parent_frame`` from URDF frame
    ``parent`` (e.g. a grasp frame where a URDF has none in the TIAGo convention, docs/robots.md)."""

    parent: str
    offset: Offset = Offset()


class Gripper(_Strict):
    """Gripper as one scalar in [0, 1] (0 open, 1 closed) mapped linearly to hand joints."""

    joints: list[str]
    open: list[float]
    closed: list[float]

    @model_validator(mode="after")
    def _lengths(self) -> Gripper:
        if not (len(self.joints) == len(self.open) == len(self.closed)):
            raise ValueError("gripper joints, open and closed must have the same length")
        return self


class Arm(_Strict):
    joints: list[str] = Field(min_length=1)
    ee_frame: str
    wrist_link: str
    elbow_link: str | None = Field(default=None, description="kept high by IK's secondary task when set")
    gripper: Gripper
    carried_posture: list[float]
    navigation_posture: list[float] | None = Field(
        default=None,
        description=(
            "the arm's posture while the planner drives the base (a compact tuck, so the robot sweeps a "
            "smaller disc when it turns; a carried object stays in the hand); default: carried_posture"
        ),
    )
    approach_axis: tuple[float, float, float] = Field(
        default=(1.0, 0.0, 0.0),
        description="the gripper's approach direction in the ee_frame (out of the palm, toward the object)",
    )

    @model_validator(mode="after")
    def _posture(self) -> Arm:
        if len(self.carried_posture) != len(self.joints):
            raise ValueError("carried_posture must give one value per arm joint")
        if self.navigation_posture is not None and len(self.navigation_posture) != len(self.joints):
            raise ValueError("navigation_posture must give one value per arm joint")
        if sum(v * v for v in self.approach_axis) < 1e-12:
            raise ValueError("approach_axis must be a non-zero vector")
        return self


class Base(_Strict):
    type: Literal["planar"] = "planar"
    drive: Literal["differential", "holonomic"] = Field(
        default="differential",
        description=(
            "differential: the base moves along its heading only (turn in place, drive straight; the checker "
            "rejects sideways motion); holonomic: it translates in any direction while it turns (PR2's "
            "casters, TIAGo Pro's omni wheels)"
        ),
    )
    frame: str = "base_footprint"
    footprint: list[tuple[float, float]] = Field(
        min_length=3, description="polygon in the base frame, metres"
    )
    max_linear_velocity: float = Field(gt=0.0, description="m/s")
    max_angular_velocity: float = Field(gt=0.0, description="rad/s")
    max_linear_acceleration: float = Field(gt=0.0, description="m/s^2")
    max_angular_acceleration: float = Field(gt=0.0, description="rad/s^2")


class RobotSpec(_Strict):
    id: str = Field(pattern=r"^[a-z0-9_]+$")
    description: str = ""
    urdf: str = Field(description="path relative to example-robot-data's robots/ folder")
    locked_joints: list[str] = Field(default_factory=list, description="joint names or glob patterns")
    base: Base
    torso: list[str] = Field(default_factory=list)
    head: list[str] = Field(default_factory=list)
    frames: dict[str, FrameMount] = Field(
        default_factory=dict, description="frames added to the model (grasp frames), by name"
    )
    arms: dict[str, Arm] = Field(min_length=1)
    cameras: dict[str, CameraMount] = Field(min_length=1)
    head_camera: str
    neutral: dict[str, float] = Field(
        default_factory=dict, description="joint values for the default posture"
    )
    joint_velocity_scale: float = Field(default=1.0, gt=0.0, le=1.0)
    continuous_joint_range_rad: float = Field(
        default=2.0 * math.pi,
        gt=math.pi,
        description="a URDF continuous joint (PR2's forearm and wrist rolls) becomes a revolute joint over "
        "[-range, range]: one angle per DoF (pinocchio nq == nv), unwrapped along a trajectory",
    )
    joint_acceleration_limit: float = Field(default=2.0, gt=0.0, description="rad/s^2 (m/s^2 for prismatic)")
    pybullet_drop_links: list[str] = Field(
        default_factory=list,
        description="link-name globs removed (with their subtrees) from the URDF given to pybullet, "
        "whose shared-memory state holds at most ~121 joints",
    )
    pybullet_convex_decomposition: list[str] = Field(
        default_factory=list,
        description="link-name globs whose collision meshes pybullet (the checker) gets as convex parts "
        "(V-HACD) instead of one convex hull: concave links whose hull fills space they leave free",
    )
    pybullet_visual_max_faces: int | None = Field(
        default=3000,
        ge=100,
        description="visual STL meshes given to pybullet are decimated to this many faces",
    )
    self_collision_margin_m: float = Field(
        default=0.01,
        ge=0.0,
        le=0.1,
        description="the planner keeps robot links this far apart: the checker (and a real controller) "
        "collides the links' convex hulls, larger than the planner's meshes by up to about this much",
    )
    self_collision_skip_pairs: list[tuple[str, str]] = Field(
        default_factory=list, description="extra link pairs (beyond adjacent ones) never checked"
    )

    @model_validator(mode="after")
    def _head_camera_known(self) -> RobotSpec:
        if self.head_camera not in self.cameras:
            raise ValueError(f"head_camera {self.head_camera!r} is not one of cameras {sorted(self.cameras)}")
        return self

    def is_locked(self, joint_name: str) -> bool:
        return any(fnmatch.fnmatchcase(joint_name, pat) for pat in self.locked_joints)

    @property
    def gripper_joints(self) -> list[str]:
        return [j for arm in self.arms.values() for j in arm.gripper.joints]
