"""LeRobot v3.0 and v2.1 writers: synthetic trajectories and videos in, read back with
services.demo.lerobot_dataset's reader and checked against the inputs and numpy."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from bundle_factory import smooth_rgb

from services.demo.lerobot_dataset import open_episode
from services.demo.media import iter_video
from services.geometry.transforms import base_velocities
from services.packaging.dataset import LeRobotVersion, create_writer
from services.packaging.episodes import Episode, action_names, episode_from_trajectory, state_names
from services.packaging.features import (
    DatasetFeatures,
    PackagingError,
    camera_key,
    dataset_features,
    depth_key,
)
from services.packaging.lerobot_v2 import LeRobotV2Writer
from services.packaging.lerobot_v3 import LeRobotV3Writer
from services.packaging.stats import PixelHistogram, sample_indices, vector_stats
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.rendering.video import CameraVideoWriter, DepthVideoWriter, read_depth_video

FPS = 10
W, H = 64, 48
LENGTHS = (12, 20, 7)
CAMERAS = ("head", "right_wrist")
TASKS = ("pick up the can", "put the can in the bin", "pick up the can")
QUANTILE_KEYS = ("q01", "q10", "q50", "q90", "q99")


def make_trajectory(n: int, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    base = np.stack([0.3 * t + seed, 0.1 * np.sin(t), np.pi - 0.2 + 0.5 * t], axis=1)  # yaw crosses +pi
    base[:, 2] = (base[:, 2] + np.pi) % (2 * np.pi) - np.pi
    joints = np.stack([0.1 + 0.01 * t, np.sin(t + seed), rng.normal(0, 0.2, n)], axis=1)
    half = n // 2
    return Trajectory(
        robot_id="tiago_dual",
        world=f"sim_layout/{seed}",
        fps=float(FPS),
        seed=100 + seed,
        joint_names=["torso_lift_joint", "arm_right_1_joint", "arm_left_1_joint"],
        base=base,
        joints=joints,
        grippers={"right": np.linspace(0.0, 1.0, n), "left": np.full(n, 0.25)},
        objects={},
        object_contact={},
        cameras={},
        segments=[
            TrajectorySegment("navigation", 0, half, "nav"),
            TrajectorySegment("contact", half, n, "grasp", arms=["right"], object="can", contact=0),
        ],
        feasibility={"accepted": True},
        placement={"0": np.eye(4).tolist()},
    )


def depth_frames(n: int, seed: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    out = np.empty((n, H, W), dtype=np.uint16)
    for i in range(n):
        out[i] = 400 + 7 * xx + 3 * yy + 50 * i + 100 * seed
        out[i, :4, :4] = 0  # no reading
    return out


@dataclass
class Inputs:
    trajectories: list[Trajectory]
    episodes: list[Episode]
    rgb: list[dict[str, np.ndarray]]  # per episode: key -> frames decoded from the source video
    depth: list[np.ndarray]  # per episode: the depth written (lossless)


def make_inputs(folder: Path, crf: dict[int, int] | None = None) -> Inputs:
    """Three episodes of trajectories with two camera videos and one depth video each."""
    folder.mkdir(parents=True, exist_ok=True)
    trajs, episodes, rgb, depth = [], [], [], []
    for e, n in enumerate(LENGTHS):
        traj = make_trajectory(n, e)
        videos, decoded = {}, {}
        for c, cam in enumerate(CAMERAS):
            path = folder / f"ep{e}_{cam}.mp4"
            with CameraVideoWriter(path, W, H, FPS, crf=(crf or {}).get(e)) as w:
                w.add_many(smooth_rgb(n, H, W, seed=10 * e + c))
            videos[camera_key(cam)] = path
            decoded[camera_key(cam)] = np.stack(list(iter_video(path)))
        d = depth_frames(n, e)
        dpath = folder / f"ep{e}_head_depth.mkv"
        with DepthVideoWriter(dpath, W, H, FPS) as w:
            w.add_many(d)
        meta: dict[str, Any] = {
            "source_demo": "demo-7",
            "expansion": "ose" if e != 1 else "cse",
            "scene": f"kitchen{e % 2}",
            "expansion_seed": np.int64(1000 + e),  # numpy scalars are taken as plain numbers
        }
        episodes.append(episode_from_trajectory(traj, videos, TASKS[e], meta, {depth_key("head"): dpath}))
        trajs.append(traj)
        rgb.append(decoded)
        depth.append(d)
    return Inputs(trajs, episodes, rgb, depth)


def make_features(traj: Trajectory) -> DatasetFeatures:
    return dataset_features(
        FPS, state_names(traj), action_names(traj), {c: (W, H) for c in CAMERAS}, "h264", {"head": (W, H)}
    )


def write_dataset(version: LeRobotVersion, root: Path, inputs: Inputs, **options: Any) -> Path:
    with create_writer(root, make_features(inputs.trajectories[0]), "tiago_dual", version, **options) as w:
        for i, ep in enumerate(inputs.episodes):
            assert w.add_episode(ep) == i
    return root


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    return make_inputs(tmp_path_factory.mktemp("inputs"))


@pytest.fixture(scope="module")
def v3_root(tmp_path_factory: pytest.TempPathFactory, inputs: Inputs) -> Path:
    return write_dataset("v3.0", tmp_path_factory.mktemp("v3") / "ds", inputs)


@pytest.fixture(scope="module")
def v2_root(tmp_path_factory: pytest.TempPathFactory, inputs: Inputs) -> Path:
    return write_dataset("v2.1", tmp_path_factory.mktemp("v2") / "ds", inputs)


# ---- the episode of a trajectory -----------------------------------------------------------------------


def test_episode_from_trajectory_layout(inputs: Inputs) -> None:
    traj, ep = inputs.trajectories[0], inputs.episodes[0]
    n = traj.n_frames
    assert ep.state_names == [
        *traj.joint_names,
        "base_x",
        "base_y",
        "base_yaw",
        "gripper_left",
        "gripper_right",
    ]
    assert ep.action_names == [
        *traj.joint_names,
        "base_vx",
        "base_vy",
        "base_wz",
        "gripper_left",
        "gripper_right",
    ]
    assert ep.state.dtype == np.float32 and ep.state.shape == (n, 8) and ep.action.shape == (n, 8)
    np.testing.assert_allclose(ep.state[:, :3], traj.joints, atol=1e-6)
    np.testing.assert_allclose(ep.state[:, 3:6], traj.base, atol=1e-6)
    np.testing.assert_allclose(ep.state[:, 6], traj.grippers["left"], atol=1e-7)
    np.testing.assert_allclose(ep.state[:, 7], traj.grippers["right"], atol=1e-7)
    # next joint targets, last repeated
    np.testing.assert_allclose(ep.action[:-1, :3], traj.joints[1:], atol=1e-6)
    np.testing.assert_allclose(ep.action[-1, :3], traj.joints[-1], atol=1e-6)
    # base twist: one Euler step in the base frame reproduces the next pose (yaw crosses +pi here)
    twist = ep.action[:, 3:6].astype(np.float64)
    np.testing.assert_allclose(twist, base_velocities(traj.base, FPS), atol=1e-5)
    yaw = traj.base[:-1, 2]
    step_x = traj.base[:-1, 0] + (np.cos(yaw) * twist[:-1, 0] - np.sin(yaw) * twist[:-1, 1]) / FPS
    np.testing.assert_allclose(step_x, traj.base[1:, 0], atol=1e-5)
    assert np.all(np.abs(twist[:, 2]) < 1.0)  # 0.5 rad/s, not a 2*pi wrap jump
    np.testing.assert_allclose(ep.action[:-1, 7], traj.grippers["right"][1:], atol=1e-7)
    np.testing.assert_allclose(ep.timestamps, np.arange(n) / FPS)
    assert ep.metadata["world"] == "sim_layout/0" and ep.metadata["seed"] == 100
    assert ep.metadata["source_demo"] == "demo-7" and ep.metadata["expansion"] == "ose"
    assert [s["kind"] for s in ep.metadata["segments"]] == ["navigation", "contact"]
    assert ep.metadata["placement"] == {"0": np.eye(4).tolist()}
    # the caller's metadata wins over the trajectory's own record
    again = episode_from_trajectory(traj, ep.videos, "t", {"world": "override"})
    assert again.metadata["world"] == "override"


# ---- v3.0 --------------------------------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def test_v3_layout_and_info(v3_root: Path, inputs: Inputs) -> None:
    info = _read_json(v3_root / "meta/info.json")
    total = sum(LENGTHS)
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "tiago_dual" and info["fps"] == FPS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, total, 2)
    assert info["splits"] == {"train": "0:3"} and info["chunks_size"] == 1000
    assert info["data_files_size_in_mb"] == 100 and info["video_files_size_in_mb"] == 200
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    assert list(feats) == [
        "observation.images.head",
        "observation.images.right_wrist",
        "observation.depth.head",
        "observation.state",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    head = feats["observation.images.head"]
    assert head["dtype"] == "video" and head["shape"] == [H, W, 3]
    assert head["names"] == ["height", "width", "channels"]
    assert head["info"]["video.codec"] == "h264" and head["info"]["video.pix_fmt"] == "yuv420p"
    assert head["info"]["video.fps"] == FPS and head["info"]["video.is_depth_map"] is False
    depth = feats["observation.depth.head"]
    assert depth["shape"] == [H, W, 1] and depth["info"]["video.codec"] == "ffv1"
    assert depth["info"]["video.pix_fmt"] == "gray16le" and depth["info"]["video.is_depth_map"] is True
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [8],
        "names": inputs.episodes[0].state_names,
    }
    assert feats["action"]["names"] == inputs.episodes[0].action_names
    assert feats["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    assert feats["index"] == {"dtype": "int64", "shape": [1], "names": None}
    # one data file and one video file per key hold all three episodes; nothing left in staging
    assert sorted(str(p.relative_to(v3_root)) for p in (v3_root / "data").rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet"
    ]
    for key in ("observation.images.head", "observation.images.right_wrist", "observation.depth.head"):
        assert [p.name for p in (v3_root / "videos" / key).rglob("*") if p.is_file()] == ["file-000.mp4"]
    assert not list(v3_root.parent.glob(".ds.*"))
    assert not (v3_root / ".episode_videos").exists()
    tasks = pq.read_table(v3_root / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": ["pick up the can", "put the can in the bin"]}


def test_v3_episodes_table(v3_root: Path, inputs: Inputs) -> None:
    rows = pq.read_table(v3_root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    for e, row in enumerate(rows):
        n = LENGTHS[e]
        assert row["length"] == n and row["tasks"] == [TASKS[e]]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (starts[e], starts[e + 1])
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert (row["meta/episodes/chunk_index"], row["meta/episodes/file_index"]) == (0, 0)
        for key in ("observation.images.head", "observation.images.right_wrist", "observation.depth.head"):
            assert row[f"videos/{key}/from_timestamp"] == pytest.approx(starts[e] / FPS, abs=1e-12)
            assert row[f"videos/{key}/to_timestamp"] == pytest.approx(starts[e + 1] / FPS, abs=1e-12)
        # per-episode stats columns, as LeRobot 0.4 keeps them
        state = inputs.episodes[e].state.astype(np.float64)
        np.testing.assert_allclose(row["stats/observation.state/mean"], state.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(
            row["stats/observation.state/q99"], np.quantile(state, 0.99, axis=0), rtol=1e-12
        )
        assert row["stats/observation.state/count"] == [n]
        assert row["stats/observation.images.head/count"] == [len(sample_indices(n))]
        assert np.asarray(row["stats/observation.images.head/mean"]).shape == (3, 1, 1)


def test_v3_read_back_frames_values_and_videos(v3_root: Path, inputs: Inputs) -> None:
    index = 0
    for e, src in enumerate(inputs.episodes):
        ep = open_episode(v3_root, e)
        n = LENGTHS[e]
        assert ep.version == "v3.0" and ep.length == n and ep.tasks == [TASKS[e]]
        assert ep.feature_names("observation.state") == src.state_names
        np.testing.assert_array_equal(ep.feature_values("observation.state"), src.state.astype(np.float64))
        np.testing.assert_array_equal(ep.feature_values("action"), src.action.astype(np.float64))
        np.testing.assert_allclose(ep.timestamps(), np.arange(n) / FPS, atol=1e-6)
        np.testing.assert_array_equal(ep.feature_values("frame_index")[:, 0], np.arange(n))
        np.testing.assert_array_equal(ep.feature_values("index")[:, 0], np.arange(index, index + n))
        np.testing.assert_array_equal(ep.feature_values("episode_index")[:, 0], np.full(n, e))
        np.testing.assert_array_equal(ep.feature_values("task_index")[:, 0], np.full(n, 1 if e == 1 else 0))
        index += n
        for key in ("observation.images.head", "observation.images.right_wrist"):
            frames = np.stack(list(ep.video_frames(key)))
            # packets are copied, so the joined file decodes to exactly the source video's frames
            np.testing.assert_array_equal(frames, inputs.rgb[e][key])
        video = ep.videos["observation.depth.head"]
        depth = read_depth_video(video.path)
        first = int(round(video.from_s * FPS))
        np.testing.assert_array_equal(depth[first : first + n], inputs.depth[e])
    assert index == sum(LENGTHS)


def test_v3_stats_against_numpy(v3_root: Path, inputs: Inputs) -> None:
    stats = _read_json(v3_root / "meta/stats.json")
    assert set(stats) == set(_read_json(v3_root / "meta/info.json")["features"])
    for key, values in [
        ("observation.state", np.concatenate([e.state for e in inputs.episodes]).astype(np.float64)),
        ("action", np.concatenate([e.action for e in inputs.episodes]).astype(np.float64)),
    ]:
        s = stats[key]
        np.testing.assert_allclose(s["min"], values.min(axis=0), rtol=0, atol=0)
        np.testing.assert_allclose(s["max"], values.max(axis=0), rtol=0, atol=0)
        np.testing.assert_allclose(s["mean"], values.mean(axis=0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s["std"], values.std(axis=0), rtol=1e-12, atol=1e-12)
        for q, name in zip((0.01, 0.10, 0.50, 0.90, 0.99), QUANTILE_KEYS, strict=True):
            np.testing.assert_allclose(s[name], np.quantile(values, q, axis=0), rtol=1e-12, atol=1e-12)
        assert s["count"] == [sum(LENGTHS)]
    np.testing.assert_allclose(stats["index"]["max"], [sum(LENGTHS) - 1])
    np.testing.assert_allclose(stats["timestamp"]["max"], [(max(LENGTHS) - 1) / FPS], rtol=1e-6)
    # images: per channel over LeRobot's sampled frames of every episode, in [0, 1]
    for key in ("observation.images.head", "observation.images.right_wrist"):
        pixels = np.concatenate(
            [inputs.rgb[e][key][sample_indices(n)].reshape(-1, 3) for e, n in enumerate(LENGTHS)]
        ).astype(np.float64)
        s = {k: np.asarray(v) for k, v in stats[key].items()}
        assert s["mean"].shape == (3, 1, 1)
        np.testing.assert_allclose(s["mean"][:, 0, 0], pixels.mean(axis=0) / 255, rtol=1e-12)
        np.testing.assert_allclose(s["std"][:, 0, 0], pixels.std(axis=0) / 255, rtol=1e-9)
        np.testing.assert_allclose(s["min"][:, 0, 0], pixels.min(axis=0) / 255)
        np.testing.assert_allclose(s["q01"][:, 0, 0], np.quantile(pixels, 0.01, axis=0) / 255, rtol=1e-12)
        np.testing.assert_allclose(s["q99"][:, 0, 0], np.quantile(pixels, 0.99, axis=0) / 255, rtol=1e-12)
        assert s["min"].min() >= 0.0 and s["max"].max() <= 1.0
        assert s["count"].tolist() == [sum(len(sample_indices(n)) for n in LENGTHS)]
    # depth: millimetres, zeros (no reading) left out
    mm = np.concatenate([d.reshape(-1) for d in inputs.depth]).astype(np.float64)
    mm = mm[mm > 0]
    s = {k: np.asarray(v) for k, v in stats["observation.depth.head"].items()}
    assert s["mean"].shape == (1, 1, 1)
    np.testing.assert_allclose(s["mean"].ravel(), [mm.mean()], rtol=1e-12)
    np.testing.assert_allclose(s["q50"].ravel(), [np.quantile(mm, 0.5)], rtol=1e-12)
    np.testing.assert_allclose(s["min"].ravel(), [mm.min()])


def test_side_table_filters(v3_root: Path, v2_root: Path) -> None:
    for root in (v3_root, v2_root):
        table = pq.read_table(root / "meta/wanda_episodes.parquet")
        rows = table.to_pylist()
        assert [r["episode_index"] for r in rows] == [0, 1, 2]
        assert [r["expansion"] for r in rows] == ["ose", "cse", "ose"]
        assert [r["world"] for r in rows] == ["sim_layout/0", "sim_layout/1", "sim_layout/2"]
        assert [r["seed"] for r in rows] == [100, 101, 102]
        assert (
            table.schema.field("seed").type == "int64"
            and table.schema.field("expansion_seed").type == "int64"
        )
        assert json.loads(rows[2]["placement"]) == {"0": np.eye(4).tolist()}
        assert [json.loads(r["segments"])[1]["kind"] for r in rows] == ["contact"] * 3
        assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in rows] == [
            (0, 12),
            (12, 32),
            (32, 39),
        ]
        ose = [r["episode_index"] for r in rows if r["expansion"] == "ose" and r["scene"] == "kitchen0"]
        assert ose == [0, 2]


# ---- v2.1 ----------------------------------------------------------------------------------------------


def test_v2_layout_and_read_back(v2_root: Path, v3_root: Path, inputs: Inputs) -> None:
    info = _read_json(v2_root / "meta/info.json")
    assert info["codebase_version"] == "v2.1"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert (info["total_videos"], info["total_chunks"], info["chunks_size"]) == (9, 1, 1000)
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["features"] == _read_json(v3_root / "meta/info.json")["features"]
    assert (v2_root / "videos/chunk-000/observation.depth.head/episode_000002.mp4").is_file()
    lines = [json.loads(x) for x in (v2_root / "meta/episodes.jsonl").read_text().splitlines()]
    assert lines == [{"episode_index": e, "tasks": [TASKS[e]], "length": LENGTHS[e]} for e in range(3)]
    tasks = [json.loads(x) for x in (v2_root / "meta/tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": TASKS[0]}, {"task_index": 1, "task": TASKS[1]}]
    ep_stats = [json.loads(x) for x in (v2_root / "meta/episodes_stats.jsonl").read_text().splitlines()]
    assert [s["episode_index"] for s in ep_stats] == [0, 1, 2]
    action = inputs.episodes[1].action.astype(np.float64)
    np.testing.assert_allclose(
        ep_stats[1]["stats"]["action"]["q01"], np.quantile(action, 0.01, axis=0), rtol=1e-12
    )
    assert np.asarray(ep_stats[1]["stats"]["observation.images.head"]["q99"]).shape == (3, 1, 1)
    # same inputs, same dataset stats as v3
    assert _read_json(v2_root / "meta/stats.json") == _read_json(v3_root / "meta/stats.json")
    for e, src in enumerate(inputs.episodes):
        ep = open_episode(v2_root, e)
        assert ep.version == "v2.1" and ep.length == LENGTHS[e] and ep.tasks == [TASKS[e]]
        np.testing.assert_array_equal(ep.feature_values("observation.state"), src.state.astype(np.float64))
        np.testing.assert_array_equal(ep.feature_values("action"), src.action.astype(np.float64))
        start = sum(LENGTHS[:e])
        np.testing.assert_array_equal(ep.feature_values("index")[:, 0], np.arange(start, start + LENGTHS[e]))
        for key in ("observation.images.head", "observation.images.right_wrist"):
            np.testing.assert_array_equal(np.stack(list(ep.video_frames(key))), inputs.rgb[e][key])
        np.testing.assert_array_equal(
            read_depth_video(ep.videos["observation.depth.head"].path), inputs.depth[e]
        )


# ---- file rolling, atomicity, checks -----------------------------------------------------------------------


def test_v3_rolls_files_and_chunks(tmp_path: Path) -> None:
    # episode 2 is encoded with another crf: its stream cannot join the file of episodes 0 and 1
    inputs = make_inputs(tmp_path / "in", crf={2: 30})
    big = write_dataset("v3.0", tmp_path / "big", inputs)
    rows = pq.read_table(big / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    key = "videos/observation.images.head"
    assert [(r[f"{key}/file_index"], r[f"{key}/from_timestamp"]) for r in rows] == [
        (0, 0.0),
        (0, 1.2),
        (1, 0.0),
    ]
    assert [r["videos/observation.depth.head/file_index"] for r in rows] == [0, 0, 0]  # FFV1 headers equal
    # tiny limits: a new data and video file per episode, two files per chunk folder
    small = write_dataset(
        "v3.0",
        tmp_path / "small",
        inputs,
        chunks_size=2,
        data_files_size_in_mb=1e-4,
        video_files_size_in_mb=1e-4,
    )
    files = sorted((small / "meta/episodes").glob("chunk-*/file-*.parquet"))
    rows = [row for f in files for row in pq.read_table(f).to_pylist()]
    assert [(r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) for r in rows] == [
        (0, 0),
        (0, 1),
        (1, 0),
    ]
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0)]
    assert [(r[f"{key}/chunk_index"], r[f"{key}/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0)]
    assert all(r[f"{key}/from_timestamp"] == 0.0 for r in rows)
    assert (small / "videos/observation.images.head/chunk-001/file-000.mp4").is_file()
    for e in range(3):
        ep = open_episode(small, e)
        np.testing.assert_array_equal(
            np.stack(list(ep.video_frames("observation.images.head"))),
            inputs.rgb[e]["observation.images.head"],
        )
        np.testing.assert_array_equal(ep.feature_values("observation.state"), inputs.episodes[e].state)
    stats = _read_json(small / "meta/stats.json")
    state = np.concatenate([e.state for e in inputs.episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["q10"], np.quantile(state, 0.1, axis=0), rtol=1e-12)


def test_writer_is_atomic(tmp_path: Path, inputs: Inputs) -> None:
    root = tmp_path / "ds"
    features = make_features(inputs.trajectories[0])
    with pytest.raises(RuntimeError, match="boom"), LeRobotV3Writer.create(root, features, "tiago_dual") as w:
        w.add_episode(inputs.episodes[0])
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its staging folder
    # a rejected episode leaves the writer usable; finalize without episodes is refused
    w2 = LeRobotV2Writer.create(root, features, "tiago_dual")
    with pytest.raises(PackagingError, match="no episodes"):
        w2.finalize()
    bad = Episode(**{**inputs.episodes[0].__dict__, "state": inputs.episodes[0].state[:, :5]})
    with pytest.raises(PackagingError, match="5 columns"):
        w2.add_episode(bad)
    assert not root.exists()
    assert w2.add_episode(inputs.episodes[1]) == 0
    w2.finalize()
    assert _read_json(root / "meta/info.json")["total_frames"] == LENGTHS[1]
    # an existing dataset is kept unless overwrite=True, which replaces it whole
    with pytest.raises(PackagingError, match="exists"):
        LeRobotV3Writer.create(root, features, "tiago_dual")
    with LeRobotV3Writer.create(root, features, "tiago_dual", overwrite=True) as w3:
        w3.add_episode(inputs.episodes[2])
    info = _read_json(root / "meta/info.json")
    assert (info["codebase_version"], info["total_frames"]) == ("v3.0", LENGTHS[2])
    assert not (root / "meta/episodes.jsonl").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_rejects_what_does_not_match_the_declaration(tmp_path: Path, inputs: Inputs) -> None:
    features = make_features(inputs.trajectories[0])
    ep = inputs.episodes[0]
    w = LeRobotV3Writer.create(tmp_path / "ds", features, "tiago_dual")
    cases: list[tuple[Episode, str]] = [
        (Episode(**{**ep.__dict__, "state_names": [f"s{i}" for i in range(8)]}), "names"),
        (
            Episode(**{**ep.__dict__, "videos": {camera_key("head"): ep.videos[camera_key("head")]}}),
            "missing",
        ),
        (Episode(**{**ep.__dict__, "timestamps": ep.timestamps * 1.01}), "timestamps"),
        (Episode(**{**ep.__dict__, "task": " "}), "task"),
        (Episode(**{**ep.__dict__, "metadata": {"writer": object()}}), "JSON-like"),
        # episode 1's video has 20 frames, this episode 12
        (
            Episode(
                **{
                    **ep.__dict__,
                    "videos": {
                        **ep.videos,
                        camera_key("head"): inputs.episodes[1].videos[camera_key("head")],
                    },
                }
            ),
            "20 frames",
        ),
        (Episode(**{**ep.__dict__, "depth_videos": {}, "videos": {**ep.videos, **ep.depth_videos}}), "depth"),
    ]
    for bad, message in cases:
        with pytest.raises(PackagingError, match=message):
            w.add_episode(bad)
    small = dataset_features(FPS, features.state_names, features.action_names, {c: (32, 24) for c in CAMERAS})
    with (
        pytest.raises(PackagingError, match="size 64x48, declared 32x24"),
        LeRobotV3Writer.create(tmp_path / "ds2", small, "tiago_dual") as w2,
    ):
        w2.add_episode(Episode(**{**ep.__dict__, "depth_videos": {}}))
    with pytest.raises(PackagingError, match="integer fps"):
        dataset_features(29.97, ["a"], ["b"], {"head": (W, H)})
    w.abort()
    assert list(tmp_path.iterdir()) == []


# ---- stats primitives ---------------------------------------------------------------------------------


def test_stats_primitives_match_numpy() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(57, 4))
    s = vector_stats(x)
    for q, name in zip((0.01, 0.10, 0.50, 0.90, 0.99), QUANTILE_KEYS, strict=True):
        np.testing.assert_allclose(s[name], np.quantile(x, q, axis=0), rtol=1e-12)
    one = vector_stats(np.array([[2.0, 3.0]]))
    assert one["std"].tolist() == [0.0, 0.0] and one["q01"].tolist() == [2.0, 3.0]
    frames = rng.integers(0, 256, size=(5, 7, 9, 3), dtype=np.uint8)
    hist = PixelHistogram(3, 256, 1 / 255)
    for f in frames:
        hist.add(f)
    px = frames.reshape(-1, 3).astype(np.float64)
    hs = hist.stats()
    for q, name in zip((0.01, 0.10, 0.50, 0.90, 0.99), QUANTILE_KEYS, strict=True):
        np.testing.assert_allclose(hs[name][:, 0, 0], np.quantile(px, q, axis=0) / 255, rtol=1e-12)
    np.testing.assert_allclose(hs["std"][:, 0, 0], px.std(axis=0) / 255, rtol=1e-9)
    assert hs["count"].tolist() == [5]
    # LeRobot's sample counts (compute_stats.estimate_num_samples docstring): 100 up to ~500, 177 at 1000
    assert [len(sample_indices(n)) for n in (7, 100, 500, 1000, 2000)] == [7, 100, 105, 177, 299]
    assert sample_indices(1000)[0] == 0 and sample_indices(1000)[-1] == 999
