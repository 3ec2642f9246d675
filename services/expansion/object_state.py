"""Object State Expansion inside the planner (paper appendix "Corrective State Expansion").

With the base parked at the navigation endpoint and frozen, the contact's target object (the group) is
perturbed rigidly about its centroid by ``Delta`` (eqs. perturb_sample, perturb_delta), the end-effector
targets follow through the fixed grasp (eq. perturb_ee), whole-body IK is re-solved over an enlarged
seed set, and a sample is kept only when every tracked arm is within ``eps_p`` / ``eps_R`` and the
configuration is collision-free (eq. perturb_feas), optionally re-checking evenly spaced replay frames
under the fixed base. Of the accepted samples the one with the smallest worst-arm position error wins.

Frames: world (z up, metres, radians); ``T_world_*`` 4x4 poses; robot configurations are pinocchio ``q``
(planar root). The scene and robot tests are the caller's (callables), so this module holds the
sampling and the acceptance logic only.

:class:`ObjectPoseCheck` is the object-side test of a moved object: the same scene tests as the
``configure`` stage's placements (no collision with the scene beside or above it, nothing of the scene
inside it, resting on an up-facing surface, not inside a solid).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import trimesh

from services.expansion.config import OBJECT_STATE, ObjectStateConfig
from services.expansion.geometry import (
    perturbation_transform,
    sample_object_perturbation,
    select_ose_candidate,
)
from services.geometry.transforms import invert, pose_error
from services.robots.ik import IKConfig, solve_ik, solve_ik_multiseed
from services.robots.kinematics import ee_pose
from services.robots.model import FloatArray, Robot
from services.scenes.mesh_collision import MeshBody
from services.scenes.placement import (
    PlacementConfig,
    SceneCheck,  # configure's own placement tests
)
from services.scenes.regions import ObjectFootprint, footprint_of


class ObjectPoseCheck:
    """Whether an object may rest at a pose in one world: configure's placement tests (module doc).

    ``scene_mesh`` in the world frame; ``object_meshes`` in each object's canonical frame (z up). A pose
    is judged by the support height it implies, ``z_obj + bottom_z_obj - lift_m``.
    """

    def __init__(
        self,
        scene_mesh: trimesh.Trimesh,
        object_meshes: dict[str, trimesh.Trimesh],
        cfg: PlacementConfig | None = None,
    ) -> None:
        self.cfg = cfg or PlacementConfig()
        self._scene = MeshBody.from_trimesh(scene_mesh)
        self._meshes = object_meshes
        self._checks: dict[str, tuple[SceneCheck, ObjectFootprint]] = {}

    def cause(self, name: str, T_world_obj: FloatArray) -> str | None:
        """None when ``name`` may rest at ``T_world_obj`` (yaw about z + translation), else why not."""
        if name not in self._checks:
            mesh = self._meshes[name]
            check = SceneCheck(self._scene, MeshBody.from_trimesh(mesh), self.cfg)
            self._checks[name] = (check, footprint_of(name, mesh, False))
        check, fp = self._checks[name]
        height = float(T_world_obj[2, 3]) + fp.bottom_z_obj - self.cfg.lift_m
        return None if check.accepts(fp, height, np.asarray(T_world_obj)) else "object_scene"


@dataclass
class ObjectStateSample:
    """The kept perturbation: ``Delta_world`` (world frame, about the pivot), the drawn offset ``dp`` (m, in
    the configured frame) and yaw ``dpsi`` (rad), the re-solved IK configuration ``q`` and its per-arm
    errors at the window's first targets."""

    Delta_world: FloatArray
    dp: FloatArray
    dpsi: float
    q: FloatArray
    pos_err_m: FloatArray
    rot_err_rad: FloatArray

    def event(
        self, contact: int, frame: str, T_world_base: FloatArray, T_world_obj: FloatArray
    ) -> dict[str, Any]:
        """The ``feasibility["cse"]`` event, with the object (``T_world_obj``, unperturbed, at rest) in the
        parked base frame ``T_world_base`` before and after."""
        T_base_world = invert(np.asarray(T_world_base, dtype=np.float64))
        return {
            "kind": OBJECT_STATE,
            "contact": contact,
            "frame": frame,
            "object_offset": np.round(self.dp, 5).tolist(),
            "object_yaw": round(self.dpsi, 5),
            "Delta": np.round(self.Delta_world, 6).tolist(),
            "p_base_obj_nominal": np.round((T_base_world @ T_world_obj)[:3, 3], 4).tolist(),
            "p_base_obj": np.round((T_base_world @ self.Delta_world @ T_world_obj)[:3, 3], 4).tolist(),
            "ik_pos_err_mm": np.round(1e3 * self.pos_err_m, 3).tolist(),
        }


def replay_check_indices(n_window: int, n_check: int) -> list[int]:
    """``n_check`` evenly spaced frames of a replay window of ``n_window`` frames after its first (which
    the start IK covers), the last one included; fewer when the window is short."""
    if n_check <= 0 or n_window <= 1:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n_window - 1, n_check + 1)[1:]})


def expand_object_state(
    robot: Robot,
    data: Any,
    cfg: ObjectStateConfig,
    rng: np.random.Generator,
    *,
    T_world_base: FloatArray,
    p_world_pivot: FloatArray,
    q_seed: FloatArray,
    T_world_ee_window: dict[str, FloatArray],
    ik: IKConfig,
    replay_ik: IKConfig,
    configuration_free: Callable[[FloatArray], bool],
    object_ok: Callable[[FloatArray], str | None],
) -> tuple[ObjectStateSample | None, Counter[str]]:
    """Draw ``cfg.candidates`` perturbations and keep the best accepted one (module docstring).

    ``T_world_base``: the parked base (4, 4), the frame of ``cfg.frame == "base"`` offsets;
    ``p_world_pivot`` (3,): the group centroid; ``q_seed``: the nominal IK solution at the parked base (the
    first IK seed; ``cfg.ik_seeds - 1`` random ones follow); ``T_world_ee_window``: arm -> (W, 4, 4) the
    unperturbed replay targets of the window (frame 0 is the IK target, later frames the replay check);
    ``ik`` / ``replay_ik``: the start and per-frame IK settings (base fixed in both);
    ``configuration_free(q)``: the robot test (scene, other objects, self); ``object_ok(Delta)``: None
    when the perturbed objects may rest where ``Delta`` puts them, else a cause.

    Returns the kept sample (None if none was accepted) and the rejected samples by cause
    (``object_scene``, ``ik``, ``collision``, ``replay``).
    """
    arms = list(T_world_ee_window)
    n_window = len(next(iter(T_world_ee_window.values())))
    checks = replay_check_indices(n_window, cfg.replay_check_frames)
    ik_enlarged = replace(ik, n_random_seeds=cfg.ik_seeds - 1)
    rejected: Counter[str] = Counter()
    samples: list[ObjectStateSample] = []
    e_p, e_R, free = [], [], []
    for _ in range(cfg.candidates):
        dp, dpsi = sample_object_perturbation(rng, cfg.translation_range_m, cfg.yaw_range_rad)
        Delta = perturbation_transform(dp, dpsi, p_world_pivot, cfg.frame, T_world_base)
        cause = object_ok(Delta)
        if cause is not None:
            rejected[cause] += 1
            continue
        targets = {a: Delta @ T_world_ee_window[a][0] for a in arms}
        res = solve_ik_multiseed(robot, data, targets, [q_seed], ik_enlarged, rng)
        errs = [pose_error(ee_pose(robot, data, res.q, a), targets[a]) for a in arms]
        p_err = np.array([float(p) for p, _ in errs])
        r_err = np.array([float(r) for _, r in errs])
        within = bool(np.all(p_err <= cfg.eps_p_m) and np.all(r_err <= cfg.eps_R_rad))
        ok = within and configuration_free(res.q)
        if not within:
            rejected["ik"] += 1
        elif not ok:
            rejected["collision"] += 1
        elif checks and not _replay_frames_ok(
            robot, data, res.q, Delta, T_world_ee_window, checks, replay_ik, cfg, configuration_free
        ):
            rejected["replay"] += 1
            ok = False
        samples.append(ObjectStateSample(Delta, np.asarray(dp), float(dpsi), res.q, p_err, r_err))
        e_p.append(p_err)
        e_R.append(r_err)
        free.append(ok)
    if not samples:
        return None, rejected
    best = select_ose_candidate(np.stack(e_p), np.stack(e_R), np.asarray(free), cfg.eps_p_m, cfg.eps_R_rad)
    return (None if best is None else samples[best]), rejected


def _replay_frames_ok(
    robot: Robot,
    data: Any,
    q_start: FloatArray,
    Delta: FloatArray,
    T_world_ee_window: dict[str, FloatArray],
    frames: list[int],
    replay_ik: IKConfig,
    cfg: ObjectStateConfig,
    configuration_free: Callable[[FloatArray], bool],
) -> bool:
    """The paper's optional re-check: IK (seeded along the way, base fixed) meets ``eps_p`` / ``eps_R`` at
    the perturbed targets of a few replay frames, collision-free."""
    q = q_start
    for i in frames:
        targets = {a: Delta @ T[i] for a, T in T_world_ee_window.items()}
        res = solve_ik(robot, data, targets, q, replay_ik)
        for a, T in targets.items():
            dp, dr = pose_error(ee_pose(robot, data, res.q, a), T)
            if float(dp) > cfg.eps_p_m or float(dr) > cfg.eps_R_rad:
                return False
        if not configuration_free(res.q):
            return False
        q = res.q
    return True
