"""The task spec: defaults valid, typos and bad values rejected at their field, schema documented."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from services.spec import (
    EXAMPLE_TASKS,
    FULL_HEAD_RESOLUTION,
    FULL_WRIST_RESOLUTION,
    MAX_TRAJECTORIES_PER_JOB,
    POLICY_RESOLUTION,
    Range,
    RenderSpec,
    TaskSpec,
    check_robots,
    example_spec,
    spec_json_schema,
)


def nested(path: str, value: Any) -> dict[str, Any]:
    """``{"a": {"b": value}}`` for ``"a.b"``; numeric parts index into one-element lists."""
    out: Any = value
    for part in reversed(path.split(".")):
        out = [out] if part.isdigit() else {part: out}
    assert isinstance(out, dict)
    return out


def errors_of(data: dict[str, Any]) -> list[dict[str, Any]]:
    with pytest.raises(ValidationError) as exc:
        TaskSpec.model_validate(data)
    return [dict(e) for e in exc.value.errors()]


def locs(errors: list[dict[str, Any]]) -> list[str]:
    return [".".join(str(p) for p in e["loc"]) for e in errors]


# ------------------------------------------------------------------------------------------------------------
# Defaults and examples


def test_default_spec_is_valid_and_small() -> None:
    spec = TaskSpec()
    assert spec.spec_version == 1 and spec.pipeline_version == 1
    assert spec.instruction is None
    assert spec.robots == ["tiago_dual"]
    assert spec.scenes.source and spec.scenes.n_scenes == 1
    assert spec.trajectories_per_scene == 4 and spec.seed == 0
    assert spec.n_trajectories == 4
    assert spec.render.cameras == ["head", "left_wrist", "right_wrist"]
    assert spec.render.resolution == "policy" and spec.render.fps == 15
    assert spec.outputs.formats == ["lerobot_v3", "lerobot_v2.1"] and spec.outputs.preview
    # The paper's defaults where it states them: OSE in the world frame, min-cost commits, soft visibility.
    assert spec.cse.object_state_expansion.frame == "world"
    assert spec.planning.policy == "min_cost"
    assert spec.planning.visibility.gate is False


def test_defaults_are_not_shared_between_instances() -> None:
    a, b = TaskSpec(), TaskSpec()
    assert a == b
    assert a.robots is not b.robots
    assert a.cse.object_state_expansion.x_range_m is not b.cse.object_state_expansion.x_range_m


def test_spec_is_frozen() -> None:
    spec = TaskSpec()
    with pytest.raises(ValidationError):
        spec.seed = 3
    assert spec.model_copy(update={"seed": 3}).seed == 3


@pytest.mark.parametrize("task", EXAMPLE_TASKS)
def test_example_specs_validate_and_round_trip(task: str) -> None:
    spec = example_spec(task)
    text = spec.model_dump_json()
    again = TaskSpec.model_validate_json(text)
    assert again == spec
    assert TaskSpec.model_validate(json.loads(text)) == spec
    assert again.model_dump_json() == text
    assert 1 <= spec.n_trajectories <= 20, "an example is a handful of trajectories"


def test_example_specs_differ_where_the_tasks_do() -> None:
    single, bimanual = example_spec("drop_trash"), example_spec("bimanual_box")
    ose_single = single.cse.object_state_expansion
    ose_bimanual = bimanual.cse.object_state_expansion
    # Both hands hold the box: its perturbations are the tighter ones.
    assert ose_bimanual.yaw_range_deg.max - ose_bimanual.yaw_range_deg.min < (
        ose_single.yaw_range_deg.max - ose_single.yaw_range_deg.min
    )
    assert ose_bimanual.x_range_m.max < ose_single.x_range_m.max


def test_example_spec_unknown_task_lists_known_tasks() -> None:
    with pytest.raises(ValueError, match="pour") as exc:
        example_spec("pour")
    for task in EXAMPLE_TASKS:
        assert task in str(exc.value)


def test_default_dump_validates_back() -> None:
    assert TaskSpec.model_validate(TaskSpec().model_dump()) == TaskSpec()
    assert TaskSpec.model_validate({}) == TaskSpec()


# ------------------------------------------------------------------------------------------------------------
# Typos, bad values


@pytest.mark.parametrize(
    "path",
    [
        "trajectories",
        "cse.object_state_expansion.yaw_deg",
        "cse.robot_state_expansion.nav_start_cone.radius",
        "planning.visibility.weights.w_rho",
        "render.domain_randomization.hue",
        "scenes.imports.0.url",
        "cse.object_state_expansion.x_range_m.lo",
    ],
)
def test_unknown_field_is_rejected_at_its_path(path: str) -> None:
    data = nested(path, 1)
    if path.startswith("scenes.imports"):
        data["scenes"]["imports"][0].update(kind="marble", uri="worlds/a.spz")
    if path.endswith("x_range_m.lo"):
        data["cse"]["object_state_expansion"]["x_range_m"].update(min=0.0, max=0.1)
    errors = errors_of(data)
    assert locs(errors) == [path]
    assert errors[0]["type"] == "extra_forbidden"
    with pytest.raises(ValidationError, match=path.replace(".", r"\.")):
        TaskSpec.model_validate(data)


@pytest.mark.parametrize(
    "path",
    [
        "cse.object_state_expansion.x_range_m",
        "cse.object_state_expansion.yaw_range_deg",
        "cse.robot_state_expansion.approach_cycloid.start_distance_m",
        "planning.base_candidates.radius_m",
        "render.domain_randomization.brightness",
    ],
)
def test_inverted_range_is_rejected(path: str) -> None:
    errors = errors_of(nested(path, {"min": 0.5, "max": 0.2}))
    assert locs(errors) == [path]
    assert "greater than max" in errors[0]["msg"]


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("cse.object_state_expansion.yaw_range_deg", {"min": -270.0, "max": 0.0}),
        ("cse.object_state_expansion.x_range_m", {"min": 0.0, "max": 3.0}),
        ("render.domain_randomization.ambient", {"min": 0.2, "max": 1.5}),
        ("render.domain_randomization.light_elevation_deg", {"min": -10.0, "max": 30.0}),
    ],
)
def test_range_outside_its_bounds_is_rejected(path: str, value: dict[str, float]) -> None:
    errors = errors_of(nested(path, value))
    assert locs(errors) == [path]
    assert "must lie within" in errors[0]["msg"]


def test_asymmetric_and_constant_ranges_are_accepted() -> None:
    spec = TaskSpec.model_validate(
        nested(
            "cse.object_state_expansion",
            {"x_range_m": {"min": -0.02, "max": 0.15}, "z_range_m": {"min": 0.0, "max": 0.0}},
        )
    )
    assert spec.cse.object_state_expansion.x_range_m == Range(min=-0.02, max=0.15)


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("planning.policy", "cheapest"),
        ("render.resolution", "4k"),
        ("render.codec", "vp9"),
        ("outputs.formats", ["lerobot_v4"]),
        ("cse.object_state_expansion.frame", "camera"),
        ("spec_version", 2),
        ("pipeline_version", 0),
    ],
)
def test_bad_enum_is_rejected(path: str, value: Any) -> None:
    errors = errors_of(nested(path, value))
    assert all(loc.startswith(path) for loc in locs(errors)), locs(errors)
    assert all(e["type"] == "literal_error" for e in errors)


def test_bad_scene_import_kind_is_rejected() -> None:
    errors = errors_of({"scenes": {"imports": [{"kind": "nerf", "uri": "a.ply"}]}})
    assert locs(errors) == ["scenes.imports.0.kind"]


@pytest.mark.parametrize(
    ("path", "value", "needle"),
    [
        ("render.cameras", ["head", "right_wrist", "head"], "'head'"),
        ("outputs.formats", ["lerobot_v3", "hdf5", "lerobot_v3"], "'lerobot_v3'"),
        ("robots", ["tiago", "tiago"], "'tiago'"),
        ("scenes.sim_layouts", [1, 2, 1], "1"),
        (
            "scenes.imports",
            [{"kind": "marble", "uri": "w/a.spz"}, {"kind": "mesh", "uri": "w/a.spz"}],
            "w/a.spz",
        ),
    ],
)
def test_duplicates_are_rejected(path: str, value: list[Any], needle: str) -> None:
    errors = errors_of(nested(path, value))
    assert locs(errors) == [path]
    assert "duplicate" in errors[0]["msg"] and needle in errors[0]["msg"]


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("render.cameras", []),
        ("outputs.formats", []),
        ("robots", []),
        ("cse.robot_state_expansion.arm_drift.sigma_rad", []),
    ],
)
def test_empty_lists_are_rejected(path: str, value: list[Any]) -> None:
    assert locs(errors_of(nested(path, value))) == [path]


@pytest.mark.parametrize("robot", ["Tiago", "1robot", "tiago-dual", "tiago dual", "", "_tiago"])
def test_robot_id_format(robot: str) -> None:
    assert locs(errors_of({"robots": ["tiago_dual", robot]})) == ["robots.1"]


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("trajectories_per_scene", 0),
        ("trajectories_per_scene", 100_001),
        ("seed", -1),
        ("plan_shard_size", 0),
        ("render_frames_per_shard", 0),
        ("render.fps", 0),
        ("scenes.placements_per_scene", 0),
        ("scenes.sim_layouts", [0]),
        ("planning.visibility.facing_cos_min", 1.5),
        ("planning.visibility.fov_margin_deg", -1.0),
        ("planning.base_rrt.time_limit_s", 0.0),
        ("planning.base_limits.linear_velocity_m_s", 0.0),
        ("planning.arm_limits.velocity_scale", 1.5),
        ("cse.object_state_expansion.eps_p_m", 0.0),
        ("cse.object_state_expansion.eps_R_deg", -1.0),
        ("cse.object_state_expansion.probability", 1.01),
        ("cse.robot_state_expansion.nav_start_cone.half_angle_deg", 0.0),
        ("cse.robot_state_expansion.nav_start_cone.radius_m", -0.5),
        ("cse.robot_state_expansion.arm_drift.max_rad", 0.0),
        ("scenes.imports", [{"kind": "marble", "uri": "w/a.spz", "metres_per_unit": 0.0}]),
    ],
)
def test_out_of_range_numbers_are_rejected(path: str, value: Any) -> None:
    assert all(loc.startswith(path) for loc in locs(errors_of(nested(path, value))))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_rejected(value: float) -> None:
    assert locs(errors_of(nested("cse.object_state_expansion.eps_p_m", value))) == [
        "cse.object_state_expansion.eps_p_m"
    ]
    with pytest.raises(ValidationError):
        Range(min=value, max=math.inf)


def test_arm_drift_sigma_must_grow_proximal_to_distal() -> None:
    path = "cse.robot_state_expansion.arm_drift.sigma_rad"
    errors = errors_of(nested(path, [0.08, 0.04, 0.02]))
    assert locs(errors) == [path] and "non-decreasing" in errors[0]["msg"]
    spec = TaskSpec.model_validate(nested(path, [0.01, 0.01, 0.05, 0.1]))
    assert spec.cse.robot_state_expansion.arm_drift.sigma_rad == [0.01, 0.01, 0.05, 0.1]


def test_no_scene_is_rejected() -> None:
    errors = errors_of({"scenes": {"source": False}})
    assert locs(errors) == ["scenes"] and "no scene" in errors[0]["msg"]
    spec = TaskSpec.model_validate({"scenes": {"source": False, "sim_layouts": [3]}})
    assert spec.scenes.n_scenes == 1


def test_job_size_is_capped() -> None:
    data = {"scenes": {"sim_layouts": list(range(1, 20))}, "trajectories_per_scene": 100_000}
    errors = errors_of(data)
    assert str(MAX_TRAJECTORIES_PER_JOB) in errors[0]["msg"]
    ok = TaskSpec.model_validate({"scenes": {"sim_layouts": [1, 2]}, "robots": ["tiago", "pr2"]})
    assert ok.n_trajectories == 3 * 2 * 4


@pytest.mark.parametrize(
    "uri", ["../escape.ply", "worlds/../../etc/passwd", "/abs/world.ply", "a\\b.ply", " a.ply", ""]
)
def test_bad_import_uri_is_rejected(uri: str) -> None:
    assert locs(errors_of({"scenes": {"imports": [{"kind": "splat_ply", "uri": uri}]}})) == [
        "scenes.imports.0.uri"
    ]


def test_import_uris_relative_or_storage() -> None:
    spec = TaskSpec.model_validate(
        {
            "scenes": {
                "imports": [
                    {"kind": "marble", "uri": "worlds/kitchen.spz"},
                    {"kind": "splat_ply", "uri": "s3://bucket/worlds/office/", "metres_per_unit": 0.5},
                ]
            }
        }
    )
    assert spec.scenes.n_scenes == 3


def test_instruction_blank_rejected_and_stripped() -> None:
    assert locs(errors_of({"instruction": "   "})) == ["instruction"]
    assert locs(errors_of({"instruction": ""})) == ["instruction"]
    assert TaskSpec(instruction="  drop the can  ").instruction == "drop the can"


# ------------------------------------------------------------------------------------------------------------
# Robots, resolutions


def test_check_robots() -> None:
    spec = TaskSpec.model_validate({"robots": ["tiago_dual", "pr3", "tiago", "atlas"]})
    known = {"tiago_dual", "tiago", "pr2"}
    problems = check_robots(spec, known)
    assert len(problems) == 2
    assert problems[0].startswith("robots[1]:") and "'pr3'" in problems[0]
    assert problems[1].startswith("robots[3]:") and "'atlas'" in problems[1]
    assert "pr2, tiago, tiago_dual" in problems[0]
    assert check_robots(TaskSpec(), known) == []
    assert len(check_robots(TaskSpec(), set())) == 1


def test_image_sizes_follow_the_paper() -> None:
    policy = RenderSpec()
    full = RenderSpec(resolution="full")
    assert policy.image_size("head") == policy.image_size("left_wrist") == POLICY_RESOLUTION == (224, 224)
    assert full.image_size("head") == FULL_HEAD_RESOLUTION == (1280, 800)
    assert full.image_size("right_wrist") == FULL_WRIST_RESOLUTION == (800, 480)
    assert full.image_size("xtion", head_camera="xtion") == (1280, 800)


# ------------------------------------------------------------------------------------------------------------
# JSON schema


def _walk_objects(schema: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Every (name, object schema) with properties: the root and each $defs entry."""
    out = [("TaskSpec", schema)]
    out += list(schema.get("$defs", {}).items())
    return [(name, s) for name, s in out if "properties" in s]


def test_json_schema_documents_every_property() -> None:
    schema = spec_json_schema()
    json.dumps(schema)  # serialisable as is
    objects = _walk_objects(schema)
    assert len(objects) >= 20
    missing = [
        f"{name}.{prop}"
        for name, obj in objects
        for prop, sub in obj["properties"].items()
        if not sub.get("description", "").strip()
    ]
    assert missing == []
    for name, obj in objects:
        assert obj.get("additionalProperties") is False, name
        assert obj.get("description"), f"{name} has no docstring"


def test_json_schema_carries_bounds_and_enums() -> None:
    schema = spec_json_schema()
    defs = schema["$defs"]
    props = schema["properties"]
    assert props["trajectories_per_scene"]["minimum"] == 1
    assert props["trajectories_per_scene"]["maximum"] == 100_000
    assert props["trajectories_per_scene"]["default"] == 4
    assert set(defs["PlanningSpec"]["properties"]["policy"]["enum"]) == {"min_cost", "first_feasible"}
    assert defs["ObjectStateExpansionSpec"]["properties"]["frame"]["default"] == "world"
    assert defs["ObjectStateExpansionSpec"]["properties"]["yaw_range_deg"]["default"] == {
        "min": -10.0,
        "max": 10.0,
    }
    assert props["robots"]["items"]["pattern"] == "^[a-z][a-z0-9_]*$"


# ------------------------------------------------------------------------------------------------------------
# Range property

finite = st.floats(allow_nan=False, allow_infinity=False)


@given(finite, finite)
def test_range_accepts_ordered_and_rejects_inverted(a: float, b: float) -> None:
    lo, hi = min(a, b), max(a, b)
    r = Range(min=lo, max=hi)
    assert (r.min, r.max) == (lo, hi)
    assert Range.model_validate_json(r.model_dump_json()) == r
    if lo < hi:
        with pytest.raises(ValidationError, match="greater than max"):
            Range(min=hi, max=lo)
