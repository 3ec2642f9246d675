"""Proof by policy: a state-based policy trained on 1 demo, on WANDA without CSE and on WANDA with CSE, run
closed loop in the simulated house.

Usage: ``python bench/policy.py --demo DIR [--configs 50] [--trajectories 50] [--steps 6000]
[--out DIR/policy] [--layouts 0 1] [--drift both|none|drift]`` with ``DIR/bundle`` a recorded drop_trash
demo and ``DIR/bundle.groundtruth`` its sidecar (its reconstruction is made into ``DIR/recon`` when missing,
as in ``bench/plan.py``).

1. **Data.** WANDA's trajectories with CSE off and on, in the source world and in exported layout 1: read from
   ``DIR/cse_l<layout>/`` (``bench/cse.py --out``), planned there by ``bench/cse.py``'s own code when missing
   (``--trajectories`` checker-verified trajectories per side and world). The one-demo set is the demo's own
   states (the sidecar's true base and joints, the bundle's grippers, the objects' true poses mapped to their
   canonical frames: :func:`services.demo.sim.fidelity.demo_path_trajectory`).
2. **Datasets.** Each set is written as a LeRobot v3.0 dataset without videos at ``--fps``
   (:func:`services.packaging.dataset.write_state_dataset`) and read back through our own LeRobot reader
   (:func:`services.policy.data.load_episodes`).
3. **Training.** The same :class:`~services.policy.chunking.PolicyConfig` (model, steps, seed) for each set.
4. **Evaluation.** ``--configs`` seeded test configurations per layout (``configure`` on the exported layout,
   seeds distinct from the training data's), every policy on each, with and without injected drift
   (:data:`services.evaluation.env.DRIFT`); up to 2 failure videos per run under ``OUT/videos``.

Last line: one JSON object: ``results[<set>][layout_<L>][none|drift]`` = ``{success_rate, mean_progress,
stages, failures}``, ``replay[<set>][layout_<L>]`` (the set's own trajectories executed open loop in the
house: ``{trajectories, success_rate, failures}``), ``data`` (episodes, frames and data-generation CPU seconds
per set), ``training`` (CPU seconds and first / last loss per set), ``eval_cpu_s``. ``OUT/summary.json``
holds the per-episode records too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SETS = ("demo", "wanda_cse_off", "wanda_cse_on")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def planned(demo: Path, layout: int, args: argparse.Namespace) -> dict[str, Any]:
    """``bench/cse.py``'s planning of ``layout`` (0 = the source world): read, or planned when missing."""
    from bench.cse import plan_sides

    out = demo / f"cse_l{layout}"
    if not (out / "planning.json").exists():
        world = "the source world" if layout == 0 else f"layout {layout}"
        log(f"planning {args.trajectories} trajectories per side in {world}")
        ns = argparse.Namespace(
            demo=demo,
            trajectories=args.trajectories,
            max_attempts=None,
            robot="tiago_dual",
            seed=0,
            layout=layout,
            policy=None,
            cse="{}",
            sides=["off", "on"],
        )
        (out / "trajectories").mkdir(parents=True, exist_ok=True)
        doc = plan_sides(ns, out / "trajectories")
        (out / "planning.json").write_text(json.dumps(doc))
    doc = json.loads((out / "planning.json").read_text())
    doc["dir"] = str(out / "trajectories")
    return doc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demo", type=Path, required=True)
    ap.add_argument("--configs", type=int, default=50, help="test configurations per layout")
    ap.add_argument("--trajectories", type=int, default=50, help="WANDA trajectories per side and world")
    ap.add_argument("--steps", type=int, default=6000, help="training steps (every set the same)")
    ap.add_argument("--fps", type=float, default=10.0, help="dataset and control rate")
    ap.add_argument("--layouts", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--drift", choices=("both", "none", "drift"), default="both")
    ap.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--reuse-policies", action="store_true", help="load the policies OUT/policies/<set> of an earlier run"
    )
    ap.add_argument(
        "--replays", type=int, default=20, help="WANDA trajectories per set and world replayed open loop"
    )
    ap.add_argument(
        "--base-pose",
        action="store_true",
        help="the policy observes the base pose too, in each world's map frame (the source world's is the "
        "demo's odometry frame: layout 0 is evaluated in it)",
    )
    args = ap.parse_args()

    from bench.plan import _reconstruct
    from services.demo.reader import open_bundle
    from services.demo.sim.fidelity import canonical_to_sim, demo_path_trajectory
    from services.demo.sim.layout import house_layout
    from services.demo.sim.record import load_ground_truth
    from services.evaluation.env import DRIFT, ClosedLoopEnv, DropGoal, EnvConfig
    from services.evaluation.harness import eval_configurations, evaluate, replay_trajectory, write_summary
    from services.packaging.dataset import write_state_dataset
    from services.planning.source_task import SourceTask
    from services.planning.trajectory import Trajectory, TrajectorySegment
    from services.policy.chunking import ChunkingPolicy, PolicyConfig, TrainedPolicy, train_policy
    from services.policy.data import load_episodes
    from services.robots.model import load_robot

    demo: Path = args.demo
    out: Path = args.out or demo / "policy"
    out.mkdir(parents=True, exist_ok=True)
    if not (demo / "recon" / "source_task" / "source_task.json").exists():
        _reconstruct(demo)
    source = SourceTask.load(demo / "recon" / "source_task")
    robot = load_robot(source.robot_id)
    gt_dir = demo / "bundle.groundtruth"
    _, arrays = load_ground_truth(gt_dir)

    # 1-2: the three datasets
    data_doc: dict[str, Any] = {}
    trajs: dict[str, list[Trajectory]] = {s: [] for s in SETS}
    cpu: dict[str, float] = dict.fromkeys(SETS, 0.0)
    with open_bundle(demo / "bundle") as b:
        grippers = {a: np.asarray(g, dtype=np.float64) for a, g in b.states.grippers.items()}
        n_demo = b.n_frames
    demo_traj = demo_path_trajectory(robot, source, gt_dir, grippers, list(range(n_demo)))
    demo_traj.segments = [  # the demo's own segments (they cover every frame, as a trajectory's must)
        TrajectorySegment(s.kind, s.start, s.end, s.label, list(s.arms), s.object)  # type: ignore[arg-type]
        for s in source.segments
    ]
    trajs["demo"] = [demo_traj]
    for layout in (0, 1):
        doc = planned(demo, layout, args)
        for side, name in (("off", "wanda_cse_off"), ("on", "wanda_cse_on")):
            s = doc["sides"][side]
            trajs[name] += [Trajectory.load(Path(doc["dir"]) / f) for f in s["accepted"]]
            cpu[name] += float(sum(s["cpu_s"]))
    datasets = {}
    for name in args.sets:
        root = out / "datasets" / name
        if root.exists():
            import shutil

            shutil.rmtree(root)
        write_state_dataset(root, trajs[name], args.fps, source.instruction, robot.id)
        datasets[name] = load_episodes(root)
        data_doc[name] = {
            "episodes": len(datasets[name].episodes),
            "frames": datasets[name].frames,
            "data_s": round(datasets[name].frames / args.fps, 1),
            "generation_cpu_s": round(cpu[name], 1),
        }
        log(f"dataset {name}: {data_doc[name]}")

    # 3: training, one config for every set
    # a rotationally symmetric object's yaw is arbitrary (the planner and the harness may turn it differently)
    sym_yaw = tuple(
        f"{n}_{f}" for n, o in source.objects.items() if o.symmetric for f in ("cos_yaw", "sin_yaw")
    )
    pcfg = PolicyConfig(steps=args.steps, seed=args.seed, use_base_pose=args.base_pose, ignore=sym_yaw)
    policies = {}
    train_doc = {}
    for name, data in datasets.items():

        def progress(msg: str, set_name: str = name) -> None:
            if "000/" in msg:  # every 1000 steps
                log(f"train {set_name}: {msg}")

        saved = out / "policies" / name
        if args.reuse_policies and (saved / "policy.json").exists():
            trained = TrainedPolicy.load(saved)
            log(f"train {name}: reusing {saved}")
        else:
            trained = train_policy(data, pcfg, log=progress)
            trained.save(saved)
        policies[name] = ChunkingPolicy(trained)
        train_doc[name] = {
            "cpu_s": round(trained.train_cpu_s, 1),
            "loss_first": round(trained.losses[0], 4),
            "loss_last": round(trained.losses[-1], 4),
        }

    # 4: closed-loop evaluation
    T_canon_sim = canonical_to_sim(source, arrays)
    goal = DropGoal.of(source)
    # the generated trajectories themselves, executed open loop in the true house (the source world's are
    # mapped from the demo's odometry frame into layout 0): what a policy could at best imitate
    replay_doc: dict[str, Any] = {}
    for layout, world in ((0, "source"), (1, "sim_layout/1")):
        T_world_frame = arrays["T_world_odom"] if layout == 0 else np.eye(4)
        with ClosedLoopEnv(robot, house_layout(layout, 0), T_canon_sim, goal, EnvConfig(fps=args.fps)) as env:
            for name in ("wanda_cse_off", "wanda_cse_on"):
                runs = [t for t in trajs[name] if t.world == world][: args.replays]
                sts = [replay_trajectory(env, t, source, T_world_frame) for t in runs]
                replay_doc.setdefault(name, {})[f"layout_{layout}"] = {
                    "trajectories": len(sts),
                    "success_rate": round(sum(s.success for s in sts) / max(1, len(sts)), 4),
                    "failures": dict(Counter(s.failure for s in sts if s.failure)),
                }
                log(f"replay {name} layout {layout}: {replay_doc[name][f'layout_{layout}']}")
    drifts = {"none": None, "drift": DRIFT}
    if args.drift != "both":
        drifts = {args.drift: drifts[args.drift]}
    results: dict[str, Any] = {name: {} for name in policies}
    per_episode: dict[str, Any] = {}
    t0 = time.process_time()
    for layout in args.layouts if args.configs > 0 else []:  # --configs 0: replays only
        confs = eval_configurations(source, robot, layout, args.configs, args.seed + 1000)
        log(f"layout {layout}: {len(confs)} test configurations")
        # the source world (planned in the demo's odometry frame) stands for layout 0
        T_map_world = np.linalg.inv(arrays["T_world_odom"]) if layout == 0 else np.eye(4)
        env = ClosedLoopEnv(
            robot,
            house_layout(layout, 0),
            T_canon_sim,
            goal,
            EnvConfig(fps=args.fps),
            T_map_world=T_map_world,
        )
        with env:
            for name, policy in policies.items():
                policy.check_names(env.state_names, env.action_names, env.environment_names)
                for dname, drift in drifts.items():
                    summary = evaluate(
                        env, policy, confs, drift, out / "videos" / f"{name}_l{layout}_{dname}", max_videos=2
                    )
                    key = f"layout_{layout}"
                    results[name].setdefault(key, {})[dname] = {
                        k: summary[k] for k in ("success_rate", "mean_progress", "stages", "failures")
                    }
                    per_episode[f"{name}/{key}/{dname}"] = summary["per_episode"]
                    log(
                        f"{name} {key} {dname}: success {summary['success_rate']}, "
                        f"progress {summary['mean_progress']}, failures {summary['failures']}"
                    )
    doc_out = {
        "configs_per_layout": args.configs,
        "fps": args.fps,
        "policy": {
            k: getattr(pcfg, k)
            for k in ("steps", "history", "chunk", "hidden", "layers", "use_base_pose", "relative_joints")
        },
        "results": results,
        "replay": replay_doc,
        "data": data_doc,
        "training": train_doc,
        "eval_cpu_s": round(time.process_time() - t0, 1),
    }
    write_summary(out / "summary.json", {**doc_out, "per_episode": per_episode})
    print(json.dumps(doc_out))


if __name__ == "__main__":
    main()
