"""The task spec: what a user POSTs with a job, validated at the API boundary.

:class:`TaskSpec` names every knob of the WANDA pipeline in the paper's words
(appendix "Novel Trajectory Generation": whole-body motion planning and
Corrective State Expansion; "Multi-View Videos" for the render resolutions).
Every model forbids unknown fields, so a typo such as
``cse.object_state_expansion.yaw_deg`` is a 422 naming that path; every field
has a default, so ``TaskSpec()`` is a valid spec. Where the paper names a
constant without giving its value (the cost weights ``w_*``, ``theta_max``,
``c_min``, ``epsilon_p``, ``epsilon_R``, ``R_t``, ``R_psi``, ``alpha``, ``R``)
the default here is our choice and the field's description says so.

Units
-----
* Lengths in metres (``*_m``), durations in seconds (``*_s``), linear
  velocities in m/s (``*_m_s``), linear accelerations in m/s^2 (``*_m_s2``).
* **Task-space angles are degrees**, and their names end in ``_deg``
  (``_deg_s``, ``_deg_s2`` for the base's yaw rate and yaw acceleration):
  object yaw perturbations, cone half-angles, the field-of-view margin, the
  rotation tolerances ``epsilon_R``, the light direction and the hue shift.
* **Joint-space quantities are radians** (joint units of revolute joints),
  and their names end in ``_rad`` (``_rad_s2`` for accelerations): arm drift
  noise, the joint-space RRT-Connect step, arm joint accelerations.
* Colour jitters are dimensionless factors (1 = unchanged); the ambient light
  level is a fraction in [0, 1].

Frames
------
* ``world``: the scene's frame, z up, metric (the reconstructed source scene
  is scaled by the head-camera height from forward kinematics; imported worlds
  by ``SceneImport.metres_per_unit`` or the VLM's entity heights). Yaw is a
  rotation about world +z, counter-clockwise seen from above.
* ``base``: the robot's planar base frame (x forward, y left, z up), as in the
  robot registry.
* Object State Expansion translates in ``world`` or ``base`` (its ``frame``)
  and rotates about world z through the centroid of the perturbed object group.
* The navigation start cone lies in the world xy plane, its axis pointing
  backwards from the approach direction at the navigation endpoint; the
  cone-cycloid approach cone is behind the target gripper pose, its axis along
  the gripper's negative approach direction.
* Light azimuth is measured in the world xy plane from +x towards +y, light
  elevation up from that plane.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
)

SPEC_VERSION: Literal[1] = 1
PIPELINE_VERSION: Literal[1] = 1

# Paper appendix "Multi-View Videos of Synthesized Data": policy input and full render resolutions.
POLICY_RESOLUTION = (224, 224)
FULL_HEAD_RESOLUTION = (1280, 800)
FULL_WRIST_RESOLUTION = (800, 480)

# A job larger than this is almost certainly a typo (an extra zero); split it into several jobs instead.
MAX_TRAJECTORIES_PER_JOB = 1_000_000

EXAMPLE_TASKS = ("drop_trash", "bimanual_box")

# The stages of the full pipeline in order (shared/pipeline.py lists those that have landed).
STAGE_ORDER = ("ingest", "reconstruct", "configure", "plan", "render", "package", "report")
StageName = Literal["ingest", "reconstruct", "configure", "plan", "render", "package", "report"]

IDENTIFIER_PATTERN = r"^[a-z][a-z0-9_]*$"
Identifier = Annotated[str, StringConstraints(pattern=IDENTIFIER_PATTERN, min_length=1, max_length=64)]

T = TypeVar("T")


class _Spec(BaseModel):
    # Frozen: a spec is a value; change it with model_copy(update=...). No NaN/inf: they would pass ge/le.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _no_duplicates(values: Sequence[T], what: str, key: Callable[[T], Hashable] | None = None) -> None:
    seen: set[Hashable] = set()
    duplicates: list[str] = []
    for v in values:
        k = key(v) if key is not None else v
        if k in seen and repr(k) not in duplicates:
            duplicates.append(repr(k))
        seen.add(k)
    if duplicates:
        raise ValueError(f"duplicate {what}: {', '.join(duplicates)}; list each once")


# ----------------------------------------------------------------------------------------------------
# Ranges


class Range(_Spec):
    """A closed interval ``[min, max]`` sampled uniformly; ``min == max`` is a constant."""

    min: float = Field(
        description="Lower end of the interval (inclusive), in the unit of the field using it."
    )
    max: float = Field(description="Upper end of the interval (inclusive); must be >= min.")

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.min > self.max:
            raise ValueError(f"range min ({self.min}) is greater than max ({self.max}); swap them")
        return self


def _within(lo: float, hi: float) -> AfterValidator:
    """Validator keeping a :class:`Range` inside ``[lo, hi]``."""

    def check(r: Range) -> Range:
        if r.min < lo or r.max > hi:
            raise ValueError(f"range [{r.min}, {r.max}] must lie within [{lo}, {hi}]")
        return r

    return AfterValidator(check)


def _range(lo: float, hi: float) -> Range:
    return Range(min=lo, max=hi)


# ----------------------------------------------------------------------------------------------------
# Scenes


class SceneImport(_Spec):
    """An externally reconstructed or generated world to plan and render in."""

    kind: Literal["marble", "splat_ply", "mesh"] = Field(
        description=(
            "'marble': a World Labs Marble export (SPZ/PLY splats + collider GLB); 'splat_ply': a 3D "
            "Gaussian splat .ply with a collider mesh beside it; 'mesh': a textured mesh, rendered as is."
        )
    )
    uri: str = Field(
        min_length=1,
        max_length=2048,
        description=(
            "Where the world is: a path relative to the uploaded demo bundle (e.g. 'worlds/kitchen.spz') "
            "or a storage key/URL (e.g. 's3://bucket/worlds/kitchen/'); resolved when the job starts."
        ),
    )
    metres_per_unit: float | None = Field(
        default=None,
        gt=0.0,
        le=1000.0,
        description=(
            "Metric scale of the world. None: estimate it (the paper recovers Marble scenes' scale from "
            "VLM-inferred entity heights; our default registers support-surface heights)."
        ),
    )

    @field_validator("uri")
    @classmethod
    def _relative_or_url(cls, uri: str) -> str:
        if uri != uri.strip() or any(ord(c) < 32 for c in uri):
            raise ValueError("uri must not contain leading/trailing whitespace or control characters")
        if "://" not in uri:
            if uri.startswith("/") or "\\" in uri:
                raise ValueError(
                    "a demo-relative uri must be a relative POSIX path (no leading '/', no '\\')"
                )
            if ".." in uri.split("/"):
                raise ValueError("a demo-relative uri must not contain '..' segments")
        return uri


class ScenesSpec(_Spec):
    """Which worlds trajectories are generated in (paper: reconstructed source scene + generated worlds)."""

    source: bool = Field(
        default=True, description="Generate in the source scene reconstructed from the demo itself."
    )
    sim_layouts: list[Annotated[int, Field(ge=1, le=1_000_000)]] = Field(
        default_factory=list,
        max_length=1000,
        description=(
            "Ids of generated simulated house layouts to add (>= 1; layout 0 is the demo house, i.e. the "
            "source scene). Each id is one more world."
        ),
    )
    imports: list[SceneImport] = Field(
        default_factory=list,
        max_length=1000,
        description="Imported worlds (e.g. Marble worlds, each generated from one photo); one world each.",
    )
    placements_per_scene: int = Field(
        default=16,
        ge=1,
        le=100_000,
        description=(
            "Object initial placements pre-sampled offline per scene from its support regions; the planner "
            "draws each trajectory's start configuration from this pool."
        ),
    )

    @field_validator("sim_layouts")
    @classmethod
    def _unique_layouts(cls, v: list[int]) -> list[int]:
        _no_duplicates(v, "sim_layouts")
        return v

    @field_validator("imports")
    @classmethod
    def _unique_imports(cls, v: list[SceneImport]) -> list[SceneImport]:
        _no_duplicates(v, "imports (same uri)", key=lambda s: s.uri)
        return v

    @model_validator(mode="after")
    def _some_scene(self) -> ScenesSpec:
        if not (self.source or self.sim_layouts or self.imports):
            raise ValueError("no scene selected: set source=true or list sim_layouts or imports")
        return self

    @property
    def n_scenes(self) -> int:
        return int(self.source) + len(self.sim_layouts) + len(self.imports)


# ----------------------------------------------------------------------------------------------------
# Planning (appendix "Whole-Body Motion Planning")


class BaseCandidatesSpec(_Spec):
    """Base candidates on SE(2) around the target object: concentric rings crossed by rays."""

    rings: int = Field(
        default=6,
        ge=1,
        le=64,
        description="Number of concentric rings around the target object, radii evenly spaced over radius_m.",
    )
    radius_m: Annotated[Range, _within(0.05, 5.0)] = Field(
        default=_range(0.45, 1.0),
        description=(
            "Ring radii (m): planar distance from the object to the base origin, innermost to outermost. "
            "Not given in the paper; 0.45-1.0 m suits TIAGo-sized arms."
        ),
    )
    rays: int = Field(
        default=16,
        ge=1,
        le=360,
        description=(
            "Number of rays radiating from the object, fanned around the source base pose's bearing; one "
            "candidate per ring x ray."
        ),
    )
    ray_spread_deg: float = Field(
        default=180.0,
        gt=0.0,
        le=180.0,
        description=(
            "Half-width (deg) of the ray fan about the source base pose's bearing from the object; 180 = all "
            "around the object."
        ),
    )
    include_source: bool = Field(
        default=True,
        description="Try the source demo's object-relative base pose, first (so first_feasible prefers it).",
    )


class VisibilityWeights(_Spec):
    """Weights of the visibility cost C_vis (paper eq. vis_cost); values left open by the paper."""

    visible_ratio: float = Field(
        default=1.0,
        ge=0.0,
        le=1000.0,
        description="w_rho: weight of (1 - visible ratio rho_vis) along the path.",
    )
    facing: float = Field(
        default=1.0, ge=0.0, le=1000.0, description="w_c: weight of (1 - mean facing cosine c_bar) / 2."
    )
    terminal_facing: float = Field(
        default=0.5,
        ge=0.0,
        le=1000.0,
        description="w_f: weight of the terminal facing error |theta_err| / pi.",
    )
    path_length: float = Field(
        default=0.1, ge=0.0, le=1000.0, description="w_xy: weight per metre of travelled distance L_xy."
    )
    yaw_change: float = Field(
        default=0.1, ge=0.0, le=1000.0, description="w_psi: weight of the cumulative yaw change Psi_yaw / pi."
    )


class VisibilitySpec(_Spec):
    """Keeping the target object in the head camera's view during navigation (paper eq. vis_step)."""

    gate: bool = Field(
        default=False,
        description=(
            "Strict visibility gate: hard-reject candidates whose path is not fully visible. Off (paper "
            "default): visibility only enters the ranking cost."
        ),
    )
    fov_margin_deg: float = Field(
        default=5.0,
        ge=0.0,
        lt=45.0,
        description=(
            "theta_max = (head camera horizontal FoV / 2) - this margin (deg): the largest angle between the "
            "head forward axis and the head-to-object direction that counts as in view. The paper leaves "
            "theta_max open; deriving it from the camera keeps it embodiment-independent."
        ),
    )
    facing_cos_min: float = Field(
        default=0.5,
        ge=-1.0,
        le=1.0,
        description="c_min: smallest facing cosine c_i counted as visible (open in the paper; 0.5 = 60 deg).",
    )
    occlusion: bool = Field(
        default=True,
        description="Ray-cast from the head to the object; a blocked ray makes the step invisible.",
    )
    respin: bool = Field(
        default=True,
        description=(
            "When line of sight is lost mid-route, insert a yaw-only spin to re-face the object and replan "
            "the remainder from the new heading."
        ),
    )
    weights: VisibilityWeights = Field(
        default=VisibilityWeights(), description="Weights of the visibility cost used by the min_cost policy."
    )


class IKSpec(_Spec):
    """Multi-seed whole-body IK (seeded from the current and source postures, then random)."""

    seeds: int = Field(
        default=8,
        ge=1,
        le=1000,
        description="IK seeds per target: the current and source postures first, then random ones.",
    )
    max_iterations: int = Field(default=200, ge=1, le=100_000, description="Iterations per seed.")
    position_tolerance_m: float = Field(
        default=0.002,
        gt=0.0,
        le=0.1,
        description="End-effector position error (m) at which IK has converged.",
    )
    rotation_tolerance_deg: float = Field(
        default=1.0,
        gt=0.0,
        le=30.0,
        description="End-effector rotation error (deg) at which IK has converged.",
    )


class BaseRRTConnectSpec(_Spec):
    """RRT-Connect over SE(2) for the base path (collision-checked against the scene mesh)."""

    time_limit_s: float = Field(
        default=1.0, gt=0.0, le=120.0, description="Planning time limit per query (s)."
    )
    range_m: float | None = Field(
        default=None,
        gt=0.0,
        le=10.0,
        description="Largest tree extension step (m); None = OMPL's default (a fraction of the extent).",
    )


class ArmRRTConnectSpec(_Spec):
    """Joint-space RRT-Connect for the arm approach from the navigation pose to the segment start."""

    max_checks: int = Field(
        default=15000,
        ge=100,
        le=10_000_000,
        description="Collision-checked states per query: the search's budget, the same on any machine.",
    )
    first_pass_checks: int | None = Field(
        default=5000,
        ge=100,
        le=10_000_000,
        description="Budget of a candidate's first search; one that runs out is retried with max_checks "
        "after the other feasible candidates failed (None = max_checks at once).",
    )
    time_limit_s: float = Field(
        default=30.0, gt=0.0, le=120.0, description="Wall-clock cap per query on top of max_checks (s)."
    )
    range_rad: float | None = Field(
        default=None,
        gt=0.0,
        le=6.3,
        description="Largest tree extension step in joint space (rad); None = OMPL's default.",
    )


class BaseLimitsSpec(_Spec):
    """Limits the retimed turn-drive-turn base motion respects (capped further by the robot's own limits)."""

    linear_velocity_m_s: float = Field(default=0.5, gt=0.0, le=5.0, description="v: base speed limit (m/s).")
    angular_velocity_deg_s: float = Field(
        default=45.0, gt=0.0, le=720.0, description="omega: base yaw-rate limit (deg/s)."
    )
    linear_acceleration_m_s2: float = Field(
        default=0.5, gt=0.0, le=10.0, description="a: base linear acceleration limit (m/s^2)."
    )
    angular_acceleration_deg_s2: float = Field(
        default=90.0, gt=0.0, le=3600.0, description="Base yaw acceleration limit (deg/s^2)."
    )


class ArmLimitsSpec(_Spec):
    """Limits for retiming arm motions (approach paths, drift recovery)."""

    velocity_scale: float = Field(
        default=0.5,
        gt=0.0,
        le=1.0,
        description="Fraction of each joint's URDF velocity limit used when retiming.",
    )
    acceleration_rad_s2: float = Field(
        default=2.0, gt=0.0, le=100.0, description="Joint acceleration limit (rad/s^2, revolute joints)."
    )


class PlanningSpec(_Spec):
    """Whole-body motion planning: navigation, arm approach, object-relative replay."""

    policy: Literal["min_cost", "first_feasible"] = Field(
        default="min_cost",
        description=(
            "Which feasible base candidate is committed: the one with the lowest visibility cost C_vis, or "
            "the first feasible one."
        ),
    )
    completed_floor: bool = Field(
        default=True,
        description="Configure and plan on floor the reconstruction completed within the room's bounds "
        "(never observed); completed walls and ceiling stay obstacles either way.",
    )
    unobserved_obstacles: bool = Field(
        default=True,
        description="Treat space no camera saw as occupied: the reconstruction's frontier between observed "
        "free and unobserved space joins the collider of configure, planning and the checker (the "
        "completed floor stays drivable). Off, unobserved space counts as free, as in earlier versions.",
    )
    base_candidates: BaseCandidatesSpec = Field(
        default=BaseCandidatesSpec(), description="How base candidates are sampled around the object."
    )
    visibility: VisibilitySpec = Field(default=VisibilitySpec(), description="Visibility test and cost.")
    ik: IKSpec = Field(default=IKSpec(), description="Whole-body IK solver settings.")
    base_rrt: BaseRRTConnectSpec = Field(
        default=BaseRRTConnectSpec(), description="RRT-Connect over SE(2) for navigation."
    )
    arm_rrt: ArmRRTConnectSpec = Field(
        default=ArmRRTConnectSpec(), description="Joint-space RRT-Connect for the arm approach."
    )
    base_limits: BaseLimitsSpec = Field(
        default=BaseLimitsSpec(), description="Base velocity/acceleration limits."
    )
    arm_limits: ArmLimitsSpec = Field(
        default=ArmLimitsSpec(), description="Arm velocity/acceleration limits."
    )
    symmetric_yaw_variants: int = Field(
        default=16,
        ge=1,
        le=72,
        description=(
            "Object-yaw variants tried for rotationally symmetric objects, evenly spaced over 360 deg "
            "(1 = only the sampled yaw); each variant gets the candidate rays nearest its own "
            "object-relative source pose. The paper tries 'several'; the count is ours (one per ray)."
        ),
    )
    collision_margin_m: float = Field(
        default=0.02, ge=0.0, le=0.5, description="Clearance (m) kept between the robot and the scene."
    )
    attempts_per_trajectory: int = Field(
        default=10,
        ge=1,
        le=10_000,
        description="Placements tried for one trajectory before it is recorded as a planning failure.",
    )


# ----------------------------------------------------------------------------------------------------
# Corrective State Expansion (appendix "Corrective State Expansion")


class ObjectStateExpansionSpec(_Spec):
    """Perturb the object group rigidly about its centroid with the base parked, then re-solve IK."""

    enabled: bool = Field(default=True, description="Apply Object State Expansion.")
    probability: float = Field(
        default=1.0, ge=0.0, le=1.0, description="Fraction of trajectories it is applied to (our addition)."
    )
    x_range_m: Annotated[Range, _within(-1.0, 1.0)] = Field(
        default=_range(-0.10, 0.10),
        description="delta_x ~ U(R_t) (m), asymmetric allowed; the paper leaves R_t open.",
    )
    y_range_m: Annotated[Range, _within(-1.0, 1.0)] = Field(
        default=_range(-0.10, 0.10),
        description="delta_y ~ U(R_t) (m), asymmetric allowed.",
    )
    z_range_m: Annotated[Range, _within(-0.5, 0.5)] = Field(
        default=_range(0.0, 0.0),
        description="delta_z ~ U(R_t) (m); 0 by default so objects stay on their support surface.",
    )
    yaw_range_deg: Annotated[Range, _within(-180.0, 180.0)] = Field(
        default=_range(-10.0, 10.0),
        description="delta_psi ~ U(R_psi) (deg) about world z through the group centroid; R_psi is open in "
        "the paper: +-10 deg puts the drifts a policy makes (drift coverage, docs/cse.md) in the data.",
    )
    frame: Literal["world", "base"] = Field(
        default="world",
        description="Frame the translation is drawn in: world (paper default) or the parked base frame.",
    )
    candidates: int = Field(
        default=8,
        ge=1,
        le=1000,
        description="Perturbations drawn; of the accepted ones, the smallest worst-arm error is kept.",
    )
    ik_seeds: int = Field(
        default=16,
        ge=1,
        le=1000,
        description="Enlarged IK seed set (the perturbed target may leave the original seed's basin).",
    )
    eps_p_m: float = Field(
        default=0.01, gt=0.0, le=0.1, description="epsilon_p: per-arm position acceptance tolerance (m)."
    )
    eps_R_deg: float = Field(
        default=3.0, gt=0.0, le=45.0, description="epsilon_R: per-arm rotation acceptance tolerance (deg)."
    )
    replay_check_frames: int = Field(
        default=3,
        ge=0,
        le=1000,
        description="Evenly spaced replay frames re-checked (IK + collision) under the fixed base; 0 = none.",
    )


class NavStartConeSpec(_Spec):
    """New navigation starts in an area-uniform cone behind the endpoint, with closed-form co-rotation."""

    enabled: bool = Field(default=True, description="Sample new navigation starts in the cone.")
    probability: float = Field(
        default=1.0, ge=0.0, le=1.0, description="Fraction of navigation segments it is applied to (ours)."
    )
    radius_m: float = Field(
        default=1.0,
        gt=0.0,
        le=10.0,
        description="R: cone radius (m), p_s = p_e + R sqrt(u) [cos phi, sin phi].",
    )
    half_angle_deg: float = Field(
        default=30.0,
        gt=0.0,
        le=180.0,
        description="alpha: cone half-angle (deg) about -d_app, Delta_theta ~ U(-alpha, alpha); value ours.",
    )
    attempts: int = Field(
        default=10,
        ge=1,
        le=10_000,
        description="Starts drawn until one has a collision-free densified path; none = keep the nominal.",
    )


class ArmDriftSpec(_Spec):
    """Bounded Gaussian joint noise at a random navigation frame, then an ease-out recovery."""

    enabled: bool = Field(default=True, description="Inject arm drift during navigation.")
    probability: float = Field(
        default=1.0, ge=0.0, le=1.0, description="Fraction of navigation segments it is applied to (ours)."
    )
    sigma_rad: list[Annotated[float, Field(ge=0.0, le=1.0)]] = Field(
        default=[0.02, 0.04, 0.08],
        min_length=1,
        max_length=16,
        description=(
            "Noise standard deviation per joint group (rad), proximal to distal (shoulder ... wrist), "
            "non-decreasing; interpolated over each arm's joints so any arm length works. Values ours."
        ),
    )
    max_rad: float = Field(
        default=0.25,
        gt=0.0,
        le=1.5,
        description="Bound on each joint's noise (rad): samples are clipped to it.",
    )
    recovery_s: float = Field(
        default=1.5, gt=0.0, le=30.0, description="Duration (s) of the ease-out back to the carried pose."
    )
    attempts: int = Field(
        default=5,
        ge=1,
        le=100,
        description="Noise samples tried per navigation until one keeps every frame collision-free (ours).",
    )

    @field_validator("sigma_rad")
    @classmethod
    def _graduated(cls, v: list[float]) -> list[float]:
        if any(b < a for a, b in zip(v, v[1:], strict=False)):
            raise ValueError("sigma_rad must be non-decreasing from proximal (shoulder) to distal (wrist)")
        return v


class ApproachCycloidSpec(_Spec):
    """Replace the approach-to-object segment with a cone-cycloid EE trajectory (FieldGen)."""

    enabled: bool = Field(default=True, description="Replace approach segments with cone-cycloid approaches.")
    probability: float = Field(
        default=1.0, ge=0.0, le=1.0, description="Fraction of approach segments it is applied to (ours)."
    )
    half_angle_deg: float = Field(
        default=30.0,
        gt=0.0,
        le=90.0,
        description="Half-angle (deg) of the cone behind the target gripper pose the start is sampled in.",
    )
    start_distance_m: Annotated[Range, _within(0.01, 1.0)] = Field(
        default=_range(0.05, 0.15),
        description="Distance (m) of the sampled start from the target gripper pose, along the cone.",
    )
    eps_p_m: float = Field(
        default=0.005,
        gt=0.0,
        le=0.05,
        description="Per-frame IK position tolerance (m); 'tight' in the paper.",
    )
    eps_R_deg: float = Field(
        default=2.0, gt=0.0, le=30.0, description="Per-frame IK rotation tolerance (deg)."
    )
    attempts: int = Field(
        default=10, ge=1, le=10_000, description="Starts drawn until every frame passes IK and collision."
    )


class RobotStateExpansionSpec(_Spec):
    """Perturb the robot's own state: navigation start, arm drift, approach."""

    nav_start_cone: NavStartConeSpec = Field(
        default=NavStartConeSpec(), description="Navigation phase: new starts in a cone behind the endpoint."
    )
    arm_drift: ArmDriftSpec = Field(
        default=ArmDriftSpec(), description="Navigation phase: arm joint noise with ease-out recovery."
    )
    approach_cycloid: ApproachCycloidSpec = Field(
        default=ApproachCycloidSpec(), description="Manipulation phase: cone-cycloid approach to the object."
    )


class CSESpec(_Spec):
    """Corrective State Expansion; every expanded sample is re-validated for feasibility and collision."""

    enabled: bool = Field(
        default=True, description="Master switch; false = plain planning (the paper's 'w/o CSE' ablation)."
    )
    object_state_expansion: ObjectStateExpansionSpec = Field(
        default=ObjectStateExpansionSpec(), description="Object State Expansion."
    )
    robot_state_expansion: RobotStateExpansionSpec = Field(
        default=RobotStateExpansionSpec(), description="Robot State Expansion."
    )


# ----------------------------------------------------------------------------------------------------
# Rendering and outputs


class DomainRandomizationSpec(_Spec):
    """Lighting and colour randomisation, drawn once per trajectory from a seeded stream."""

    enabled: bool = Field(default=True, description="Apply domain randomisation.")
    seed: int | None = Field(
        default=None,
        ge=0,
        le=2**63 - 1,
        description="Seed of the randomisation stream; None = derived from the spec's top-level seed.",
    )
    light_azimuth_deg: Annotated[Range, _within(-360.0, 360.0)] = Field(
        default=_range(-180.0, 180.0), description="Key-light azimuth (deg) in the world xy plane from +x."
    )
    light_elevation_deg: Annotated[Range, _within(0.0, 90.0)] = Field(
        default=_range(45.0, 85.0), description="Key-light elevation (deg) above the world xy plane."
    )
    ambient: Annotated[Range, _within(0.0, 1.0)] = Field(
        default=_range(0.35, 0.55), description="Ambient light level, a fraction of full intensity."
    )
    brightness: Annotated[Range, _within(0.0, 3.0)] = Field(
        default=_range(0.9, 1.1),
        description="Brightness factor (1 = unchanged); small by default ('minimal' in the paper).",
    )
    contrast: Annotated[Range, _within(0.0, 3.0)] = Field(
        default=_range(0.95, 1.05), description="Contrast factor (1 = unchanged)."
    )
    saturation: Annotated[Range, _within(0.0, 3.0)] = Field(
        default=_range(0.95, 1.05), description="Saturation factor (1 = unchanged)."
    )
    hue_shift_deg: Annotated[Range, _within(-180.0, 180.0)] = Field(
        default=_range(-3.0, 3.0), description="Hue rotation (deg on the colour wheel)."
    )


class RenderSpec(_Spec):
    """Observations per camera: splat background + mesh foreground, composited."""

    cameras: list[Identifier] = Field(
        default=["head", "left_wrist", "right_wrist"],
        min_length=1,
        max_length=16,
        description="Robot cameras to render (registry camera names; checked per robot when planning).",
    )
    resolution: Literal["policy", "full"] = Field(
        default="policy",
        description=(
            "'policy': every camera at 224x224, what the policy consumes; 'full': head 1280x800 and wrists "
            "800x480, the paper's high-resolution videos."
        ),
    )
    fps: int = Field(
        default=15,
        ge=1,
        le=60,
        description="Frame rate of the generated data (trajectories are resampled to it); the paper uses 30.",
    )
    codec: Literal["h264", "av1"] = Field(
        default="h264", description="Video codec (libx264 or libsvtav1); h264 decodes everywhere."
    )
    depth: bool = Field(default=False, description="Also render and store depth per camera.")
    domain_randomization: DomainRandomizationSpec = Field(
        default=DomainRandomizationSpec(), description="Lighting and colour randomisation."
    )

    @field_validator("cameras")
    @classmethod
    def _unique_cameras(cls, v: list[str]) -> list[str]:
        _no_duplicates(v, "cameras")
        return v

    def image_size(self, camera: str, head_camera: str = "head") -> tuple[int, int]:
        """(width, height) of ``camera``; ``head_camera`` is the robot's head camera name (registry)."""
        if self.resolution == "policy":
            return POLICY_RESOLUTION
        return FULL_HEAD_RESOLUTION if camera == head_camera else FULL_WRIST_RESOLUTION


class ReconstructionSpec(_Spec):
    """How the world is reconstructed from the demo (paper: "Worlds Reconstruction and Generation")."""

    voxel_m: float = Field(
        default=0.02,
        ge=0.005,
        le=0.1,
        description="TSDF voxel edge of the background scene; memory grows with its inverse cube.",
    )
    frame_stride: int = Field(
        default=4, ge=1, le=100, description="Fuse every n-th head-camera frame of the navigation segments."
    )
    refine_poses: bool = Field(
        default=True,
        description="Correct odometry drift by frame-to-model ICP of the head-camera depth (planar).",
    )
    fuse_cameras: Literal["all", "head"] = Field(
        default="all",
        description="Cameras fused into the scene: every camera of the bundle (head and wrists, each with "
        "its self-mask, object masks and the head's drift correction) or the head alone.",
    )
    complete_footprints: bool = Field(
        default=True,
        description="Complete the support surface beneath where the demo's objects stood (they hid it).",
    )
    complete_structure: bool = Field(
        default=True,
        description="Complete floor, walls and ceiling no camera saw, within the room's observed bounds.",
    )
    unobserved_floor_layer_m: float = Field(
        default=0.35,
        ge=0.0,
        le=2.0,
        description="The frontier of space no camera saw (an obstacle to planning, see "
        "planning.unobserved_obstacles) starts this high: below it the base drives on observed, driven or "
        "completed floor, as the occupancy grid decides (a head camera looking ahead rarely sees the floor "
        "beside the robot). 0 closes unobserved space down to the floor.",
    )
    completion_inpainter: Literal["telea", "exemplar"] = Field(
        default="telea",
        description="Colour of completed surfaces: OpenCV's Telea inpainting or exemplar synthesis from the "
        "observed part of the same plane.",
    )
    splat_spacing_m: float = Field(
        default=0.01,
        ge=0.002,
        le=0.1,
        description="Mean spacing of the Gaussians seeded on the fused surface (count = area / spacing^2).",
    )
    refine_splat_iters: int = Field(
        default=0,
        ge=0,
        le=10_000,
        description="Photometric refinement steps of the seeded Gaussians on the recorded views (0 = off).",
    )
    object_voxel_m: float = Field(
        default=0.003,
        ge=0.001,
        le=0.02,
        description="TSDF voxel edge of the object meshes (object frame).",
    )
    held_out_views: int = Field(
        default=10,
        ge=0,
        le=100,
        description="Head-camera views left out of fusion and rendered for the report's comparison (PSNR).",
    )


OutputFormat = Literal["lerobot_v3", "lerobot_v2.1", "hdf5"]


class OutputsSpec(_Spec):
    """What the job hands back."""

    formats: list[OutputFormat] = Field(
        default=["lerobot_v3", "lerobot_v2.1"],
        min_length=1,
        max_length=3,
        description="Dataset formats: LeRobot v3.0 (LeRobot itself), v2.1 (what openpi reads), HDF5.",
    )
    preview: bool = Field(default=True, description="Also write a short preview video and contact sheet.")

    @field_validator("formats")
    @classmethod
    def _unique_formats(cls, v: list[str]) -> list[str]:
        _no_duplicates(v, "formats")
        return v


# ----------------------------------------------------------------------------------------------------
# The spec


class TaskSpec(_Spec):
    """Everything a job needs besides the demo: where, how many, how to plan, expand, render and package."""

    spec_version: Literal[1] = Field(default=SPEC_VERSION, description="Version of this spec's schema.")
    pipeline_version: Literal[1] = Field(
        default=PIPELINE_VERSION,
        description="Version of the generation method; with the same seed and version a job is reproducible.",
    )
    instruction: str | None = Field(
        default=None,
        min_length=1,
        max_length=1000,
        description="Language instruction stored with every episode; None = the demo's task instruction.",
    )
    robots: list[Identifier] = Field(
        default=["tiago_dual"],
        min_length=1,
        max_length=16,
        description=(
            "Target embodiments (robot registry ids); ids other than the demo's robot are cross-embodiment "
            "targets. Existence is checked against the registry when the job is created."
        ),
    )
    stop_after: StageName | None = Field(
        default=None,
        description=(
            "Run the stages up to and including this one, e.g. 'reconstruct' to inspect the world before "
            "paying for planning and rendering; None = the whole pipeline."
        ),
    )
    scenes: ScenesSpec = Field(default=ScenesSpec(), description="Worlds to generate in.")
    reconstruction: ReconstructionSpec = Field(
        default=ReconstructionSpec(), description="Background and object reconstruction from the demo."
    )
    trajectories_per_scene: int = Field(
        default=4, ge=1, le=100_000, description="Trajectories generated per scene and per robot."
    )
    min_accepted: int = Field(
        default=1,
        ge=0,
        le=MAX_TRAJECTORIES_PER_JOB,
        description=(
            "The job fails when planning accepts fewer trajectories than this in all (its error names the "
            "failure causes); 0 lets an empty job succeed."
        ),
    )
    seed: int = Field(
        default=0,
        ge=0,
        le=2**63 - 1,
        description="Seed of every random stream; the same seed gives the same data.",
    )
    plan_shard_size: int = Field(
        default=8, ge=1, le=10_000, description="Trajectories per planning shard (the unit of retry)."
    )
    render_frames_per_shard: int = Field(
        default=1800,
        ge=1,
        le=1_000_000,
        description=(
            "Time steps per render shard (all cameras of one step count once); a longer trajectory spans "
            "several shards."
        ),
    )
    planning: PlanningSpec = Field(default=PlanningSpec(), description="Whole-body motion planning.")
    cse: CSESpec = Field(default=CSESpec(), description="Corrective State Expansion.")
    render: RenderSpec = Field(default=RenderSpec(), description="Rendering of the observations.")
    outputs: OutputsSpec = Field(default=OutputsSpec(), description="Dataset formats and previews.")

    @field_validator("instruction")
    @classmethod
    def _not_blank(cls, v: str | None) -> str | None:
        if v is not None and not v.strip():
            raise ValueError("instruction must not be blank; omit it (null) to use the demo's instruction")
        return v.strip() if v is not None else None

    @field_validator("robots")
    @classmethod
    def _unique_robots(cls, v: list[str]) -> list[str]:
        _no_duplicates(v, "robots")
        return v

    @model_validator(mode="after")
    def _min_accepted_reachable(self) -> TaskSpec:
        if self.min_accepted > self.n_trajectories:
            raise ValueError(
                f"min_accepted ({self.min_accepted}) exceeds the trajectories this job asks for "
                f"({self.n_trajectories}: scenes x robots x trajectories_per_scene); lower it or ask for more"
            )
        return self

    @model_validator(mode="after")
    def _job_size(self) -> TaskSpec:
        if self.n_trajectories > MAX_TRAJECTORIES_PER_JOB:
            raise ValueError(
                f"{self.n_trajectories} trajectories ({self.scenes.n_scenes} scenes x {len(self.robots)} "
                f"robots x {self.trajectories_per_scene} per scene) exceed {MAX_TRAJECTORIES_PER_JOB}; "
                "split the job into several"
            )
        return self

    @property
    def n_trajectories(self) -> int:
        """Trajectories the job asks for: scenes x robots x trajectories_per_scene."""
        return self.scenes.n_scenes * len(self.robots) * self.trajectories_per_scene


def check_robots(spec: TaskSpec, known: set[str]) -> list[str]:
    """Messages for robot ids in ``spec`` missing from ``known`` (the registry ids); empty when all exist."""
    listing = ", ".join(sorted(known)) or "(none)"
    return [
        f"robots[{i}]: unknown robot {rid!r}; known robots: {listing}"
        for i, rid in enumerate(spec.robots)
        if rid not in known
    ]


def example_spec(task: str) -> TaskSpec:
    """A small spec (a handful of trajectories) for one of the simulated tasks in :data:`EXAMPLE_TASKS`."""
    if task == "drop_trash":
        # Single arm: pick the can from the table, drop it in the bin. The can is rotationally symmetric.
        # One trajectory per world (the source room and one generated layout): `make demo` renders them
        # at the policy resolution on a laptop's CPU in minutes; scale with trajectories_per_scene.
        return TaskSpec(
            robots=["tiago_dual"],
            scenes=ScenesSpec(source=True, sim_layouts=[1], placements_per_scene=8),
            trajectories_per_scene=1,
            plan_shard_size=1,
        )
    if task == "bimanual_box":
        # Both hands hold the box: tighter object perturbations keep both grasps reachable at once.
        return TaskSpec(
            robots=["tiago_dual"],
            scenes=ScenesSpec(source=True, sim_layouts=[1], placements_per_scene=8),
            trajectories_per_scene=2,
            plan_shard_size=2,
            cse=CSESpec(
                object_state_expansion=ObjectStateExpansionSpec(
                    x_range_m=_range(-0.06, 0.06),
                    y_range_m=_range(-0.06, 0.06),
                    yaw_range_deg=_range(-5.0, 5.0),
                    candidates=12,
                )
            ),
        )
    raise ValueError(f"no example spec for task {task!r}; known tasks: {', '.join(EXAMPLE_TASKS)}")


def spec_json_schema() -> dict[str, Any]:
    """The JSON schema of :class:`TaskSpec` (what OpenAPI shows)."""
    return TaskSpec.model_json_schema()
