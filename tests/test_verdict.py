"""An empty job is not a success: a job whose planning accepts fewer trajectories than ``min_accepted``
ends ``failed`` after every stage ran (the report still renders), with the causes in its error; it is not
retryable (the same spec and seeds would generate the same nothing)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.spec import TaskSpec
from shared.context import AppContext
from shared.jobs import JobConflict, create_job, get_job, job_status, retry_job
from tests import test_jobs
from tests.test_jobs import _run
from workers.embedded import InProcessExecutor
from workers.stages.plan import plan_verdict

ROOT = Path(__file__).resolve().parents[1]
env = test_jobs.env  # the fixture: an embedded context, its executor and a tenant


def test_plan_verdict_names_counts_causes_and_worlds() -> None:
    results = [
        {"world": "source", "robot": "tiago_dual", "accepted": 0, "requested": 2,
         "failed_attempts_by_cause": {"ik": 12, "no_placement": 2}},
        {"world": "sim_layout/1", "robot": "tiago_dual", "accepted": 0, "requested": 2,
         "failed_attempts_by_cause": {"ik": 8, "collision": 1}},
    ]  # fmt: skip
    assert plan_verdict(1, results) == (
        "plan accepted 0 of 4 trajectories: ik 20, no_placement 2, collision 1 "
        "(source/tiago_dual 0 of 2, sim_layout/1/tiago_dual 0 of 2); see plan_report.json"
    )
    results[1]["accepted"] = 1
    assert plan_verdict(1, results) is None
    assert plan_verdict(2, results) is not None and "min_accepted is 2" in str(plan_verdict(2, results))
    assert plan_verdict(0, [{"world": "w", "robot": "r", "accepted": 0, "requested": 3}]) is None
    assert plan_verdict(1, [{"world": "w", "robot": "r", "accepted": 0, "requested": 3}]) == (
        "plan accepted 0 of 3 trajectories: no attempt was made; see plan_report.json"
    )


def test_min_accepted_beyond_the_request_is_a_spec_error() -> None:
    with pytest.raises(ValidationError, match="min_accepted .5. exceeds the trajectories"):
        TaskSpec.model_validate({"trajectories_per_scene": 1, "robots": ["tiago_dual"], "min_accepted": 5})
    assert TaskSpec().min_accepted == 1


@pytest.mark.parametrize(("min_outputs", "status"), [(3, "succeeded"), (4, "failed")])
def test_a_verdict_fails_the_job_after_every_stage_ran(
    env: tuple[AppContext, InProcessExecutor, str], min_outputs: int, status: str
) -> None:
    ctx, executor, tenant = env
    job_id = create_job(
        ctx.factory,
        executor,
        tenant_id=tenant,
        demo_id=None,
        pipeline="synthetic",
        spec={"shards": 3, "work_ms": 1, "min_outputs": min_outputs},
    ).job_id
    _run(ctx, executor, job_id)
    with ctx.engine.connect() as conn:
        view = job_status(conn, job_id)
    assert view["status"] == status
    assert [st["status"] for st in view["stages"]] == ["succeeded", "succeeded"]  # the report would run
    if status == "succeeded":
        assert view["error"] is None and view["retryable"] is False
        return
    assert view["error"] == "gather saw 3 outputs, fewer than min_outputs 4"
    assert view["retryable"] is False and view["failures"] == []
    with pytest.raises(JobConflict, match="nothing to retry: every stage ran, and gather saw 3 outputs"):
        retry_job(ctx.factory, executor, job_id)
    with ctx.factory() as s:
        assert get_job(s, job_id).status == "failed"  # the refused retry changed nothing


def test_real_plan_results_give_a_verdict_with_their_causes(planned_job: dict) -> None:
    """The shared embedded job's own plan results: what it accepted, judged against more than it asked."""
    plan = [
        json.loads(p.read_text())
        for p in sorted(Path(planned_job["out"]).rglob("plan_report.json"))
        if "/plan/" in p.as_posix()
    ]
    results = [{"world": r["world"], "robot": r["robot"], **r["summary"]} for r in plan]
    accepted = sum(r["accepted"] for r in results)
    requested = sum(r["requested"] for r in results)
    assert all("failed_attempts_by_cause" in r for r in results)
    assert plan_verdict(accepted, results) is None
    verdict = plan_verdict(accepted + 1, results)
    assert verdict is not None and verdict.startswith(f"plan accepted {accepted} of {requested} trajectories")


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_wanda_run_of_an_unreachable_placement_exits_1_with_the_causes(
    recorded_demo: tuple[Path, Path], tmp_path: Path
) -> None:
    """A spec that cannot be satisfied (the robot must stand 4.5-5 m from what it grasps): `wanda run`
    ends the job failed, exits 1, names plan's causes, and the report says so first."""
    spec = {
        "stop_after": "report",
        "robots": ["tiago_dual"],
        "scenes": {"source": False, "sim_layouts": [1], "placements_per_scene": 4},
        "trajectories_per_scene": 1,
        "reconstruction": {"frame_stride": 6, "held_out_views": 3, "splat_spacing_m": 0.015},
        "planning": {
            "attempts_per_trajectory": 2,
            # the demo's own object-relative pose is not a candidate: it is feasible in layout 1
            "base_candidates": {"radius_m": {"min": 4.5, "max": 5.0}, "include_source": False},
        },
    }
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps(spec))
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "wanda", "run", "--demo", str(recorded_demo[0]), "--spec", str(spec_path),
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=1100,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr[-3000:]
    # the summary is the last thing printed (native libraries print their banners on stdout too)
    printed = "\n" + done.stdout
    summary = json.loads(printed[printed.rindex("\n{\n") + 1 :])
    assert summary["status"] == "failed"
    assert summary["error"].startswith("plan accepted 0 of 1 trajectories: "), summary["error"]
    assert set(summary["stages"].values()) == {"succeeded"}
    report = json.loads((out / "report.json").read_text())
    assert report["verdict"] == {"failed": True, "reason": summary["error"]}
    assert "This job failed:" in (out / "report.html").read_text()
