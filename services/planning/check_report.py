"""What the independent checker reports and with which tolerances: the kinds of check (:data:`KINDS`),
:class:`CheckConfig`, :class:`CheckReport`, and :class:`Messages`, where the checks collect what failed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

KINDS: tuple[str, ...] = (
    "robot_scene",
    "self",
    "robot_object",
    "object_scene",
    "joint_limits",
    "velocity",
    "acceleration",
    "base_limits",
    "replay_ee",
    "closed_chain",
    "camera",
    "visibility",
)
# replayed contact frames are held to the demo's own peak acceleration there times this, when it is higher
# than the registry's limit: a replay cannot be smoother than the demonstration it replays
CONTACT_ACCEL_FACTOR = 1.5


class TrajectoryCheckError(ValueError):
    """Checker input that does not fit together (another robot, unknown joints, cameras or objects)."""


@dataclass(frozen=True)
class CheckConfig:
    """Tolerances of :class:`TrajectoryChecker` (metres, degrees, radians; ratios are over the limits)."""

    penetration_tol_m: float = 0.002  # deeper than this is a collision
    # pybullet collides the convex hulls of link meshes, which overlap where the meshes (what the planner
    # checks, keeping 1 cm between links) do not, e.g. torso vs upper arm by up to ~6 mm
    self_penetration_tol_m: float = 0.01
    ee_pos_tol_m: float = 0.002
    ee_rot_tol_deg: float = 1.0
    min_nav_visible_fraction: float = 0.0
    dense_max_joint_step_rad: float = 0.02  # also bounds the base yaw step between checked states
    dense_max_base_step_m: float = 0.01
    floor_clearance_m: float = 0.03  # scene triangles entirely below this height are floor
    velocity_tol: float = 1.05
    acceleration_tol: float = 1.05
    acceleration_limit: float | None = None  # rad/s^2 (m/s^2 prismatic); None: the registry's
    camera_pos_tol_m: float = 0.002
    camera_rot_tol_deg: float = 0.5
    max_messages_per_kind: int = 5

    def __post_init__(self) -> None:
        positive = (
            "penetration_tol_m",
            "self_penetration_tol_m",
            "ee_pos_tol_m",
            "ee_rot_tol_deg",
            "dense_max_joint_step_rad",
            "dense_max_base_step_m",
            "velocity_tol",
            "acceleration_tol",
            "camera_pos_tol_m",
            "camera_rot_tol_deg",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise TrajectoryCheckError(f"CheckConfig.{name} must be finite and > 0, got {v}")
        if not 0.0 <= self.min_nav_visible_fraction <= 1.0:
            raise TrajectoryCheckError(
                "CheckConfig.min_nav_visible_fraction must lie in [0, 1], "
                f"got {self.min_nav_visible_fraction}"
            )
        if self.acceleration_limit is not None and not self.acceleration_limit > 0.0:
            raise TrajectoryCheckError(
                f"CheckConfig.acceleration_limit must be > 0, got {self.acceleration_limit}"
            )


@dataclass
class CheckReport:
    """Outcome of :meth:`TrajectoryChecker.check`.

    ``frames[kind]``: frames where a per-frame check failed (velocity: frame i of the step i -> i + 1;
    acceleration: the middle frame of the second difference). ``dense_between[kind]``: i where a state
    interpolated between frames i and i + 1 failed (``robot_scene``, ``self``). ``counts[kind]`` is the
    number of failing frames plus failing intervals (navigation segments for ``visibility``).
    ``violations`` holds the first ``max_messages_per_kind`` messages of each kind.
    """

    ok: bool
    violations: list[str]
    counts: dict[str, int]
    max_ee_pos_err_m: float
    max_ee_rot_err_deg: float
    nav_visible_fraction: float | None  # the smallest over navigation segments with a target
    checked_states: int
    time_s: float
    frames: dict[str, list[int]] = field(default_factory=dict)
    dense_between: dict[str, list[int]] = field(default_factory=dict)
    nav_visibility: dict[str, float] = field(default_factory=dict)  # navigation segment label -> fraction
    # the hands' relative pose over two-handed holds: the largest drift from each hold's first frame, and
    # how many frames were held so
    max_chain_pos_err_m: float = 0.0
    max_chain_rot_err_deg: float = 0.0
    chain_frames: int = 0

    @property
    def ms_per_state(self) -> float:
        return 1e3 * self.time_s / max(self.checked_states, 1)

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["ms_per_state"] = self.ms_per_state
        return out


class Messages:
    """Failures by kind: the frames (or intervals between frames) that failed, and the first
    ``max_messages_per_kind`` messages of each kind."""

    def __init__(self, cfg: CheckConfig):
        self.cfg = cfg
        self.frames: dict[str, set[int]] = {k: set() for k in KINDS}
        self.dense: dict[str, set[int]] = {k: set() for k in KINDS}
        self.extra: dict[str, int] = dict.fromkeys(KINDS, 0)
        self.text: dict[str, list[str]] = {k: [] for k in KINDS}

    def add(self, kind: str, message: str, frame: int | None = None, between: int | None = None) -> None:
        if frame is not None:
            if frame in self.frames[kind]:
                return
            self.frames[kind].add(frame)
        elif between is not None:
            if between in self.dense[kind]:
                return
            self.dense[kind].add(between)
        else:
            self.extra[kind] += 1
        if len(self.text[kind]) < self.cfg.max_messages_per_kind:
            self.text[kind].append(message)

    def counts(self) -> dict[str, int]:
        return {k: len(self.frames[k]) + len(self.dense[k]) + self.extra[k] for k in KINDS}
