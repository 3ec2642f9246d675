"""The render stage in an embedded job (the shared ``planned_job``): every accepted trajectory rendered
for every camera its robot has, in shards that tile its steps, videos and depth streams that decode to the
right number of frames, previews; and a rendered frame equal to an independent render of that step."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from services.demo.media import iter_video, probe_video, read_png
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory, resample
from services.rendering.color import color_jitter, sample_domain_randomization
from services.rendering.foreground import Light
from services.rendering.splats import load_splat_scene
from services.rendering.trajectory_render import RenderConfig, TrajectoryRenderer
from services.rendering.video import concat_videos, read_depth_video
from services.robots.model import load_robot
from services.spec import TaskSpec
from workers.stages.plan import world_ids
from workers.stages.render import randomization_seed


def _by_name(job: dict, stage: str) -> dict[tuple[int, str], Path]:
    out = Path(job["out"])
    return {
        ((a["shard"] or 0), a["name"]): out / a["path"]
        for a in job["view"]["artifacts"]
        if a["stage"] == stage
    }


def _renders(job: dict) -> list[dict]:
    return [
        json.loads(p.read_text()) | {"_dir": p.parent}
        for (_, n), p in _by_name(job, "render").items()
        if n.endswith("_render.json")
    ]


def test_every_accepted_trajectory_is_rendered_per_camera(planned_job: dict, tmp_path: Path) -> None:
    view = planned_job["view"]
    assert view["status"] == "succeeded", view.get("failures")
    accepted = set()
    for (_, name), path in _by_name(planned_job, "plan").items():
        if name == "plan_report.json":
            report = json.loads(path.read_text())
            accepted |= {
                (report["world"], report["robot"], p.name) for p in path.parent.glob("trajectory_*.npz")
            }
    assert accepted
    shards: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in _renders(planned_job):
        shards[(r["world"], r["robot"], r["trajectory"])].append(r)
    assert set(shards) == accepted
    for key, rs in shards.items():
        rs.sort(key=lambda r: r["steps"][0])
        n = rs[0]["n_steps"]
        assert [r["steps"] for r in rs] == [[a, min(a + 50, n)] for a in range(0, n, 50)], key
        robot = load_robot(key[1])
        assert sorted(rs[0]["cameras"]) == sorted(
            c for c in ("head", "right_wrist") if c in robot.spec.cameras
        )
        stem = key[2].removesuffix(".npz")
        for cam in rs[0]["cameras"]:
            chunks = [r["_dir"] / r["cameras"][cam]["video"] for r in rs]
            for r, chunk in zip(rs, chunks, strict=True):
                probe = probe_video(chunk)
                assert (probe.width, probe.height, probe.n_frames) == (
                    224,
                    224,
                    r["steps"][1] - r["steps"][0],
                )
                depth = read_depth_video(r["_dir"] / r["cameras"][cam]["depth"])
                assert depth.shape == (probe.n_frames, 224, 224)
                if cam == "head":  # a room seen from 1.1 m: metres away (holes: nothing observed there)
                    valid = depth > 0
                    print(key, f"head depth valid {valid.mean():.2f}, median {np.median(depth[valid]):.0f}")
                    assert valid.mean() > 0.6 and 500 < np.median(depth[valid]) < 8000
            joined = concat_videos(chunks, tmp_path / f"{stem}_{cam}.mp4")
            assert joined.n_frames == n
        first = rs[0]["_dir"]
        sheet = read_png(first / f"{stem}_sheet.png")
        assert sheet.ndim == 3 and sheet.shape[0] > 100
        assert probe_video(first / f"{stem}_preview.mp4").n_frames == min(n, 8)  # 4 s at 2 fps
        assert set(rs[0]["ms_per_step"]) >= {"bg", "fg", "composite", "encode"}


def test_a_rendered_step_equals_an_independent_render(planned_job: dict) -> None:
    r = sorted(
        _renders(planned_job), key=lambda r: (r["world"] != "sim_layout/1", r["robot"], r["trajectory"])
    )[0]
    spec = TaskSpec.model_validate(planned_job["view"]["spec"])

    def plan_of(trajectory: Path) -> tuple[str, str]:
        report = json.loads((trajectory.parent / "plan_report.json").read_text())
        return report["robot"], report["world"]

    plan_dir = next(
        p.parent
        for (_, n), p in _by_name(planned_job, "plan").items()
        if n == r["trajectory"] and plan_of(p) == (r["robot"], r["world"])
    )
    traj = resample(Trajectory.load(plan_dir / r["trajectory"]), spec.render.fps)
    robot = load_robot(traj.robot_id)
    position = {w: i for i, w in world_ids(spec)}[r["world"]]
    recon = _by_name(planned_job, "reconstruct")
    splats = load_splat_scene(recon[(position, "splats.ply")])
    source = SourceTask.load(recon[(0, "source_task.json")].parent)
    sizes = {c: tuple(v["size"]) for c, v in r["cameras"].items()}
    index = int(r["trajectory"].removeprefix("trajectory_").removesuffix(".npz"))
    dr = sample_domain_randomization(
        spec.render.domain_randomization,
        np.random.default_rng(randomization_seed(spec, r["world"], robot.id, index)),
    )
    assert dr.to_json() == r["domain_randomization"]
    k = (r["steps"][0] + r["steps"][1]) // 2
    with TrajectoryRenderer(
        robot,
        splats,
        {n: o.mesh for n, o in source.objects.items()},
        RenderConfig.for_resolution("policy", sizes, False),
    ) as tr:
        frames = tr.render_step(
            traj, k, Light(direction=dr.light_direction, ambient=dr.ambient), lambda x: color_jitter(x, dr)
        )
    for cam, f in frames.items():
        decoded = list(iter_video(r["_dir"] / r["cameras"][cam]["video"]))[k - r["steps"][0]]
        mse = np.mean((decoded.astype(float) - f.rgb.astype(float)) ** 2)
        psnr = 10 * np.log10(255**2 / max(mse, 1e-9))
        print(f"{cam}: decoded vs independent render {psnr:.1f} dB")
        assert psnr > 32.0  # H.264 at crf 18 of the same image
        depth = read_depth_video(r["_dir"] / r["cameras"][cam]["depth"])[k - r["steps"][0]]
        assert np.mean(depth == f.depth_mm) > 0.99  # lossless, and the renderer is deterministic


def test_renders_report_their_holes(planned_job: dict) -> None:
    """Every render record gives each camera's hole fraction, measured from the rendered coverage alone; the
    job's summary weights them by steps per world and camera; the completed source world has almost none
    (without completion, against the simulator's truth: tests/test_reconstruction_fidelity.py)."""
    from services.rendering.summary import render_summary

    renders = [{k: v for k, v in r.items() if k != "_dir"} for r in _renders(planned_job)]
    acc: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0.0, 0.0])
    for r in renders:
        assert set(r["hole_fraction"]) == set(r["cameras"])
        n = r["steps"][1] - r["steps"][0]
        for cam, frac in r["hole_fraction"].items():
            assert 0.0 <= frac <= 1.0
            acc[(r["world"], cam)][0] += frac * n
            acc[(r["world"], cam)][1] += n
    summary = render_summary(renders)["hole_fraction"]
    print("hole fraction by world and camera", summary)
    for (world, cam), (a, n) in acc.items():
        assert abs(summary[world][cam] - a / n) <= 1e-5
    assert summary["source"]["head"] <= 0.02
