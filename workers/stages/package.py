"""package: the rendered trajectories as datasets (LeRobot, HDF5), one per target robot.

One shard per robot that has rendered trajectories (a dataset's state and action vectors are the robot's).
For each of its trajectories the shard joins the render shards' per-camera chunks without re-encoding
(:func:`services.rendering.video.concat_videos`), resamples the planned trajectory to the render rate
(the videos' frames), builds the episode (state, action, task, per-episode metadata: source demo, world,
placement, expansion type, seeds; :func:`services.packaging.episodes.episode_from_trajectory`) and writes
every format of ``outputs.formats``: ``lerobot_v3`` (LeRobot v3.0), ``lerobot_v2.1`` (what openpi reads) and
``hdf5`` (robomimic-style, :mod:`services.packaging.hdf5`), each uploaded file by file under
``<robot>/<format>/`` so that downloading the artifacts gives a dataset folder LeRobot loads (or, for
``hdf5``, the one file ``<robot>/hdf5/dataset.hdf5``).
"""

from __future__ import annotations

import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

from workers.stages.base import PlanContext, ShardContext
from workers.stages.plan import _fetch, load_source_task

FORMAT_VERSIONS = {"lerobot_v3": "v3.0", "lerobot_v2.1": "v2.1", "hdf5": "hdf5"}  # spec format -> writer


class PackageStage:
    name = "package"

    def plan(self, ctx: PlanContext) -> list[dict[str, Any]]:
        keep = ("world", "robot", "trajectory", "plan_position", "steps", "cameras", "domain_randomization")
        renders = [
            {"position": position, **{k: r[k] for k in keep if k in r}}
            for position, r in enumerate(ctx.results.get("render", []))
        ]
        robots = sorted({r["robot"] for r in renders})
        return [{"robot": robot, "renders": [r for r in renders if r["robot"] == robot]} for robot in robots]

    def run(self, ctx: ShardContext, params: dict[str, Any]) -> dict[str, Any]:
        from services.packaging.dataset import create_writer
        from services.packaging.episodes import action_names, episode_from_trajectory, state_names
        from services.packaging.features import camera_key, dataset_features, depth_key
        from services.planning.trajectory import Trajectory, resample

        spec = ctx.task_spec
        rs = spec.render
        robot = params["robot"]
        shards: dict[tuple[str, str], list[tuple[int, dict[str, Any]]]] = defaultdict(list)
        for r in params["renders"]:
            shards[(r["world"], r["trajectory"])].append((int(r["position"]), r))
        with tempfile.TemporaryDirectory(dir=ctx.scratch) as tmp:
            work = Path(tmp)
            source = load_source_task(ctx, work / "source")
            task = spec.instruction or source.instruction
            episodes = []
            sizes: dict[str, tuple[int, int]] = {}
            for n, ((world, name), parts) in enumerate(sorted(shards.items())):
                ctx.check_cancelled()
                parts.sort(key=lambda pr: pr[1]["steps"][0])
                first = parts[0][1]
                ep_dir = work / f"episode_{n:05d}"
                _fetch(ctx, "plan", int(first["plan_position"]), [name], ep_dir)
                traj = resample(Trajectory.load(ep_dir / name), rs.fps)
                videos, depths = {}, {}
                for cam, info in first["cameras"].items():
                    sizes[cam] = (int(info["size"][0]), int(info["size"][1]))
                    videos[camera_key(cam)] = _joined(ctx, parts, cam, "video", ep_dir / f"{cam}.mp4")
                    if info.get("depth"):
                        depths[depth_key(cam)] = _joined(
                            ctx, parts, cam, "depth", ep_dir / f"{cam}_depth.mkv"
                        )
                meta = {
                    "source_demo": ctx.demo.id if ctx.demo else None,
                    "world": world,
                    "trajectory": name,
                    "trajectory_seed": traj.seed,
                    "job_seed": spec.seed,
                    "expansion_type": traj.feasibility.get("expansion_type", "none"),
                    "domain_randomization": first.get("domain_randomization", {}),
                }
                episodes.append(episode_from_trajectory(traj, videos, task, meta, depths or None))
            if not episodes:
                return {"robot": robot, "episodes": 0, "formats": {}}
            features = dataset_features(
                rs.fps,
                state_names(traj),  # every trajectory of a robot has its joints
                action_names(traj),
                sizes,
                rs.codec,
                dict(sizes) if rs.depth else None,
                episodes[0].environment_names,  # the task objects of the source task: one set per job
            )
            formats: dict[str, Any] = {}
            for fmt in spec.outputs.formats:
                root = work / "datasets" / robot / fmt
                with create_writer(root, features, robot, FORMAT_VERSIONS[fmt]) as writer:  # type: ignore[arg-type]
                    for ep in episodes:
                        writer.add_episode(ep)
                    writer.finalize()
                files = sorted(p for p in root.rglob("*") if p.is_file())
                for f in files:
                    ctx.put_file(f"{robot}/{fmt}/{f.relative_to(root).as_posix()}", f, _content_type(f))
                formats[fmt] = {"files": len(files), "bytes": sum(f.stat().st_size for f in files)}
            frames = sum(len(ep.timestamps) for ep in episodes)
        return {
            "robot": robot,
            "episodes": len(episodes),
            "frames": frames,
            "data_s": round(frames / rs.fps, 3),
            "cameras": sorted(sizes),
            "formats": formats,
        }


def _joined(
    ctx: ShardContext, parts: list[tuple[int, dict[str, Any]]], camera: str, kind: str, out: Path
) -> Path:
    """One trajectory's ``kind`` ("video" or "depth") chunks of ``camera``, fetched from its render shards
    (``parts``: position and result, in step order) and joined without re-encoding into ``out``."""
    from services.rendering.video import concat_videos

    chunks = []
    for position, r in parts:
        name = r["cameras"][camera][kind]
        chunks.append(_fetch(ctx, "render", position, [name], out.parent / f"{position:05d}") / name)
    concat_videos(chunks, out)
    return out


def _content_type(path: Path) -> str:
    return {
        ".json": "application/json",
        ".jsonl": "application/x-ndjson",
        ".parquet": "application/vnd.apache.parquet",
        ".mp4": "video/mp4",
        ".hdf5": "application/x-hdf5",
    }.get(path.suffix, "application/octet-stream")
