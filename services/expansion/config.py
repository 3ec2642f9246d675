"""Corrective State Expansion settings and the per-trajectory record (paper appendix "Corrective State
Expansion").

:class:`CSEConfig` is what the planner takes (``PlannerConfig.cse``); the task spec's ``cse`` section maps
onto it one to one (``workers/stages/plan.py``). A sub-config of None switches that expansion off, and
``PlannerConfig.cse = None`` is plain planning (the paper's "w/o CSE" ablation). Units are SI: metres,
radians, seconds.

:class:`CSERun` is one trajectory's expansion state: its own random stream, derived from the trajectory
seed but separate from the planner's, so switching an expansion off (or its probability to 0) leaves
the planner's draws, hence the plan, exactly as without CSE; and the record of what was applied and
what was rejected (``Trajectory.feasibility["cse"]``).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from services.expansion.geometry import ExpansionError

if TYPE_CHECKING:
    from services.spec import CSESpec

OBJECT_STATE = "object_state"
NAV_START_CONE = "nav_start_cone"
ARM_DRIFT = "arm_drift"
APPROACH_CYCLOID = "approach_cycloid"
ROBOT_STATE_KINDS = (NAV_START_CONE, ARM_DRIFT, APPROACH_CYCLOID)
KINDS = (OBJECT_STATE, *ROBOT_STATE_KINDS)

# the CSE stream is ``default_rng([seed, _CSE_STREAM])``: deterministic per trajectory seed, independent
# of the planner's ``default_rng(seed)``
_CSE_STREAM = 0xC5E


def _probability(p: float, name: str) -> None:
    if not 0.0 <= p <= 1.0:
        raise ExpansionError(f"{name}.probability must lie in [0, 1], got {p}")


@dataclass(frozen=True)
class ObjectStateConfig:
    """Object State Expansion (eqs. perturb_sample .. perturb_feas). Ranges are (low, high) pairs."""

    probability: float = 1.0  # per contact segment
    x_range_m: tuple[float, float] = (-0.10, 0.10)
    y_range_m: tuple[float, float] = (-0.10, 0.10)
    z_range_m: tuple[float, float] = (0.0, 0.0)
    yaw_range_rad: tuple[float, float] = (-math.radians(10.0), math.radians(10.0))
    frame: Literal["world", "base"] = "world"
    candidates: int = 8
    ik_seeds: int = 16  # seeds per candidate: the nominal posture, then random ones
    eps_p_m: float = 0.01
    eps_R_rad: float = math.radians(3.0)
    replay_check_frames: int = 3

    def __post_init__(self) -> None:
        _probability(self.probability, "object_state")
        if self.candidates < 1 or self.ik_seeds < 1 or self.replay_check_frames < 0:
            raise ExpansionError(
                "object_state: candidates and ik_seeds must be >= 1, replay_check_frames >= 0"
            )

    @property
    def translation_range_m(self) -> tuple[tuple[float, float], ...]:
        """``R_t`` as three (low, high) pairs (x, y, z) for :func:`sample_object_perturbation`."""
        return (self.x_range_m, self.y_range_m, self.z_range_m)


@dataclass(frozen=True)
class NavStartConeConfig:
    """New navigation starts in the planar cone behind the endpoint (eqs. cone_sample, corotate)."""

    probability: float = 1.0  # per navigation segment
    radius_m: float = 1.0
    half_angle_rad: float = math.radians(30.0)
    attempts: int = 10
    # start yaws tried by the visibility rule: the drive heading first, then this many more evenly spaced
    yaw_candidates: int = 12

    def __post_init__(self) -> None:
        _probability(self.probability, "nav_start_cone")
        if not (self.radius_m > 0 and 0 < self.half_angle_rad <= math.pi and self.attempts >= 1):
            raise ExpansionError("nav_start_cone: radius_m > 0, half_angle in (0, pi] and attempts >= 1")


@dataclass(frozen=True)
class ArmDriftConfig:
    """Arm drift during navigation: bounded graduated Gaussian noise, then an ease-out recovery."""

    probability: float = 1.0  # per navigation segment
    sigma_rad: tuple[float, ...] = (0.02, 0.04, 0.08)  # per joint group, shoulder to wrist
    max_rad: float = 0.25
    recovery_s: float = 1.5
    n_sigma_bound: float = (
        2.0  # samples are also clipped to +-n_sigma_bound sigma (drift.sample_drift_offset)
    )
    attempts: int = 5  # samples tried per navigation until one keeps every frame collision-free

    def __post_init__(self) -> None:
        _probability(self.probability, "arm_drift")
        s = self.sigma_rad
        if not s or min(s) < 0 or any(b < a for a, b in zip(s, s[1:], strict=False)):
            raise ExpansionError("arm_drift.sigma_rad must be non-empty, >= 0 and non-decreasing")
        if not (self.max_rad > 0 and self.recovery_s > 0 and self.attempts >= 1):
            raise ExpansionError("arm_drift: max_rad and recovery_s must be > 0, attempts >= 1")


@dataclass(frozen=True)
class ApproachCycloidConfig:
    """The cone-cycloid approach to the contact's first gripper pose (FieldGen's cone trajectory)."""

    probability: float = 1.0  # per approach segment
    half_angle_rad: float = math.radians(30.0)
    start_distance_m: tuple[float, float] = (0.05, 0.15)
    eps_p_m: float = 0.005
    eps_R_rad: float = math.radians(2.0)
    attempts: int = 10
    # the approach direction in the EE frame is the registry's (arms.<arm>.approach_axis)
    density_power: float = 2.0  # FieldGen's frame packing toward the target
    ee_speed_m_s: float = 0.08  # mean EE speed along the curve (ours): sets the segment's duration
    min_duration_s: float = 1.0

    def __post_init__(self) -> None:
        _probability(self.probability, "approach_cycloid")
        lo, hi = self.start_distance_m
        if not (0 < lo <= hi and 0 < self.half_angle_rad < math.pi / 2 and self.attempts >= 1):
            raise ExpansionError("approach_cycloid: 0 < start distance low <= high, half-angle in (0, pi/2)")
        if not (self.ee_speed_m_s > 0 and self.min_duration_s > 0):
            raise ExpansionError("approach_cycloid: ee_speed_m_s and min_duration_s must be > 0")


@dataclass(frozen=True)
class CSEConfig:
    """Which expansions run (None = off) and how."""

    object_state: ObjectStateConfig | None = ObjectStateConfig()
    nav_start_cone: NavStartConeConfig | None = NavStartConeConfig()
    arm_drift: ArmDriftConfig | None = ArmDriftConfig()
    approach_cycloid: ApproachCycloidConfig | None = ApproachCycloidConfig()

    def probability(self, kind: str) -> float:
        sub = {
            OBJECT_STATE: self.object_state,
            NAV_START_CONE: self.nav_start_cone,
            ARM_DRIFT: self.arm_drift,
            APPROACH_CYCLOID: self.approach_cycloid,
        }[kind]
        return 0.0 if sub is None else float(sub.probability)

    @classmethod
    def from_spec(cls, cse: CSESpec) -> CSEConfig:
        """The expansions the task spec's ``cse`` section asks for (one disabled there: None here),
        field by field; angles given in degrees there are radians here."""
        o = cse.object_state_expansion
        r = cse.robot_state_expansion
        n, d, a = r.nav_start_cone, r.arm_drift, r.approach_cycloid
        return cls(
            object_state=ObjectStateConfig(
                probability=o.probability,
                x_range_m=(o.x_range_m.min, o.x_range_m.max),
                y_range_m=(o.y_range_m.min, o.y_range_m.max),
                z_range_m=(o.z_range_m.min, o.z_range_m.max),
                yaw_range_rad=(math.radians(o.yaw_range_deg.min), math.radians(o.yaw_range_deg.max)),
                frame=o.frame,
                candidates=o.candidates,
                ik_seeds=o.ik_seeds,
                eps_p_m=o.eps_p_m,
                eps_R_rad=math.radians(o.eps_R_deg),
                replay_check_frames=o.replay_check_frames,
            )
            if o.enabled
            else None,
            nav_start_cone=NavStartConeConfig(
                probability=n.probability,
                radius_m=n.radius_m,
                half_angle_rad=math.radians(n.half_angle_deg),
                attempts=n.attempts,
            )
            if n.enabled
            else None,
            arm_drift=ArmDriftConfig(
                probability=d.probability,
                sigma_rad=tuple(d.sigma_rad),
                max_rad=d.max_rad,
                recovery_s=d.recovery_s,
                attempts=d.attempts,
            )
            if d.enabled
            else None,
            approach_cycloid=ApproachCycloidConfig(
                probability=a.probability,
                half_angle_rad=math.radians(a.half_angle_deg),
                start_distance_m=(a.start_distance_m.min, a.start_distance_m.max),
                eps_p_m=a.eps_p_m,
                eps_R_rad=math.radians(a.eps_R_deg),
                attempts=a.attempts,
            )
            if a.enabled
            else None,
        )


class CSERun:
    """One trajectory's expansion draws and record (see the module docstring)."""

    def __init__(self, cfg: CSEConfig, seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng([int(seed), _CSE_STREAM])
        self.events: list[dict[str, Any]] = []  # applied expansions of the committed plan, in order
        self.drawn: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()  # "<kind>:<cause>" -> count, over every try

    def draw(self, kind: str) -> bool:
        """Whether to try ``kind`` at this opportunity (probability from the config). Probabilities 0 and 1
        draw nothing, so they leave the stream where it was."""
        p = self.cfg.probability(kind)
        go = p >= 1.0 or (p > 0.0 and bool(self.rng.random() < p))
        if go:
            self.drawn[kind] += 1
        return go

    def reject(self, kind: str, causes: Counter[str] | dict[str, int] | str) -> None:
        """Count rejected samples of ``kind`` by cause."""
        if isinstance(causes, str):
            causes = {causes: 1}
        for cause, n in causes.items():
            if n:
                self.rejected[f"{kind}:{cause}"] += int(n)

    def applied(self, events: list[dict[str, Any]]) -> None:
        """Record the expansions of a committed contact (each event has a ``kind``)."""
        self.events.extend(events)

    @property
    def kinds(self) -> list[str]:
        return [k for k in KINDS if any(e["kind"] == k for e in self.events)]

    def expansion_type(self) -> str:
        return expansion_type(self.kinds)

    def record(self) -> dict[str, Any]:
        """The ``feasibility["cse"]`` entry: applied kinds, every applied event, draws, rejections."""
        return {
            "applied": self.kinds,
            "events": self.events,
            "drawn": dict(self.drawn),
            "rejected": dict(sorted(self.rejected.items())),
        }


def expansion_type(kinds: list[str]) -> str:
    """The trajectory's label for packaging filters: ``"none"``, ``"object_state"``, ``"robot_state"`` or
    ``"object_state+robot_state"`` from the applied expansion kinds."""
    parts = []
    if OBJECT_STATE in kinds:
        parts.append("object_state")
    if any(k in ROBOT_STATE_KINDS for k in kinds):
        parts.append("robot_state")
    return "+".join(parts) if parts else "none"
