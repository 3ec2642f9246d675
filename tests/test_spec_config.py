"""The task spec is the one place defaults live: its ``planning`` and ``cse`` sections, mapped by
:meth:`PlannerConfig.from_spec` / :meth:`CSEConfig.from_spec`, give exactly the engine's own defaults, field
by field (what benches and tests that build ``PlannerConfig()`` directly measure is what the service runs),
and every mapped field lands on the engine field of the same meaning (by name, not by position)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from services.expansion.config import CSEConfig
from services.planning.config import PlannerConfig
from services.planning.visibility import VisibilityWeights
from services.spec import CSESpec, PlanningSpec


def differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Dotted paths of the leaves where two nested frozen dataclasses differ."""
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b) and type(a) is type(b):
        out: list[str] = []
        for f in dataclasses.fields(a):
            out += differences(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
        return out
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_the_specs_defaults_are_the_engines_defaults() -> None:
    assert (
        differences(PlannerConfig.from_spec(PlanningSpec(), CSESpec()), PlannerConfig(cse=CSEConfig())) == []
    )
    assert differences(PlannerConfig.from_spec(PlanningSpec()), PlannerConfig()) == []


def test_a_different_default_is_found_field_by_field() -> None:
    # the comparison itself must see a default that drifted apart, deep in a nested config
    drifted = dataclasses.replace(
        PlannerConfig(),
        weights=VisibilityWeights(w_f=0.7),
        joint_path=dataclasses.replace(PlannerConfig().joint_path, max_checks=1),
    )
    found = differences(PlannerConfig.from_spec(PlanningSpec()), drifted)
    assert sorted(d.split(":")[0] for d in found) == [".joint_path.max_checks", ".weights.w_f"]


def test_fields_map_by_meaning() -> None:
    spec = PlanningSpec.model_validate(
        {
            "visibility": {
                "weights": {
                    "visible_ratio": 2.0,
                    "facing": 3.0,
                    "terminal_facing": 4.0,
                    "path_length": 5.0,
                    "yaw_change": 6.0,
                }
            },
            "base_limits": {"angular_velocity_deg_s": 30.0},
            "arm_rrt": {"first_pass_checks": 123},
        }
    )
    cfg = PlannerConfig.from_spec(spec)
    assert cfg.weights == VisibilityWeights(w_rho=2.0, w_c=3.0, w_f=4.0, w_xy=5.0, w_psi=6.0)
    assert math.isclose(cfg.base_w_max, math.radians(30.0))
    assert cfg.first_pass_arm_checks == 123
    cse = CSEConfig.from_spec(
        CSESpec.model_validate({"robot_state_expansion": {"nav_start_cone": {"half_angle_deg": 12.0}}})
    )
    assert cse.nav_start_cone is not None and math.isclose(
        cse.nav_start_cone.half_angle_rad, math.radians(12.0)
    )
