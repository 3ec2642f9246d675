"""The job report: the cost table's arithmetic on known shard rows, and the report stage of the shared
embedded job (its figures agree with the job's own shard rows, plan reports and datasets)."""

from __future__ import annotations

import json
import re
from html import escape
from pathlib import Path

import pytest

from services.expansion.drift_coverage import METRICS, RELATIVE
from services.report.cost import PAPER, ShardCost, cost_table, render_split
from services.report.html import Media, render_html
from workers.stages.base import artifact_key
from workers.stages.report import novel_view_sheets


def _render(steps: int, bg: float, fg: float, other: float, setup_s: float = 0.0) -> dict:
    return {"steps": [0, steps], "ms_per_step": {"bg": bg, "fg": fg, "composite": other}, "setup_s": setup_s}


def test_render_split_weights_parts_by_steps_and_counts_setup() -> None:
    # 100 steps x (300 bg + 100 fg + 100 other) ms = 30 + 10 + 10 s, plus 50 s of setup as "other"
    split = render_split([_render(100, 300, 100, 100, setup_s=50.0)])
    assert split == pytest.approx({"bg": 0.3, "fg": 0.1, "other": 0.6})
    # a shard of 300 steps at fg-only weighs three times one of 100 steps at bg-only
    split = render_split([_render(100, 10, 0, 0), _render(300, 0, 10, 0)])
    assert split["fg"] == pytest.approx(0.75) and split["bg"] == pytest.approx(0.25)
    assert render_split([]) == {"bg": 0.0, "fg": 0.0, "other": 1.0}


def test_cost_table_on_cpu_charges_core_hours() -> None:
    shards = [
        ShardCost("reconstruct", wall_s=400, cpu_s=720),
        ShardCost("configure", wall_s=10, cpu_s=36),
        ShardCost("plan", wall_s=100, cpu_s=360),
        ShardCost("plan", wall_s=100, cpu_s=324),
        ShardCost("render", wall_s=1000, cpu_s=3600),
        ShardCost("render", wall_s=1000, cpu_s=3600),
    ]
    t = cost_table(shards, data_s=1800.0, renders=[_render(10, 75, 25, 0)])
    assert t["data_h"] == pytest.approx(0.5)
    assert t["plan_h"] == pytest.approx((36 + 360 + 324) / 3600)
    assert t["render_h"] == pytest.approx(2.0) and t["render_unit"] == "core-h"
    assert t["bg_h"] == pytest.approx(1.5) and t["fg_h"] == pytest.approx(0.5)
    assert t["total_h"] == pytest.approx((720 + 36 + 684 + 7200) / 3600)
    assert t["h_per_data_h"] == pytest.approx(t["total_h"] / 0.5, abs=1e-3)
    assert t["render_h_per_data_h"] == pytest.approx(4.0)
    assert t["by_stage"]["plan"]["shards"] == 2 and t["gpu_h"] == 0
    assert t["paper"] is PAPER and PAPER["render_h_per_data_h"] == 3.04


def test_cost_table_charges_cuda_shards_their_wall_time_in_gpu_hours() -> None:
    shards = [ShardCost("plan", 60, 3600), ShardCost("render", 1800, 900, device="cuda:0")]
    t = cost_table(shards, data_s=3600.0, renders=[_render(10, 50, 50, 0)])
    assert t["render_unit"] == "GPU-h" and t["render_devices"] == ["cuda:0"]
    assert t["gpu_h"] == pytest.approx(0.5) and t["core_h"] == pytest.approx(1.0)
    assert t["render_h_per_data_h"] == pytest.approx(0.5)
    assert cost_table([], data_s=0.0, renders=[])["h_per_data_h"] is None  # no data: no ratio, no crash


def test_html_escapes_report_strings_and_inlines_media() -> None:
    shards = [ShardCost("plan", 1, 1)]
    report = {
        "job_id": "j1",
        "task": "<script>alert(1)</script>",
        "robots": ["tiago"],
        "cost": cost_table(shards, 10.0, []),
        "yield": {
            "configure": {"configurations": 3},
            "plan": {"requested": 2, "accepted": 1, "yield": 0.5, "failed_attempts_by_cause": {"ik": 4}},
            "render": {"trajectories": 1},
            "package": {"episodes": 1},
        },
        "stages": {"plan": {"shards": 1, "retried": 1, "errors": [{"shard": 0, "error": "<b>boom</b>"}]}},
        "cse": {"enabled": True, "expansion_types": {"none": 1}, "applied": {}, "coverage": {}},
        "datasets": [],
        "figures": {},
    }
    page = render_html(report, [Media("sheet", b"\x89PNG...", "image/png"), Media("v", b"mp4", "video/mp4")])
    assert "<script>alert" not in page and "&lt;script&gt;" in page
    assert "<b>boom</b>" not in page and "&lt;b&gt;boom" in page
    assert page.count('src="data:image/png;base64,') == 1 and 'src="data:video/mp4;base64,' in page
    assert "World completeness" not in page  # nothing rendered: no hole table
    report["render"] = {"hole_fraction": {"source": {"head": 0.00234, "wrist_left": 0.0}}}
    page = render_html(report, [])
    table = page.split("World completeness", 1)[1]
    assert "<td>source</td><td>0.0023</td><td>0.0000</td>" in table


def _artifact(job: dict, stage: str, name: str) -> Path:
    [a] = [a for a in job["view"]["artifacts"] if a["stage"] == stage and a["name"] == name]
    return Path(job["out"]) / a["path"]


def test_report_stage_agrees_with_the_job(planned_job: dict) -> None:
    view = planned_job["view"]
    assert view["status"] == "succeeded", view.get("failures")
    report = json.loads(_artifact(planned_job, "report", "report.json").read_text())
    cost = report["cost"]
    # the cost table is the job's own shard rows (every stage before report)
    measured = {k: v for k, v in view["cost"]["by_stage"].items() if k != "report"}
    assert set(cost["by_stage"]) == set(measured)
    for stage, row in measured.items():
        assert cost["by_stage"][stage]["shards"] == row["shards"]
        assert cost["by_stage"][stage]["core_h"] * 3600 == pytest.approx(row["cpu_s"], abs=0.05)
    assert cost["core_h"] * 3600 == pytest.approx(sum(r["cpu_s"] for r in measured.values()), abs=0.2)
    assert cost["render_unit"] == "core-h" and cost["render_devices"] == ["cpu"]
    assert cost["fg_h"] > 0 and cost["bg_h"] > 0
    assert cost["fg_h"] + cost["bg_h"] + cost["other_render_h"] == pytest.approx(cost["render_h"], rel=1e-3)
    # the data hours are the packaged episodes' duration
    datasets = report["datasets"]
    assert {d["robot"] for d in datasets} == {"tiago_dual", "tiago", "pr2"}
    # per robot: its yield over every world, its episodes and data-seconds, its planning and render time
    by_robot = report["by_robot"]
    assert set(by_robot) == {d["robot"] for d in datasets}
    for d in datasets:
        r = by_robot[d["robot"]]
        assert r["episodes"] == d["episodes"] and r["data_s"] == pytest.approx(d["data_s"], abs=0.01)
        assert r["accepted"] == sum(
            g["accepted"]
            for k, g in report["yield"]["plan"]["by_world_robot"].items()
            if k.endswith(" " + d["robot"])
        )
        assert r["plan_cpu_s"] > 0 and r["render_s"] > 0 and r["render_steps"] > 0
    assert sum(r["accepted"] for r in by_robot.values()) == report["yield"]["plan"]["accepted"]
    assert cost["data_s"] == pytest.approx(sum(d["data_s"] for d in datasets), abs=0.01)
    assert view["cost"]["data_s"] == pytest.approx(cost["data_s"], abs=0.01)  # the API's live roll-up
    assert cost["h_per_data_h"] == pytest.approx(cost["total_h"] / cost["data_h"], rel=1e-2)
    # yield from the plan reports; every accepted trajectory rendered and packaged
    plan = report["yield"]["plan"]
    accepted = sum(r["summary"]["accepted"] for r in _plan_reports(planned_job))
    assert plan["accepted"] == accepted == report["yield"]["render"]["trajectories"]
    assert report["yield"]["package"]["episodes"] == accepted
    assert sum(report["cse"]["expansion_types"].values()) == accepted
    assert report["cse"]["coverage_trajectories"] == accepted
    assert report["stages"]["plan"]["shards"] == measured["plan"]["shards"]
    # CSE plots and the page
    maps = {f for f in report["figures"] if f.startswith("coverage_")}
    assert set(report["figures"]) - maps == {"cse_objects_base.png", "cse_starts.png"}
    # drift coverage per world and robot of the accepted trajectories, four metrics, a map per metric/contact
    groups = {f"{t['world']} {t['robot']}" for t in _accepted(planned_job)}
    drift = report["cse"]["drift_coverage"]
    assert set(drift) == groups
    for g, v in drift.items():
        assert set(v) == set(METRICS) | set(RELATIVE), g
        assert all(x is None or 0.0 <= x <= 1.0 for x in v.values()), (g, v)
        assert v["manipulation_start"] is not None and v["manipulation_start"] > 0.0  # its own states count
    assert {m.rsplit("_c", 1)[0] for m in maps} == {f"coverage_{m}" for m in (*METRICS, *RELATIVE)}
    assert _artifact(planned_job, "report", "cse_objects_base.png").read_bytes()[:4] == b"\x89PNG"
    page = _artifact(planned_job, "report", "report.html").read_text()
    assert page.startswith("<!doctype html>")
    n_images = len(re.findall(r'src="data:image/png;base64,', page))
    # 2 CSE plots + 2 placement plots + 4 base-path plots + contact sheets
    assert n_images >= 2 + 2 + 4 + 1
    assert 'src="data:video/mp4;base64,' in page
    # world completeness: a hole table and one novel-view sheet per world and robot, with its holes
    renders = [
        json.loads((Path(planned_job["out"]) / a["path"]).read_text())
        for a in planned_job["view"]["artifacts"]
        if a["stage"] == "render" and a["name"].endswith("_render.json")
    ]
    groups = {(r["world"], r["robot"]) for r in renders}
    assert len(report["novel_views"]) == len(groups) >= 2
    for label, v in report["novel_views"].items():
        assert f"novel views, {escape(label)} (hole fraction: " in page
        assert set(v["hole_fraction"]) == set(report["render"]["hole_fraction"][label.split()[0]])
    assert "World completeness" in page
    assert (Path(planned_job["out"]) / "report.html").read_text() == page  # wanda run copies it to out/


def _accepted(job: dict) -> list[dict]:
    """The accepted trajectories' world and robot, from their files."""
    from services.planning.trajectory import Trajectory

    trajs = [
        Trajectory.load(Path(job["out"]) / a["path"])
        for a in job["view"]["artifacts"]
        if a["stage"] == "plan" and a["name"].startswith("trajectory_") and a["name"].endswith(".npz")
    ]
    assert trajs
    return [{"world": t.world, "robot": t.robot_id} for t in trajs]


def _plan_reports(job: dict) -> list[dict]:
    return [
        json.loads((Path(job["out"]) / a["path"]).read_text())
        for a in job["view"]["artifacts"]
        if a["stage"] == "plan" and a["name"] == "plan_report.json"
    ]


def test_novel_view_sheets_one_per_world_and_robot_with_the_trajectorys_holes() -> None:
    def shard(world: str, robot: str, trajectory: str, steps: list[int], head: float) -> dict:
        return {
            "world": world,
            "robot": robot,
            "trajectory": trajectory,
            "steps": steps,
            "hole_fraction": {"head": head},
        }

    renders = [
        shard("sim_layout_1", "tiago", "trajectory_00003.npz", [100, 200], 0.9),  # not a sheet's shard
        shard("sim_layout_1", "tiago", "trajectory_00003.npz", [0, 100], 0.1),
        shard("source", "tiago", "trajectory_00000.npz", [0, 50], 0.02),
        shard("sim_layout_1", "tiago", "trajectory_00004.npz", [0, 300], 0.0),  # same group: left out
        shard("source", "tiago_dual", "trajectory_00001.npz", [0, 10], 0.0),
    ]
    sheets = novel_view_sheets(renders, "job1")
    assert list(sheets) == [
        "sim_layout_1 tiago: trajectory_00003",
        "source tiago: trajectory_00000",
        "source tiago_dual: trajectory_00001",
    ]
    key, holes = sheets["sim_layout_1 tiago: trajectory_00003"]
    assert key == artifact_key("job1", "render", 1, "trajectory_00003_sheet.png")  # the shard that drew it
    assert holes["head"] == pytest.approx((0.9 * 100 + 0.1 * 100) / 200)  # the whole trajectory's
    # a group whose trajectories were all rendered from a later step on draws no sheet
    assert novel_view_sheets([shard("source", "tiago", "t.npz", [5, 9], 0.0)], "job1") == {}
