"""Drift coverage: how much of what a drifting policy reaches does a set of trajectories cover.

CSE exists so that a policy that drifts off the nominal path still finds itself in the data. Each metric
draws samples of drifted states around *nominal* states and counts a sample covered when some state of
the dataset under test lies inside a tolerance box around it; one metric per expansion:

* ``manipulation_start`` (Object State Expansion). State: the target object in the robot base frame,
  ``(x, y, yaw)``, at the first frame of the approach to a contact (the base parked). Samples: a random
  nominal + ``N(0, diag(manip_sigma))``; covered within ``+-manip_tol`` per axis.
* ``navigation`` (start cone). State: the base ``(x, y)`` relative to the target at rest, world axes, on
  every frame of the navigation toward the contact. Samples: on a random nominal final drive (the line
  the last straight drive comes in along, extended behind its start), at ``nav_distance_m`` from the
  target, displaced sideways by ``N(0, nav_lateral_sigma_m)``; covered within ``nav_tol_m``. Heading is
  left out: a straight drive's heading is tied to its bearing.
* ``arm_drift``. State: one arm joint during the navigation toward the contact. Samples: the nominal
  carried posture's value + the arm-drift noise of the spec (graduated sigma, clipped, as the expansion
  draws it: :func:`services.expansion.drift.sample_drift_offset`); covered within ``arm_tol_rad``. A
  one-dimensional marginal per joint, averaged over the arms' joints, so the number of trajectories need
  not grow with the dimension.
* ``approach`` (cone-cycloid). State: an active arm's end-effector position on the approach, in the frame
  of that trajectory's own pre-grasp pose (the EE at the contact's first frame). Samples: uniform in volume
  in the spec's approach cone behind the pre-grasp pose (the expansion's own sampler); covered within
  ``approach_tol_m`` of some approach frame. Every approach frame counts (the issue's "first 0.2 s" of an
  approach assumed approaches start in the cone; here the plain approach starts at the navigation
  posture and passes the cone only on its way in).

Nominals: :func:`contact_states` with ``nominal=True`` removes the expansions a trajectory recorded in
``feasibility["cse"]["events"]``: the object in the base frame before Object State Expansion, the
endpoint and drive heading before the start cone's co-rotation (and the object before its perturbation),
the carried posture (the navigation's last frame, which the drift has recovered by). A CSE-off
trajectory is its own nominal. A coverage figure is the mean over contacts of the covered fraction.

Relative figures (``manipulation_start_relative``, ``navigation_relative``): the same drift measured from
each trajectory's *own* nominal. When every trajectory parks at a nominal of its own (plain planning here
picks among many base candidates, so 60 configurations give 60 distinct nominals), a sample about one
nominal has one nearby state, its own trajectory's, and the absolute figure cannot exceed what that one
state covers: at best ``P(eps in the box) = erf(0.6/sqrt 2)^2 erf(1/sqrt 2) = 0.14`` when it sits on its
nominal, which is the CSE-off side. The relative figures pool the offsets instead: ``state - own nominal``
(x, y, yaw wrapped) against ``eps``, and every navigation frame in its own nominal final drive's
coordinates (:func:`drive_coordinates`) against the samples' (distance behind the drive's end, sideways).

Pure functions of trajectories (plus the robot's forward kinematics for the approach); the maps are
drawn with :func:`services.expansion.coverage.scatter_plot`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from services.expansion.config import (
    NAV_START_CONE,
    OBJECT_STATE,
    ApproachCycloidConfig,
    ArmDriftConfig,
    CSEConfig,
)
from services.expansion.coverage import final_leg_start, scatter_plot
from services.expansion.cycloid import sample_cone_cycloid_start
from services.expansion.drift import sample_drift_offset
from services.expansion.robot_state import graduated_arm_sigmas
from services.geometry.motion import wrap_angle

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
METRICS = ("manipulation_start", "navigation", "arm_drift", "approach")
# the same drift measured from each trajectory's own nominal (module docstring, relative figures)
RELATIVE = ("manipulation_start_relative", "navigation_relative")
STATIC_M = 0.005  # a contact's target stood still until its approach when it moved no more than this


@dataclass(frozen=True)
class CoverageConfig:
    """Samples and tolerances of the four metrics (module docstring); SI units."""

    n_samples: int = 2000  # per metric and contact
    manip_sigma: tuple[float, float, float] = (0.05, 0.05, math.radians(5.0))
    manip_tol: tuple[float, float, float] = (0.03, 0.03, math.radians(5.0))
    nav_distance_m: tuple[float, float] = (0.3, 1.5)
    nav_lateral_sigma_m: float = 0.15
    nav_tol_m: float = 0.05
    arm_tol_rad: float = 0.05
    approach_tol_m: float = 0.03
    # the expansions' own distributions: the spec's arm-drift noise and approach cone
    arm_drift: ArmDriftConfig = field(default_factory=ArmDriftConfig)
    approach_cone: ApproachCycloidConfig = field(default_factory=ApproachCycloidConfig)

    @classmethod
    def for_cse(cls, cse: CSEConfig | None) -> CoverageConfig:
        """The metrics' drift distributions from a CSE config (its defaults where an expansion is off)."""
        return cls(
            arm_drift=(cse.arm_drift if cse else None) or ArmDriftConfig(),
            approach_cone=(cse.approach_cycloid if cse else None) or ApproachCycloidConfig(),
        )


@dataclass
class ContactStates:
    """One trajectory's states around one contact (frames in the module docstring)."""

    manip: FloatArray | None = None  # (3,) target (x, y, yaw) in the base frame, approach start
    drive_end: FloatArray | None = None  # (2,) where the final drive ends, target-relative, world axes
    drive_dir: FloatArray | None = None  # (2,) unit direction of the final drive
    nav_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) target-relative
    nav_joints: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (K, A) arm joints
    carried: FloatArray | None = None  # (A,) arm joints at the navigation's last frame
    approach_ee: dict[str, FloatArray] = field(default_factory=dict)  # arm -> (M, 3), pre-grasp frame
    # nominal states: the target at rest minus the target the drive was planned to (Object State Expansion)
    target_shift: FloatArray = field(default_factory=lambda: np.zeros(2))


def _yaw(T: FloatArray) -> float:
    return math.atan2(float(T[1, 0]), float(T[0, 0]))


def _rot2(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def arm_indices(robot: Any) -> list[int]:
    """The arm joints of ``robot`` in registry order (the drift metric's joints)."""
    return [i for a in robot.spec.arms for i in robot.arm_joint_indices(a)]


def _events(traj: Any, kind: str) -> dict[int, dict[str, Any]]:
    rec = traj.feasibility.get("cse") or {}
    return {int(e["contact"]): e for e in rec.get("events", []) if e["kind"] == kind}


def contact_states(traj: Any, robot: Any, nominal: bool = False) -> dict[int, ContactStates]:
    """Contact index -> the trajectory's :class:`ContactStates`; ``nominal`` removes its recorded
    expansions (module docstring). A contact whose target moved before its approach (more than
    ``STATIC_M``: a box the hands carry to its place) is left out: no expansion applies to it (Object
    State Expansion and the start cone need a target that stood still since the first frame, and the
    hands arrive holding it)."""
    from services.robots.kinematics import ee_pose

    ose = _events(traj, OBJECT_STATE) if nominal else {}
    cone = _events(traj, NAV_START_CONE) if nominal else {}
    arms_j = arm_indices(robot)
    data = robot.new_data()
    out: dict[int, ContactStates] = {}
    carried_in: set[int] = set()
    segs = traj.segments
    for i, s in enumerate(segs):
        if s.kind != "contact" or s.contact is None or s.object is None:
            continue
        if s.contact in out or s.contact in carried_in:  # a contact split over segments: its first one
            continue
        k = s.contact
        approach = next((a for a in segs[:i] if a.kind == "approach" and a.contact == k), None)
        first = approach.start if approach is not None else s.start
        track = np.asarray(traj.objects[s.object][: first + 1, :3, 3])
        if float(np.linalg.norm(track - track[0], axis=1).max()) > STATIC_M:
            carried_in.add(k)  # no expansion applies to a target brought in by the hands
            continue
        st = out.setdefault(k, ContactStates())
        b = traj.base[first]
        T_obj = np.asarray(traj.objects[s.object][first])
        p = _rot2(-float(b[2])) @ (T_obj[:2, 3] - b[:2])
        st.manip = np.array([p[0], p[1], wrap_angle(_yaw(T_obj) - float(b[2]))])
        if k in ose:
            st.manip = np.array(
                [*ose[k]["p_base_obj_nominal"][:2], wrap_angle(float(st.manip[2]) - ose[k]["object_yaw"])]
            )
        # the navigation toward this contact: the last one before its approach (or the contact)
        j = next((n for n in range(i - 1, -1, -1) if segs[n].kind == "navigation"), None)
        if j is not None and segs[j].end - segs[j].start >= 2 and segs[j].end <= first + 1:
            nav = segs[j]
            T_rest = np.asarray(traj.objects[s.object][nav.end - 1])
            st.nav_xy = np.asarray(traj.base[nav.start : nav.end, :2] - T_rest[:2, 3])
            st.nav_joints = np.asarray(traj.joints[nav.start : nav.end][:, arms_j])
            st.carried = np.asarray(traj.joints[nav.end - 1, arms_j])
            end = np.asarray(traj.base[nav.end - 1])
            # the target the drive was planned to: before Object State Expansion moved it
            p_obj = (
                (np.linalg.inv(np.asarray(ose[k]["Delta"])) @ T_rest)[:2, 3] if k in ose else T_rest[:2, 3]
            )
            st.target_shift = T_rest[:2, 3] - p_obj
            if k in cone:
                # the cone co-rotated the endpoint and the drive about the object's vertical axis
                dpsi = float(cone[k]["co_rotation_yaw"])
                e = np.asarray(cone[k]["b_world_end"], dtype=np.float64)
                st.drive_end = _rot2(-dpsi) @ (e[:2] - p_obj)
                h = float(e[2]) - dpsi
                st.drive_dir = np.array([math.cos(h), math.sin(h)])
            else:
                start = final_leg_start(traj.base[nav.start : nav.end])
                d = end[:2] - start
                n = float(np.linalg.norm(d))
                st.drive_end = end[:2] - p_obj
                st.drive_dir = d / n if n > 1e-6 else np.array([math.cos(end[2]), math.sin(end[2])])
        if approach is not None:
            q_first = robot.q(traj.base[s.start], traj.joints[s.start])
            for arm in s.arms:
                T_pre_inv = np.linalg.inv(ee_pose(robot, data, q_first, arm))
                pts = [
                    (T_pre_inv @ ee_pose(robot, data, robot.q(traj.base[f], traj.joints[f]), arm))[:3, 3]
                    for f in range(approach.start, approach.end + 1)
                ]
                st.approach_ee[arm] = np.asarray(pts)
    return out


def gather_pairs(trajectories: list[Any], robot: Any) -> dict[int, list[tuple[ContactStates, ContactStates]]]:
    """Contact index -> (states, the same trajectory's nominal states), every trajectory with that contact."""
    out: dict[int, list[tuple[ContactStates, ContactStates]]] = {}
    for traj in trajectories:
        nominal = contact_states(traj, robot, nominal=True)
        for k, st in contact_states(traj, robot).items():
            if k in nominal:
                out.setdefault(k, []).append((st, nominal[k]))
    return out


def gather(trajectories: list[Any], robot: Any, nominal: bool = False) -> dict[int, list[ContactStates]]:
    """Contact index -> the states of every trajectory that has that contact."""
    out: dict[int, list[ContactStates]] = {}
    for traj in trajectories:
        for k, st in contact_states(traj, robot, nominal).items():
            out.setdefault(k, []).append(st)
    return out


# --------------------------------------------------------------------------------------------------
# samples around the nominals
# --------------------------------------------------------------------------------------------------


def manipulation_samples(nominals: FloatArray, cfg: CoverageConfig, rng: np.random.Generator) -> FloatArray:
    """(S, 3) drifted manipulation starts: a random nominal (N, 3) + Gaussian noise."""
    idx = rng.integers(0, len(nominals), cfg.n_samples)
    return np.asarray(nominals[idx] + rng.normal(size=(cfg.n_samples, 3)) * np.asarray(cfg.manip_sigma))


def navigation_samples(
    ends: FloatArray, dirs: FloatArray, cfg: CoverageConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Drifted navigation positions: on a random nominal final drive (ends (N, 2), unit dirs (N, 2), the
    drive extended behind its start), at a distance from the target uniform along the part of that line
    within ``nav_distance_m``, displaced sideways. Returns the positions (S, 2) and the same in the drive's
    own coordinates (S, 2) (:func:`drive_coordinates`). Drives whose line never comes within range are
    skipped."""
    lo, hi = cfg.nav_distance_m
    s = np.linspace(0.0, 2.0 * hi + 1.0, 4001)  # metres behind the drive's end
    lines = []
    for e, d in zip(ends, dirs, strict=True):
        r = np.linalg.norm(e[None] - s[:, None] * d[None], axis=1)
        ok = s[(r >= lo) & (r <= hi)]
        if len(ok):
            lines.append((e, d, ok))
    if not lines:
        return np.zeros((0, 2)), np.zeros((0, 2))
    out = np.empty((cfg.n_samples, 2))
    track = np.empty((cfg.n_samples, 2))
    step = s[1] - s[0]
    for n, li in enumerate(rng.integers(0, len(lines), cfg.n_samples)):
        e, d, ok = lines[li]
        t = float(ok[rng.integers(0, len(ok))]) + rng.uniform(-0.5, 0.5) * step
        side = rng.normal(0.0, cfg.nav_lateral_sigma_m)
        out[n] = e - t * d + np.array([-d[1], d[0]]) * side
        track[n] = (t, side)
    return out, track


def drive_coordinates(xy: FloatArray, end: FloatArray, direction: FloatArray) -> FloatArray:
    """(K, 2) positions ``xy`` (K, 2) in a drive's own coordinates: metres behind its end along it, and
    sideways (left of the drive positive)."""
    d = np.asarray(xy) - end[None]
    return np.stack([-(d @ direction), d @ np.array([-direction[1], direction[0]])], axis=1)


def arm_sigmas(robot: Any, cfg: ArmDriftConfig) -> FloatArray:
    """Per arm joint (registry order) the drift sigma, graduated along each chain as the expansion has it."""
    return np.concatenate(
        [graduated_arm_sigmas(cfg.sigma_rad, len(robot.arm_joint_indices(a))) for a in robot.spec.arms]
    )


def arm_samples(
    carried: FloatArray,
    sigma: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    cfg: CoverageConfig,
    rng: np.random.Generator,
) -> FloatArray:
    """(S, A) drifted arm postures: a random nominal carried posture (N, A) + the expansion's noise (clipped
    to ``+-n_sigma_bound sigma``, ``+-max_rad`` and the joint limits ``lower`` / ``upper`` (A,))."""
    drift = cfg.arm_drift
    out = np.empty((cfg.n_samples, carried.shape[1]))
    for n, i in enumerate(rng.integers(0, len(carried), cfg.n_samples)):
        q = carried[i]
        lo = np.maximum(lower, q - drift.max_rad)
        hi = np.minimum(upper, q + drift.max_rad)
        out[n] = q + sample_drift_offset(rng, q, sigma, lo, hi, drift.n_sigma_bound)
    return out


def approach_samples(
    approach_axis_ee: tuple[float, float, float], cfg: CoverageConfig, rng: np.random.Generator
) -> FloatArray:
    """(S, 3) EE start positions in the pre-grasp frame, uniform in volume in the approach cone."""
    c = cfg.approach_cone
    lo, hi = c.start_distance_m
    eye = np.eye(4)
    return np.asarray(
        [
            sample_cone_cycloid_start(rng, eye, lo, hi, c.half_angle_rad, approach_axis_ee)[:3, 3]
            for _ in range(cfg.n_samples)
        ]
    )


# --------------------------------------------------------------------------------------------------
# covered
# --------------------------------------------------------------------------------------------------


def covered_boxes(samples: FloatArray, states: FloatArray, tol: tuple[float, float, float]) -> BoolArray:
    """(S,) whether some state (M, 3) of ``(x, y, yaw)`` lies within ``+-tol`` of each sample (S, 3), the
    yaw difference wrapped."""
    if len(states) == 0 or len(samples) == 0:
        return np.zeros(len(samples), dtype=bool)
    d = samples[:, None, :] - states[None, :, :]
    d[..., 2] = (d[..., 2] + math.pi) % (2.0 * math.pi) - math.pi
    return np.asarray(np.any(np.all(np.abs(d) <= np.asarray(tol), axis=2), axis=1))


def covered_near(samples: FloatArray, states: FloatArray, radius: float) -> BoolArray:
    """(S,) whether some state (M, D) lies within ``radius`` (Euclidean) of each sample (S, D)."""
    if len(states) == 0 or len(samples) == 0:
        return np.zeros(len(samples), dtype=bool)
    dist, _ = cKDTree(states).query(samples, k=1, distance_upper_bound=radius * (1.0 + 1e-12))
    return np.asarray(np.isfinite(dist))


def covered_marginals(samples: FloatArray, states: FloatArray, tol: float) -> BoolArray:
    """(S, A) per joint whether some state (M, A) has that joint within ``tol`` of the sample's value."""
    out = np.zeros(samples.shape, dtype=bool)
    if len(states) == 0:
        return out
    for j in range(samples.shape[1]):
        v = np.sort(states[:, j])
        i = (
            np.clip(np.searchsorted(v, samples[:, j]), 1, len(v) - 1)
            if len(v) > 1
            else np.zeros(len(samples), dtype=np.int64)
        )
        near = np.minimum(np.abs(v[i] - samples[:, j]), np.abs(v[np.maximum(i - 1, 0)] - samples[:, j]))
        out[:, j] = near <= tol
    return out


# --------------------------------------------------------------------------------------------------
# the figures
# --------------------------------------------------------------------------------------------------


@dataclass
class MetricResult:
    """One metric: the covered fraction per contact and side, and the samples for the maps."""

    by_contact: dict[int, dict[str, float]] = field(default_factory=dict)
    maps: dict[int, tuple[FloatArray, dict[str, BoolArray]]] = field(default_factory=dict)  # 2-D points

    def coverage(self, side: str) -> float | None:
        v = [c[side] for c in self.by_contact.values() if side in c]
        return round(float(np.mean(v)), 4) if v else None


def drift_coverage(
    nominals: list[Any],
    datasets: dict[str, list[Any]],
    robot: Any,
    cfg: CoverageConfig | None = None,
    seed: int = 0,
    nominal_from_events: bool = True,
) -> dict[str, MetricResult]:
    """The four metrics (module docstring) of each dataset (label -> trajectories) against the nominal
    states of ``nominals`` (``nominal_from_events``: their recorded expansions removed). Every dataset is
    measured on the same samples."""
    cfg = cfg or CoverageConfig()
    rng = np.random.default_rng([seed, 0xC0E])
    nom = gather(nominals, robot, nominal=nominal_from_events)
    pairs = {label: gather_pairs(trajs, robot) for label, trajs in datasets.items()}
    # each dataset's states are the first of its pairs (one forward-kinematics pass, not two)
    data = {label: {k: [a for a, _ in v] for k, v in p.items()} for label, p in pairs.items()}
    arm_j = arm_indices(robot)
    sigma = arm_sigmas(robot, cfg.arm_drift)
    lower, upper = robot.lower_limits[arm_j], robot.upper_limits[arm_j]
    out = {m: MetricResult() for m in (*METRICS, *RELATIVE)}
    for k in sorted(nom):
        states = nom[k]

        def each(label: str, k: int = k) -> list[ContactStates]:
            return data[label].get(k, [])

        manip = np.asarray([s.manip for s in states if s.manip is not None])
        if len(manip):
            smp = manipulation_samples(manip, cfg, rng)
            cov = {
                lab: covered_boxes(
                    smp,
                    np.asarray([s.manip for s in each(lab) if s.manip is not None]).reshape(-1, 3),
                    cfg.manip_tol,
                )
                for lab in data
            }
            out["manipulation_start"].by_contact[k] = {lab: float(c.mean()) for lab, c in cov.items()}
            out["manipulation_start"].maps[k] = (smp[:, :2], cov)
            # relative: the drift itself, against each trajectory's offset from its own nominal
            eps = rng.normal(size=(cfg.n_samples, 3)) * np.asarray(cfg.manip_sigma)
            cov = {lab: covered_boxes(eps, _offsets(pairs[lab].get(k, [])), cfg.manip_tol) for lab in data}
            out["manipulation_start_relative"].by_contact[k] = {
                lab: float(c.mean()) for lab, c in cov.items()
            }
            out["manipulation_start_relative"].maps[k] = (eps[:, :2], cov)
        drives = [s for s in states if s.drive_end is not None and s.drive_dir is not None]
        if drives:
            smp, track = navigation_samples(
                np.asarray([s.drive_end for s in drives]), np.asarray([s.drive_dir for s in drives]), cfg, rng
            )
            if len(smp):
                cov = {
                    lab: covered_near(smp, _stack([s.nav_xy for s in each(lab)], 2), cfg.nav_tol_m)
                    for lab in data
                }
                out["navigation"].by_contact[k] = {lab: float(c.mean()) for lab, c in cov.items()}
                out["navigation"].maps[k] = (smp, cov)
                # relative: behind / beside each trajectory's own nominal drive
                cov = {
                    lab: covered_near(
                        track,
                        _stack(
                            [
                                drive_coordinates(a.nav_xy, n.drive_end - n.target_shift, n.drive_dir)
                                for a, n in pairs[lab].get(k, [])
                                if n.drive_end is not None and n.drive_dir is not None
                            ],
                            2,
                        ),
                        cfg.nav_tol_m,
                    )
                    for lab in data
                }
                out["navigation_relative"].by_contact[k] = {lab: float(c.mean()) for lab, c in cov.items()}
                out["navigation_relative"].maps[k] = (track, cov)
        carried = np.asarray([s.carried for s in states if s.carried is not None])
        if len(carried) and carried.shape[1]:
            smp = arm_samples(carried, sigma, lower, upper, cfg, rng)
            cov_j = {
                lab: covered_marginals(
                    smp, _stack([s.nav_joints for s in each(lab)], len(arm_j)), cfg.arm_tol_rad
                )
                for lab in data
            }
            out["arm_drift"].by_contact[k] = {lab: float(c.mean()) for lab, c in cov_j.items()}
            # map: joint index (jittered) against the offset from the sample's nearest nominal value
            jj = np.broadcast_to(np.arange(smp.shape[1]), smp.shape)
            off = smp - np.median(carried, axis=0)[None]
            jitter = rng.uniform(-0.3, 0.3, smp.shape)
            pts = np.stack([(jj + jitter).ravel() * 0.1, off.ravel()], axis=1)
            out["arm_drift"].maps[k] = (pts, {lab: c.ravel() for lab, c in cov_j.items()})
        arms = sorted({a for s in states for a in s.approach_ee})
        fracs: dict[str, list[float]] = {lab: [] for lab in data}
        for arm in arms:
            smp = approach_samples(tuple(robot.spec.arms[arm].approach_axis), cfg, rng)
            cov = {
                lab: covered_near(
                    smp,
                    _stack([s.approach_ee[arm] for s in each(lab) if arm in s.approach_ee], 3),
                    cfg.approach_tol_m,
                )
                for lab in data
            }
            for lab, c in cov.items():
                fracs[lab].append(float(c.mean()))
            if arm == arms[0]:
                axis = -np.asarray(robot.spec.arms[arm].approach_axis, dtype=np.float64)
                axis /= np.linalg.norm(axis)
                depth = smp @ axis
                lateral = smp - depth[:, None] * axis[None]
                e1 = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
                e1 /= np.linalg.norm(e1)
                out["approach"].maps[k] = (np.stack([depth, lateral @ e1], axis=1), cov)
        if arms:
            out["approach"].by_contact[k] = {lab: float(np.mean(v)) for lab, v in fracs.items()}
    return out


def _offsets(pairs: list[tuple[ContactStates, ContactStates]]) -> FloatArray:
    """(M, 3) each trajectory's manipulation start minus its own nominal's, yaw wrapped."""
    d = [a.manip - n.manip for a, n in pairs if a.manip is not None and n.manip is not None]
    if not d:
        return np.zeros((0, 3))
    out = np.asarray(d)
    out[:, 2] = (out[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def _stack(parts: list[FloatArray], dim: int) -> FloatArray:
    parts = [np.asarray(p).reshape(-1, dim) for p in parts if len(p)]
    return np.vstack(parts) if parts else np.zeros((0, dim))


MAP_AXES = {
    "manipulation_start": ("target in the base frame at approach start", ("x", "y")),
    "navigation": ("navigation positions around the target, world axes", ("x", "y")),
    "arm_drift": ("arm joints in navigation: joint index / 10 against offset from the nominal", ("j", "rad")),
    "approach": ("EE approach positions behind the pre-grasp pose", ("depth", "side")),
    "manipulation_start_relative": ("drift of the target in the base frame from its nominal", ("x", "y")),
    "navigation_relative": ("navigation positions in the nominal final drive's frame", ("behind", "left")),
}


def coverage_maps(groups: dict[str, dict[str, MetricResult]], out_dir: Path) -> dict[str, Path]:
    """One PNG per metric and contact, ``coverage_<metric>_c<k>.png``: a panel per group and dataset
    (``"<group> <dataset>"``, either part left out when empty; "off"/"on" read "CSE off"/"CSE on"),
    covered samples as dots and uncovered ones as crosses."""
    paths: dict[str, Path] = {}
    for metric, (title, axes) in MAP_AXES.items():
        contacts = sorted({k for res in groups.values() if metric in res for k in res[metric].maps})
        for k in contacts:
            panels: dict[str, dict[int, list[FloatArray]]] = {}
            for group, res in groups.items():
                if metric not in res or k not in res[metric].maps:
                    continue
                pts, cov = res[metric].maps[k]
                for lab, c in cov.items():
                    panels[" ".join(x for x in (group, lab) if x)] = {0: list(pts[c]), 1: list(pts[~c])}
            name = f"coverage_{metric}_c{k}.png"
            paths[name] = scatter_plot(
                panels, out_dir / name, f"{title}, contact {k}", axes, legend="o covered, x not covered"
            )
    return paths


def by_world_and_robot(
    trajectories: list[Any], cfg: CoverageConfig | None = None, seed: int = 0
) -> dict[str, dict[str, MetricResult]]:
    """A job's coverage: per ``"<world> <robot>"`` group, its trajectories against their own nominals
    (their recorded expansions removed), as one unnamed dataset."""
    from services.robots.model import load_robot

    groups: dict[tuple[str, str], list[Any]] = {}
    for t in trajectories:
        groups.setdefault((t.world, t.robot_id), []).append(t)
    return {
        f"{w} {r}": drift_coverage(ts, {"": ts}, load_robot(r), cfg, seed)
        for (w, r), ts in sorted(groups.items())
    }


def summary(results: dict[str, MetricResult]) -> dict[str, Any]:
    """``{metric: {"coverage": {label: value}, "by_contact": {k: {label: value}}}}`` for the JSON."""
    out: dict[str, Any] = {}
    for metric, res in results.items():
        labels = sorted({lab for c in res.by_contact.values() for lab in c})
        out[metric] = {
            "coverage": {lab: res.coverage(lab) for lab in labels},
            "by_contact": {
                str(k): {lab: round(v, 4) for lab, v in c.items()} for k, c in sorted(res.by_contact.items())
            },
        }
    return out
