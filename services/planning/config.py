"""The whole-body planner's settings (:class:`PlannerConfig`), one frozen dataclass for every stage of it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from services.expansion.config import CSEConfig
from services.planning.arm_path import JointPathConfig
from services.planning.base_candidates import BaseCandidateConfig
from services.planning.base_path import BasePathConfig
from services.planning.body_path import BodyPathConfig
from services.planning.collision_world import CollisionConfig
from services.planning.visibility import VisibilityWeights
from services.robots.ik import IKConfig

if TYPE_CHECKING:
    from services.spec import CSESpec, PlanningSpec


@dataclass(frozen=True)
class PlannerConfig:
    policy: str = "min_cost"  # "min_cost" | "first_feasible"
    candidates: BaseCandidateConfig = BaseCandidateConfig()
    # for a contact whose target two hands hold (the box): the hands keep the demo's grasp on either end,
    # so the base stands square to the object as the demo's did, a few degrees and centimetres off at most
    two_hand_candidates: BaseCandidateConfig = BaseCandidateConfig(
        rays=9, ray_spread_deg=16.0, ring_offsets_m=(0.0, -0.03, 0.03, -0.06, 0.06, -0.1, 0.1)
    )
    visibility_gate: bool = False
    fov_margin_deg: float = 5.0
    facing_cos_min: float = 0.5
    occlusion: bool = True
    respin: bool = True
    weights: VisibilityWeights = VisibilityWeights()
    ik_seeds: int = 8
    ik_max_iters: int = 200
    ik_pos_tol_m: float = 0.002
    ik_rot_tol_deg: float = 1.0
    base_path: BasePathConfig = BasePathConfig()
    # body-aware base paths (services/planning/body_path.py), tried after the whole-sweep disc; None: off
    # bounded by iterations (the same answer on any machine); the time limit is only a cap
    body_path: BodyPathConfig | None = BodyPathConfig(max_iters=1500, time_limit_s=5.0, near_ends_m=0.6)
    joint_path: JointPathConfig = JointPathConfig()
    base_v_max: float = 0.5
    base_w_max: float = math.radians(45.0)
    base_a_max: float = 0.5
    base_alpha_max: float = math.radians(90.0)
    arm_velocity_scale: float = 0.5
    arm_acceleration: float = 2.0
    symmetric_yaw_variants: int = 16
    collision: CollisionConfig = CollisionConfig()
    commit_tries: int = 8  # feasible candidates tried in cost order before the segment fails
    # state checks an arm search gets on a candidate's first try; one that runs out is retried with
    # joint_path.max_checks after the other feasible candidates failed (None: the full budget at once)
    first_pass_arm_checks: int | None = 5000
    grid_resolution_m: float = 0.05
    cse: CSEConfig | None = None  # Corrective State Expansion (services/expansion); None: plain planning

    @property
    def ik(self) -> IKConfig:
        return IKConfig(
            max_iters=self.ik_max_iters,
            pos_tol_m=self.ik_pos_tol_m * 0.5,
            rot_tol_rad=math.radians(self.ik_rot_tol_deg) * 0.5,
            n_random_seeds=self.ik_seeds,
            use_torso=True,
            use_base=False,
        )

    @classmethod
    def from_spec(cls, p: PlanningSpec, cse: CSESpec | None = None) -> PlannerConfig:
        """The planner's settings from the task spec's ``planning`` and ``cse`` sections (``cse`` None or
        disabled: plain planning), field by field; what the spec leaves out keeps this class's default.
        Angles given in degrees there are radians here."""
        w = p.visibility.weights
        return cls(
            policy=p.policy,
            candidates=BaseCandidateConfig(
                rings=p.base_candidates.rings,
                radius_min_m=p.base_candidates.radius_m.min,
                radius_max_m=p.base_candidates.radius_m.max,
                rays=p.base_candidates.rays,
                ray_spread_deg=p.base_candidates.ray_spread_deg,
                include_source=p.base_candidates.include_source,
            ),
            visibility_gate=p.visibility.gate,
            fov_margin_deg=p.visibility.fov_margin_deg,
            facing_cos_min=p.visibility.facing_cos_min,
            occlusion=p.visibility.occlusion,
            respin=p.visibility.respin,
            weights=VisibilityWeights(
                w_rho=w.visible_ratio,
                w_c=w.facing,
                w_f=w.terminal_facing,
                w_xy=w.path_length,
                w_psi=w.yaw_change,
            ),
            ik_seeds=p.ik.seeds,
            ik_max_iters=p.ik.max_iterations,
            ik_pos_tol_m=p.ik.position_tolerance_m,
            ik_rot_tol_deg=p.ik.rotation_tolerance_deg,
            base_path=BasePathConfig(time_limit_s=p.base_rrt.time_limit_s, range_m=p.base_rrt.range_m),
            joint_path=JointPathConfig(
                max_checks=p.arm_rrt.max_checks,
                time_limit_s=p.arm_rrt.time_limit_s,
                range_rad=p.arm_rrt.range_rad,
            ),
            first_pass_arm_checks=p.arm_rrt.first_pass_checks,
            base_v_max=p.base_limits.linear_velocity_m_s,
            base_w_max=math.radians(p.base_limits.angular_velocity_deg_s),
            base_a_max=p.base_limits.linear_acceleration_m_s2,
            base_alpha_max=math.radians(p.base_limits.angular_acceleration_deg_s2),
            arm_velocity_scale=p.arm_limits.velocity_scale,
            arm_acceleration=p.arm_limits.acceleration_rad_s2,
            symmetric_yaw_variants=p.symmetric_yaw_variants,
            collision=CollisionConfig(scene_margin_m=p.collision_margin_m),
            cse=None if cse is None or not cse.enabled else CSEConfig.from_spec(cse),
        )
