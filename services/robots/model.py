"""Reduced pinocchio models built from registry entries.

``Robot`` holds the immutable model (pinocchio model + collision geometry
model); per-worker scratch (``pin.Data``) is created with
:meth:`Robot.new_data`, never stored globally.

Configuration convention: the root is a planar joint with pinocchio
configuration ``[x, y, cos(yaw), sin(yaw)]`` in the world frame (z up); the
remaining coordinates are the actuated joints listed in
:attr:`Robot.joint_names`, in model order. Use :meth:`Robot.q` to assemble
one; never interpolate the base with ``pin.integrate`` (it follows an arc).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from services.robots.registry import example_robot_data_share, get_robot_spec, model_urdf
from services.robots.spec import CameraMount, RobotSpec

FloatArray = NDArray[np.float64]

BASE_NQ = 4  # planar root: x, y, cos, sin
BASE_NV = 3  # planar root tangent: vx, vy, wz (base frame)


class UnknownFrameError(KeyError):
    def __init__(self, robot_id: str, frame: str):
        super().__init__(frame)
        self.robot_id = robot_id
        self.frame = frame

    def __str__(self) -> str:
        return f"robot {self.robot_id!r} has no frame {self.frame!r}"


def offset_matrix(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> FloatArray:
    """4x4 homogeneous transform from a translation and roll-pitch-yaw (fixed XYZ axes)."""
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(*rpy)
    T[:3, 3] = xyz
    return T


@dataclass(frozen=True, eq=False)
class Robot:
    spec: RobotSpec
    model: pin.Model
    collision_model: pin.GeometryModel
    visual_model: pin.GeometryModel
    joint_names: tuple[str, ...]
    locked_values: dict[str, float]
    _joint_q_index: dict[str, int] = field(repr=False)
    # URDF continuous joints, revolute over +-continuous_joint_range_rad (registry.model_urdf)
    continuous_joints: tuple[str, ...] = ()
    _frame_ids: dict[str, int] = field(default_factory=dict, repr=False, compare=False)  # looked up once

    # ---- construction -------------------------------------------------
    @staticmethod
    def from_spec(spec: RobotSpec) -> Robot:
        urdf, continuous = model_urdf(spec)
        share = str(example_robot_data_share())
        full = pin.buildModelFromXML(urdf, pin.JointModelPlanar())
        collision = pin.buildGeomFromUrdfString(full, urdf, pin.GeometryType.COLLISION, package_dirs=[share])
        visual = pin.buildGeomFromUrdfString(full, urdf, pin.GeometryType.VISUAL, package_dirs=[share])
        q_ref = pin.neutral(full)
        locked_ids: list[int] = []
        locked_values: dict[str, float] = {}
        for jid in range(2, full.njoints):  # 0 universe, 1 planar root
            name = full.names[jid]
            if spec.is_locked(name):
                locked_ids.append(jid)
                j = full.joints[jid]
                if name in spec.neutral and j.nq == 1:
                    q_ref[j.idx_q] = spec.neutral[name]
                if j.nq == 1:
                    locked_values[name] = float(q_ref[j.idx_q])
        models = pin.buildReducedModel(full, [collision, visual], locked_ids, q_ref)
        model, (collision_red, visual_red) = models
        names = tuple(model.names[j] for j in range(2, model.njoints))
        for j in range(2, model.njoints):
            if model.joints[j].nq != 1:
                raise ValueError(
                    f"robot {spec.id}: joint {model.names[j]} is not 1-DoF; lock it in the registry"
                )
        q_index = {model.names[j]: model.joints[j].idx_q for j in range(2, model.njoints)}
        for name, mount in spec.frames.items():
            if model.existFrame(name):
                raise ValueError(f"robot {spec.id}: frame {name} is in the URDF already")
            if not model.existFrame(mount.parent):
                raise UnknownFrameError(spec.id, mount.parent)
            parent_id = model.getFrameId(mount.parent)
            parent = model.frames[parent_id]
            T_parent_frame = pin.SE3(offset_matrix(mount.offset.xyz, mount.offset.rpy))
            model.addFrame(
                pin.Frame(
                    name, parent.parentJoint, parent_id, parent.placement * T_parent_frame, pin.OP_FRAME
                )
            )
        robot = Robot(
            spec,
            model,
            collision_red,
            visual_red,
            names,
            locked_values,
            q_index,
            tuple(j for j in continuous if j in q_index),
        )
        robot._check_spec()
        return robot

    def _check_spec(self) -> None:
        for arm_name, arm in self.spec.arms.items():
            for j in arm.joints:
                if j not in self._joint_q_index:
                    raise ValueError(
                        f"robot {self.spec.id}: arm {arm_name} joint {j} is not an actuated joint"
                    )
            for f in (arm.ee_frame, arm.wrist_link, *([arm.elbow_link] if arm.elbow_link else [])):
                self.frame_id(f)
        for j in [*self.spec.torso, *self.spec.head]:
            if j not in self._joint_q_index:
                raise ValueError(f"robot {self.spec.id}: joint {j} is not an actuated joint")
        for cam in self.spec.cameras.values():
            self.frame_id(cam.frame)

    def new_data(self) -> pin.Data:
        return self.model.createData()

    # ---- names and indices --------------------------------------------
    @property
    def id(self) -> str:
        return self.spec.id

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def frame_id(self, frame: str) -> int:
        hit = self._frame_ids.get(frame)
        if hit is None:
            if not self.model.existFrame(frame):
                raise UnknownFrameError(self.spec.id, frame)
            hit = self._frame_ids[frame] = int(self.model.getFrameId(frame))
        return hit

    def has_frame(self, frame: str) -> bool:
        return bool(self.model.existFrame(frame))

    def joint_index(self, name: str) -> int:
        """Index of an actuated joint in the joint vector (not in pinocchio's q)."""
        return self._joint_q_index[name] - BASE_NQ

    def joint_indices(self, names: list[str] | tuple[str, ...]) -> list[int]:
        return [self.joint_index(n) for n in names]

    def arm_joint_indices(self, arm: str) -> list[int]:
        return self.joint_indices(self.spec.arms[arm].joints)

    # ---- limits ---------------------------------------------------------
    @functools.cached_property
    def lower_limits(self) -> FloatArray:
        return np.asarray(self.model.lowerPositionLimit[BASE_NQ:], dtype=float).copy()

    @functools.cached_property
    def upper_limits(self) -> FloatArray:
        return np.asarray(self.model.upperPositionLimit[BASE_NQ:], dtype=float).copy()

    @functools.cached_property
    def velocity_limits(self) -> FloatArray:
        return np.asarray(self.model.velocityLimit[BASE_NV:], dtype=float) * self.spec.joint_velocity_scale

    def within_limits(self, joints: FloatArray, tol: float = 1e-9) -> bool:
        return bool(np.all(joints >= self.lower_limits - tol) and np.all(joints <= self.upper_limits + tol))

    def clip_to_limits(self, joints: FloatArray) -> FloatArray:
        return np.clip(joints, self.lower_limits, self.upper_limits)

    # ---- configurations -----------------------------------------------
    def neutral_joints(self) -> FloatArray:
        q = np.clip(np.zeros(self.n_joints), self.lower_limits, self.upper_limits)
        for name, value in self.spec.neutral.items():
            if name in self._joint_q_index:
                q[self.joint_index(name)] = value
        return q

    def carried_joints(self, joints: FloatArray | None = None) -> FloatArray:
        """``joints`` (neutral by default) with every arm in its carried posture."""
        q = self.neutral_joints() if joints is None else joints.copy()
        for arm_name, arm in self.spec.arms.items():
            q[self.arm_joint_indices(arm_name)] = arm.carried_posture
        return q

    def navigation_joints(self, joints: FloatArray | None = None) -> FloatArray:
        """``joints`` (neutral by default) with every arm in its navigation posture (the carried posture
        where the registry gives none): how generated trajectories hold the arms while the base drives."""
        q = self.carried_joints(joints)
        for arm_name, arm in self.spec.arms.items():
            if arm.navigation_posture is not None:
                q[self.arm_joint_indices(arm_name)] = arm.navigation_posture
        return q

    @functools.cached_property
    def continuous_idx(self) -> NDArray[np.int64]:
        """Indices in the joint vector of :attr:`continuous_joints` (int array, read-only)."""
        idx = np.asarray(self.joint_indices(self.continuous_joints), dtype=np.int64)
        idx.flags.writeable = False
        return idx

    def nearest_equivalent(self, joints: FloatArray, ref: FloatArray) -> FloatArray:
        """``joints`` with each continuous joint moved by whole turns to the angle nearest ``ref``'s within
        its range (the same posture; a move from ``ref`` then never spins a roll by a needless turn)."""
        idx = self.continuous_idx
        if idx.size == 0:
            return joints
        out = joints.copy()
        q, r = out[idx], ref[idx]
        near = q + 2.0 * np.pi * np.round((r - q) / (2.0 * np.pi))
        lo, hi = self.lower_limits[idx], self.upper_limits[idx]
        near = np.where(near > hi, near - 2.0 * np.pi, np.where(near < lo, near + 2.0 * np.pi, near))
        out[idx] = np.where((near >= lo) & (near <= hi), near, q)
        return out

    def random_joints(self, rng: np.random.Generator) -> FloatArray:
        return rng.uniform(self.lower_limits, self.upper_limits)

    def q(self, base_xyyaw: FloatArray | tuple[float, float, float], joints: FloatArray) -> FloatArray:
        """Pinocchio configuration from a world-frame base pose ``(x, y, yaw)`` and the joint vector."""
        x, y, yaw = base_xyyaw
        out = np.empty(self.model.nq)
        out[:BASE_NQ] = (x, y, np.cos(yaw), np.sin(yaw))
        out[BASE_NQ:] = joints
        return out

    @staticmethod
    def split(q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Inverse of :meth:`q`: ``(base (x, y, yaw), joints)``."""
        base = np.array([q[0], q[1], np.arctan2(q[3], q[2])])
        return base, np.asarray(q[BASE_NQ:], dtype=float).copy()

    def gripper_joint_values(self, arm: str, closure: float) -> dict[str, float]:
        """Hand joint values for a gripper closure in [0, 1] (0 open, 1 closed)."""
        g = self.spec.arms[arm].gripper
        c = float(np.clip(closure, 0.0, 1.0))
        return {j: (1 - c) * o + c * k for j, o, k in zip(g.joints, g.open, g.closed, strict=True)}

    # ---- cameras ----------------------------------------------------------
    def urdf_anchor(self, frame: str) -> tuple[str, FloatArray]:
        """``(urdf_frame, T_urdf_frame)``: the URDF frame a frame hangs from and its fixed offset (identity
        for a URDF frame; the registry's ``frames`` resolved). For tools that load the URDF themselves
        (pybullet) and know only its links."""
        T = np.eye(4)
        while frame in self.spec.frames:
            mount = self.spec.frames[frame]
            T = offset_matrix(mount.offset.xyz, mount.offset.rpy) @ T
            frame = mount.parent
        return frame, T

    def camera(self, name: str) -> CameraMount:
        return self.spec.cameras[name]

    def T_frame_cam(self, name: str) -> FloatArray:
        off = self.spec.cameras[name].offset
        return offset_matrix(off.xyz, off.rpy)


@functools.lru_cache(maxsize=8)
def load_robot(robot_id: str) -> Robot:
    """Build (once per process) the reduced model of a registered robot."""
    return Robot.from_spec(get_robot_spec(robot_id))


def camera_intrinsics(mount: CameraMount) -> FloatArray:
    """3x3 pinhole K of a centred camera in the OpenCV convention: pixel centres at integer
    coordinates, (0, 0) the centre of the top-left pixel, so the principal point is
    ((W - 1) / 2, (H - 1) / 2). ``hfov_deg`` spans the full image width."""
    fx = 0.5 * mount.width / np.tan(np.deg2rad(mount.hfov_deg) / 2)
    cx, cy = (mount.width - 1) / 2.0, (mount.height - 1) / 2.0
    return np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
