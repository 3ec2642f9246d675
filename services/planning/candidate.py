"""Base candidates as the contact search carries them: a :class:`Route` once a base path reaches the pose,
a :class:`Candidate` once the contact's start IK and replay passed there. Both are frozen; a Corrective
State Expansion makes a new candidate with :func:`dataclasses.replace`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.planning.visibility import VisibilityCost
from services.robots.model import FloatArray


@dataclass(frozen=True)
class Route:
    """A drive to ``base_goal`` (x, y, yaw): the base path's ``waypoints`` (K, 2) retimed into
    ``base_path`` (N, 3), and its visibility cost once costed."""

    base_goal: FloatArray
    base_path: FloatArray
    waypoints: FloatArray
    vis: VisibilityCost | None = None


@dataclass(frozen=True)
class Candidate:
    """A route that passed every gate of the contact: the yaw ``variant`` of the target's relocation and its
    world-frame ``delta``, the replay's first posture ``q_ik`` (full q, looking at the target), the replayed
    joints with their worst errors, and the held object's bridge where two hands hold it (or None).

    ``moved``: an expansion moved the (static) target: ``(name, T_world_obj)`` it stands at from frame 0;
    ``cse_events``: the expansions applied; ``respin``: whether the committed drive may insert a spin (a
    navigation start cone's drive stays straight)."""

    base_goal: FloatArray
    base_path: FloatArray
    waypoints: FloatArray
    vis: VisibilityCost
    variant: int
    delta: FloatArray
    q_ik: FloatArray
    replayed: tuple[FloatArray, float, float]
    bridge: FloatArray | None
    moved: tuple[str, FloatArray] | None = None
    cse_events: tuple[dict[str, Any], ...] = ()
    respin: bool = True
