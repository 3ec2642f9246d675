"""The whole product through the service: a recorded demo submitted with ``wanda submit`` to a live API
(``wanda serve`` over PostgreSQL, Redis and SeaweedFS), run by a real Celery worker through every stage
(ingest -> reconstruct -> configure -> plan with CSE -> render -> package -> report), watched with
``wanda watch``/``wanda status`` and fetched with ``wanda download``; the downloaded LeRobot dataset and
report are checked against each other. Kept small: the source world only, one trajectory, 2 fps renders
of two cameras."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from services.demo.lerobot_dataset import open_episode
from services.demo.media import probe_video
from services.spec import PlanningSpec, ReconstructionSpec, RenderSpec, ScenesSpec, TaskSpec
from tests.distributed import Cluster
from tests.live import ROOT, Server

pytestmark = pytest.mark.timeout(1500)

SPEC = TaskSpec(
    robots=["tiago_dual"],
    scenes=ScenesSpec(source=True, sim_layouts=[], placements_per_scene=6),
    trajectories_per_scene=1,
    plan_shard_size=1,
    planning=PlanningSpec(attempts_per_trajectory=6),
    reconstruction=ReconstructionSpec(frame_stride=6, held_out_views=3, splat_spacing_m=0.015),
    render=RenderSpec(fps=2, cameras=["head", "right_wrist"], depth=False),
)


def _wanda(env: dict[str, str], *argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "wanda", *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_service_end_to_end_with_the_cli(
    distributed_env: dict[str, str], recorded_demo: tuple[Path, Path], tmp_path: Path
) -> None:
    bundle, _ = recorded_demo
    cluster = Cluster(distributed_env, tmp_path)
    cluster.start_worker(concurrency=1, queues="cpu,gpu")
    server = Server(distributed_env, tmp_path / "serve.log")
    try:
        cluster.wait_ready()
        env = {**os.environ, "WANDA_API_URL": server.url, "WANDA_API_KEY": server.create_key("lab")}
        spec_file = tmp_path / "spec.json"
        spec_file.write_text(SPEC.model_dump_json())

        sub = _wanda(env, "submit", "--demo", str(bundle), "--spec", str(spec_file))
        assert sub.returncode == 0, sub.stderr
        job_id = sub.stdout.strip()
        watch = _wanda(env, "watch", job_id, "--interval", "2", timeout=1400)
        logs = cluster.workers[0].log_tail()
        assert watch.returncode == 0, f"{watch.stdout}\n{watch.stderr}\n{logs}"

        status = _wanda(env, "status", job_id, "--json")
        assert status.returncode == 0, status.stderr
        job = json.loads(status.stdout)
        assert job["status"] == "succeeded"
        assert [s["name"] for s in job["stages"]] == [
            "ingest",
            "reconstruct",
            "configure",
            "plan",
            "render",
            "package",
            "report",
        ]
        assert all(s["shards_failed"] == 0 for s in job["stages"])

        out = tmp_path / "download"
        down = _wanda(env, "download", job_id, "--out", str(out), timeout=300)
        assert down.returncode == 0, down.stderr
    finally:
        server.stop()
        cluster.stop()

    # the dataset LeRobot reads, as downloaded
    root = out / "package" / "00000" / "tiago_dual" / "lerobot_v3"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2
    assert info["total_episodes"] >= 1
    frames = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0))
    assert frames.num_rows == info["total_frames"]
    ep = open_episode(root, 0)
    assert ep.length > 0 and ep.tasks and ep.tasks[0]
    assert set(ep.videos) == {"observation.images.head", "observation.images.right_wrist"}
    for video in ep.videos.values():
        assert probe_video(video.path).n_frames >= ep.length  # a v3 file may hold several episodes
    assert (out / "package" / "00000" / "tiago_dual" / "lerobot_v2.1" / "meta" / "info.json").exists()

    # the report, measured by the Celery worker's shard rows, agrees with the dataset and the job
    report = json.loads((out / "report" / "00000" / "report.json").read_text())
    cost = report["cost"]
    assert cost["data_s"] == pytest.approx(info["total_frames"] / info["fps"], abs=0.01)
    assert set(cost["by_stage"]) == {"ingest", "reconstruct", "configure", "plan", "render", "package"}
    for name, row in cost["by_stage"].items():
        assert row["core_h"] * 3600 == pytest.approx(job["cost"]["by_stage"][name]["cpu_s"], abs=0.05)
    assert cost["render_h"] > 0 and cost["h_per_data_h"] > 0
    assert job["cost"]["data_s"] == pytest.approx(cost["data_s"], abs=0.01)  # the API's live roll-up
    episodes = report["yield"]["package"]["episodes"]
    assert report["yield"]["plan"]["accepted"] == episodes == info["total_episodes"]
    assert (out / "report" / "00000" / "report.html").read_text().startswith("<!doctype html>")
