"""The state a plan carries from frame to frame: the trajectory built so far (:class:`Rollout`), the world
and robot as its last frame left them (:class:`PlanState`), and the failure of a contact (:class:`PlanError`).

A commit that fails part-way is undone by :func:`truncate` (the frames) and :meth:`PlanState.restore` (the
state saved with :meth:`PlanState.copy`), so the next candidate starts from the same place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from services.planning.trajectory import TrajectorySegment
from services.robots.model import FloatArray


@dataclass
class Rollout:
    """The trajectory being built, frame by frame."""

    base: list[FloatArray] = field(default_factory=list)
    joints: list[FloatArray] = field(default_factory=list)
    grippers: dict[str, list[float]] = field(default_factory=dict)
    objects: dict[str, list[FloatArray]] = field(default_factory=dict)
    contact: dict[str, list[bool]] = field(default_factory=dict)
    segments: list[TrajectorySegment] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.base)


def truncate(roll: Rollout, n: int) -> None:
    """Drop every frame from ``n`` on, and the segments that reach past it."""
    del roll.base[n:], roll.joints[n:]
    for v in roll.grippers.values():
        del v[n:]
    for o in roll.objects.values():
        del o[n:]
    for cc in roll.contact.values():
        del cc[n:]
    roll.segments = [s for s in roll.segments if s.end <= n]


@dataclass
class PlanState:
    """Robot and objects as the last emitted frame left them (world frame)."""

    base: FloatArray
    joints: FloatArray
    grippers: dict[str, float]
    objects: dict[str, FloatArray]  # current T_world_obj of every object
    carried: dict[str, tuple[str, FloatArray]]  # object -> (arm, T_ee_obj)
    # a carried object's other holding hands: object -> {arm: T_ee_obj} (the box between both hands); the
    # object rides on its ``carried`` arm, these hands keep their pose on it (a closed chain)
    co_held: dict[str, dict[str, FloatArray]] = field(default_factory=dict)

    def copy(self) -> PlanState:
        return PlanState(
            self.base.copy(),
            self.joints.copy(),
            dict(self.grippers),
            dict(self.objects),
            dict(self.carried),
            dict(self.co_held),
        )

    def restore(self, saved: PlanState) -> None:
        """Take back every field of ``saved`` (a :meth:`copy` made before a commit that failed)."""
        self.base, self.joints, self.grippers = saved.base, saved.joints, saved.grippers
        self.objects, self.carried, self.co_held = saved.objects, saved.carried, saved.co_held


class PlanError(Exception):
    """A contact (or one candidate of it) failed: ``cause`` as
    :class:`~services.planning.trajectory.PlanFailure` names it."""

    def __init__(self, cause: str, detail: str, budget_spent: bool = False):
        super().__init__(detail)
        self.cause = cause
        self.detail = detail
        self.budget_spent = budget_spent  # an arm search ran out of a reduced first-pass budget
