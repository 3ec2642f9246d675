"""The package stage in the shared embedded job: per robot a LeRobot v3.0 and a v2.1 dataset whose
episodes are the rendered trajectories -- state and action equal to the planned trajectory at the render
rate, videos with one frame per step, the task instruction, and per-episode metadata to filter on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from services.demo.lerobot_dataset import open_episode
from services.demo.media import probe_video
from services.packaging.episodes import environment_state
from services.planning.trajectory import Trajectory, resample
from services.robots.model import load_robot
from services.spec import TaskSpec


def _datasets(job: dict) -> dict[tuple[str, str], Path]:
    out: dict[tuple[str, str], Path] = {}
    for a in job["view"]["artifacts"]:
        if a["stage"] == "package" and a["name"].endswith("meta/info.json"):
            robot, fmt = a["name"].split("/")[:2]
            out[(robot, fmt)] = (Path(job["out"]) / a["path"]).parents[1]
    return out


def test_each_robot_gets_a_v3_and_a_v21_dataset_of_its_trajectories(planned_job: dict) -> None:
    view = planned_job["view"]
    assert view["status"] == "succeeded", view.get("failures")
    spec = TaskSpec.model_validate(view["spec"])
    rendered: dict[str, set[tuple[str, str]]] = {}
    for a in view["artifacts"]:
        if a["stage"] == "render" and a["name"].endswith("_render.json"):
            r = json.loads((Path(planned_job["out"]) / a["path"]).read_text())
            rendered.setdefault(r["robot"], set()).add((r["world"], r["trajectory"]))
    datasets = _datasets(planned_job)
    assert set(datasets) == {(robot, fmt) for robot in rendered for fmt in ("lerobot_v3", "lerobot_v2.1")}
    plans = {
        (json.loads(p.read_text())["world"], json.loads(p.read_text())["robot"]): p.parent
        for p in Path(planned_job["out"]).glob("artifacts/plan/*/plan_report.json")
    }
    for (robot, fmt), root in datasets.items():
        info = json.loads((root / "meta/info.json").read_text())
        assert info["codebase_version"] == ("v3.0" if fmt == "lerobot_v3" else "v2.1")
        assert info["robot_type"] == robot and info["fps"] == spec.render.fps
        assert info["total_episodes"] == len(rendered[robot])
        assert {
            "observation.images.head",
            "observation.images.right_wrist",
            "observation.state",
            "action",
            "observation.environment_state",
        } <= set(info["features"])
        table = pq.read_table(root / "meta/wanda_episodes.parquet").to_pylist()
        assert sorted((m["world"], m["trajectory"]) for m in table) == sorted(rendered[robot])
        assert all(m["expansion_type"] for m in table)
        stats = json.loads((root / "meta/stats.json").read_text())
        assert {"q01", "q99", "mean", "std"} <= set(stats["observation.state"])
        for k, m in enumerate(table):
            ep = open_episode(root, k)
            traj = resample(Trajectory.load(plans[(m["world"], robot)] / m["trajectory"]), spec.render.fps)
            state = np.asarray(ep.data.column("observation.state").to_pylist(), dtype=np.float64)
            assert state.shape[0] == traj.n_frames
            np.testing.assert_allclose(state[:, : len(traj.joint_names)], traj.joints, atol=1e-5)
            rolls = load_robot(robot).continuous_joints  # PR2's forearm and wrist rolls
            if rolls:
                idx = [traj.joint_names.index(j) for j in rolls]
                full = Trajectory.load(plans[(m["world"], robot)] / m["trajectory"])
                # unwrapped: a roll turns at most its speed limit per planned frame, never 2 pi at once
                v = np.abs(np.diff(full.joints[:, idx], axis=0)).max() * full.fps
                assert v <= load_robot(robot).velocity_limits[idx].max() * 1.05, (m["trajectory"], v)
                assert np.abs(np.diff(state[:, idx], axis=0)).max() < np.pi, m["trajectory"]
            np.testing.assert_allclose(
                state[:, len(traj.joint_names) : len(traj.joint_names) + 2], traj.base[:, :2], atol=1e-5
            )
            # the task objects in the base frame, as the closed-loop evaluation observes them
            np.testing.assert_allclose(
                ep.feature_values("observation.environment_state"),
                environment_state(traj.base, traj.objects),
                atol=1e-5,
            )
            assert ep.tasks and ep.tasks[0]
            for key, video in ep.videos.items():
                if key.startswith("observation.images."):
                    probe = probe_video(video.path)
                    assert (probe.width, probe.height) == (224, 224)
