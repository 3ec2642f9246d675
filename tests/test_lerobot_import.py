"""LeRobot v2.1 and v3.0 episodes -> bundles, on tiny synthetic datasets built here (pyarrow + PyAV)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_factory import object_masks, smooth_rgb

from services.demo import schema
from services.demo.lerobot_import import import_lerobot, integrate_base_velocity
from services.demo.masks import rle_encode
from services.demo.media import VideoEncoder, write_png
from services.demo.reader import open_bundle
from services.demo.validate import validate_bundle
from services.robots.model import load_robot

FPS = 10
W, H = 64, 48
LENGTHS = (14, 20, 16)  # frames of episodes 0, 1, 2
STATE_NAMES = ["torso", *(f"r_arm_{i}" for i in range(7)), "r_grip", "l_grip"]
BASE_NAMES = ["x", "y", "theta"]
TASKS = ["pick up the cup", "put the cup in the sink"]
KEYS = ("observation.images.head", "observation.images.wrist_right")
MAE_BOUND = 6.0


@dataclass
class Episode:
    index: int
    state: np.ndarray  # (N, 10) float32, raw dataset values
    base: np.ndarray  # (N, 3) float32
    frames: dict[str, np.ndarray] = field(default_factory=dict)  # key -> (N, H, W, 3)
    task_index: int = 0


def make_episodes() -> list[Episode]:
    eps = []
    for e, n in enumerate(LENGTHS):
        s = np.linspace(0, 1, n)
        state = np.zeros((n, len(STATE_NAMES)), np.float32)
        state[:, 0] = 0.05 + 0.1 * s + 0.01 * e  # torso, m
        for j in range(7):
            state[:, 1 + j] = 0.2 * np.sin(np.pi * s + j + e)  # rad, within every arm joint's limits
        state[:, 4] = np.degrees(state[:, 4])  # r_arm_3 is recorded in degrees
        state[:, 8] = 0.04 * (1 - s)  # r_grip: 0.04 open -> 0.0 closed
        state[:, 9] = 0.04
        base = np.stack([s + e, 0.5 * s, 0.1 * s - 0.05 * e], axis=1).astype(np.float32)
        ep = Episode(e, state, base, task_index=e % 2)
        for k, key in enumerate(KEYS):
            frames = smooth_rgb(n, H, W, seed=10 * e + k).astype(np.int16)
            ep.frames[key] = np.clip(frames + 40 * (e - 1), 0, 255).astype(np.uint8)
        eps.append(ep)
    return eps


def features(keys: tuple[str, ...]) -> dict[str, Any]:
    feats: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
        "observation.base_pose": {"dtype": "float32", "shape": [3], "names": {"axes": BASE_NAMES}},
        "action": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for key in keys:
        feats[key] = {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.height": H, "video.width": W, "video.codec": "h264", "video.fps": FPS},
        }
    return feats


def data_table(eps: list[Episode]) -> pa.Table:
    offset = [0, *np.cumsum([len(e.state) for e in eps])]
    cols: dict[str, list[Any]] = {k: [] for k in ("observation.state", "observation.base_pose", "action")}
    for e in eps:
        cols["observation.state"].extend(e.state.tolist())
        cols["observation.base_pose"].extend(e.base.tolist())
        cols["action"].extend(e.state.tolist())
    n_all = offset[-1]
    lst = pa.list_(pa.float32())
    return pa.table(
        {
            "observation.state": pa.array(cols["observation.state"], type=lst),
            "observation.base_pose": pa.array(cols["observation.base_pose"], type=lst),
            "action": pa.array(cols["action"], type=lst),
            "timestamp": pa.array(np.concatenate([np.arange(len(e.state)) / FPS for e in eps]), pa.float32()),
            "frame_index": pa.array(np.concatenate([np.arange(len(e.state)) for e in eps]), pa.int64()),
            "episode_index": pa.array(np.concatenate([[e.index] * len(e.state) for e in eps]), pa.int64()),
            "index": pa.array(np.arange(n_all), pa.int64()),
            "task_index": pa.array(np.concatenate([[e.task_index] * len(e.state) for e in eps]), pa.int64()),
        }
    )


def encode(path: Path, frames: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    enc = VideoEncoder(path, W, H, fps=FPS)
    for f in frames:
        enc.add(f)
    enc.close()


def write_v21(root: Path, eps: list[Episode]) -> None:
    keys = KEYS[:1]
    info = {
        "codebase_version": "v2.1",
        "robot_type": "tiago_dual",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(eps),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features(keys),
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e.index, "tasks": [TASKS[e.task_index]], "length": len(e.state)})
            + "\n"
            for e in eps
        )
    )
    (root / "meta/tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    )
    table = data_table(eps)
    (root / "data/chunk-000").mkdir(parents=True)
    for e in eps:
        rows = table.filter(pa.compute.equal(table.column("episode_index"), e.index))
        pq.write_table(rows, root / f"data/chunk-000/episode_{e.index:06d}.parquet")
        for key in keys:
            encode(root / f"videos/chunk-000/{key}/episode_{e.index:06d}.mp4", e.frames[key])


def write_v30(root: Path, eps: list[Episode]) -> None:
    info = {
        "codebase_version": "v3.0",
        "robot_type": "tiago_dual",
        "fps": FPS,
        "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(KEYS),
    }
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(data_table(eps), root / "data/chunk-000/file-000.parquet")
    for key in KEYS:
        encode(root / f"videos/{key}/chunk-000/file-000.mp4", np.concatenate([e.frames[key] for e in eps]))
    start = np.concatenate([[0], np.cumsum([len(e.state) for e in eps])])
    meta: dict[str, Any] = {
        "episode_index": [e.index for e in eps],
        "tasks": [[TASKS[e.task_index]] for e in eps],
        "length": [len(e.state) for e in eps],
        "data/chunk_index": [0] * len(eps),
        "data/file_index": [0] * len(eps),
        "dataset_from_index": start[:-1].tolist(),
        "dataset_to_index": start[1:].tolist(),
    }
    for key in KEYS:
        meta[f"videos/{key}/chunk_index"] = [0] * len(eps)
        meta[f"videos/{key}/file_index"] = [0] * len(eps)
        meta[f"videos/{key}/from_timestamp"] = (start[:-1] / FPS).tolist()
        meta[f"videos/{key}/to_timestamp"] = (start[1:] / FPS).tolist()
    pq.write_table(pa.table(meta), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}), root / "meta/tasks.parquet")


def annotations(
    keys: tuple[str, ...], n: int, masks: Any = None, depth_dir: str | None = None
) -> dict[str, Any]:
    cams = {}
    for key in keys:
        name = "head" if key.endswith("head") else "right_wrist"
        frame = "xtion_rgb_optical_frame" if name == "head" else "wrist_right_ft_tool_link"
        cams[key] = {
            "name": name,
            "intrinsics": {"fx": 50.0, "fy": 50.0, "cx": W / 2, "cy": H / 2},
            "mount": {"frame": frame},
        }
    if depth_dir:
        cams[keys[0]]["depth_dir"] = depth_dir
    joints: dict[str, Any] = {"torso_lift_joint": "torso"}
    for j in range(7):
        joints[f"arm_right_{j + 1}_joint"] = {"name": f"r_arm_{j}"}
    joints["arm_right_4_joint"] = {"name": "r_arm_3", "scale": math.pi / 180}
    base = {"feature": "observation.base_pose"}
    return {
        "robot_id": "tiago_dual",
        "state": {
            "joints": joints,
            "fixed_joints": {"head_2_joint": -0.5},
            "base": {
                "kind": "pose",
                **{k: {"name": v, **base} for k, v in zip(("x", "y", "yaw"), BASE_NAMES, strict=True)},
            },
            "grippers": {"right": {"name": "r_grip", "open": 0.04, "closed": 0.0}},
        },
        "cameras": cams,
        "head_camera": "head",
        "objects": [{"name": "cup"}],
        "segments": [
            {"kind": "navigation", "start": 0, "end": 8},
            {"kind": "contact", "start": 8, "end": n, "arms": ["right"], "object": "cup"},
        ],
        "masks": {"head": {"cup": masks}} if masks is not None else {},
    }


def rle_doc(n: int) -> dict[str, Any]:
    masks = object_masks(n, H, W)
    return {"size": [H, W], "frames": {str(i): rle_encode(masks[i]) for i in range(8, n)}}


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    return make_episodes()


@pytest.fixture(scope="module")
def v21(episodes: list[Episode], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("v21") / "dataset"
    write_v21(root, episodes)
    return root


@pytest.fixture(scope="module")
def v30(episodes: list[Episode], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("v30") / "dataset"
    write_v30(root, episodes)
    return root


def write_json(path: Path, doc: dict[str, Any]) -> Path:
    path.write_text(json.dumps(doc))
    return path


def check_states(bundle: Path, ep: Episode) -> None:
    robot = load_robot("tiago_dual")
    with open_bundle(bundle) as b:
        st = b.states
        assert st.joint_names == list(robot.joint_names) and st.n_frames == len(ep.state)
        j = st.joint_names.index
        np.testing.assert_array_equal(st.joints[:, j("torso_lift_joint")], ep.state[:, 0].astype(np.float64))
        for k in (0, 1, 2, 4, 5, 6):
            np.testing.assert_array_equal(st.joints[:, j(f"arm_right_{k + 1}_joint")], ep.state[:, 1 + k])
        np.testing.assert_allclose(
            st.joints[:, j("arm_right_4_joint")], np.radians(ep.state[:, 4].astype(np.float64)), rtol=1e-12
        )
        np.testing.assert_array_equal(st.joints[:, j("head_2_joint")], -0.5)
        neutral = robot.neutral_joints()
        np.testing.assert_array_equal(st.joints[:, j("arm_left_3_joint")], neutral[j("arm_left_3_joint")])
        np.testing.assert_array_equal(st.base, ep.base.astype(np.float64))
        np.testing.assert_allclose(st.grippers["right"], (ep.state[:, 8] - 0.04) / -0.04, atol=1e-7)
        np.testing.assert_allclose(st.timestamps, np.arange(len(ep.state)) / FPS, atol=1e-6)


def check_frames(bundle: Path, camera: str, ep: Episode, key: str, other: Episode) -> None:
    with open_bundle(bundle) as b:
        frames = list(b.iter_rgb(camera))
    assert len(frames) == len(ep.state)
    for i, frame in enumerate(frames):
        mae = np.abs(frame.astype(np.int16) - ep.frames[key][i]).mean()
        assert mae < MAE_BOUND, (camera, i, mae)
    wrong = np.abs(frames[0].astype(np.int16) - other.frames[key][0]).mean()
    assert wrong > 3 * MAE_BOUND  # the frames really are this episode's


def test_v21_episode_with_depth_and_mask_file(v21: Path, episodes: list[Episode], tmp_path: Path) -> None:
    ep = episodes[1]
    n = len(ep.state)
    depth = np.random.default_rng(1).integers(200, 5000, size=(n, H, W), dtype=np.uint16)
    (tmp_path / "depth_head").mkdir()
    for i in range(n):
        write_png(tmp_path / "depth_head" / schema.frame_file_name(i), depth[i])
    write_json(tmp_path / "cup_head.rle.json", rle_doc(n))
    ann = write_json(
        tmp_path / "annotations.json", annotations(KEYS[:1], n, "cup_head.rle.json", "depth_head")
    )
    out = tmp_path / "bundle"
    assert import_lerobot(v21, ann, out, episode_index=1) == []
    assert validate_bundle(out, full=True) == []
    check_states(out, ep)
    check_frames(out, "head", ep, KEYS[0], episodes[0])
    with open_bundle(out) as b:
        m = b.manifest
        assert m.task_instruction == TASKS[1] and m.fps == FPS and m.n_frames == n
        assert m.arms == ["right"] and list(m.cameras) == ["head"]
        assert m.cameras["head"].depth and m.cameras["head"].mask_format == "rle"
        assert m.source["lerobot_codebase_version"] == "v2.1" and m.source["lerobot_episode_index"] == "1"
        for i in (0, 7, n - 1):
            np.testing.assert_array_equal(b.depth_mm("head", i), depth[i])
        masks = object_masks(n, H, W)
        for i in range(n):
            got = b.mask("head", "cup", i)
            if i < 8:
                assert got is None
            else:
                np.testing.assert_array_equal(got, masks[i])


def test_v30_middle_episode_of_shared_files(v30: Path, episodes: list[Episode], tmp_path: Path) -> None:
    ep = episodes[1]
    n = len(ep.state)
    doc = annotations(KEYS, n, rle_doc(n))
    doc["task_instruction"] = "carry the cup to the sink"
    ann = write_json(tmp_path / "annotations.json", doc)
    out = tmp_path / "bundle"
    assert import_lerobot(v30, ann, out, episode_index=1) == []
    check_states(out, ep)
    check_frames(out, "head", ep, KEYS[0], episodes[0])
    check_frames(out, "right_wrist", ep, KEYS[1], episodes[2])
    with open_bundle(out) as b:
        m = b.manifest
        assert m.task_instruction == "carry the cup to the sink"
        assert sorted(m.cameras) == ["head", "right_wrist"]
        assert not m.cameras["head"].depth and not m.cameras["right_wrist"].depth
        assert m.source["lerobot_codebase_version"] == "v3.0"
    assert not (out / "cameras/head/depth").exists()


@pytest.mark.parametrize("episode", [0, 2])
def test_v30_first_and_last_episode(v30: Path, episodes: list[Episode], tmp_path: Path, episode: int) -> None:
    ep = episodes[episode]
    n = len(ep.state)
    ann = write_json(tmp_path / "a.json", annotations(KEYS[:1], n, rle_doc(n)))
    assert import_lerobot(v30, ann, tmp_path / "b", episode_index=episode) == []
    check_states(tmp_path / "b", ep)
    check_frames(tmp_path / "b", "head", ep, KEYS[0], episodes[1])
    with open_bundle(tmp_path / "b") as b:
        assert b.manifest.task_instruction == TASKS[ep.task_index]


def test_v30_task_falls_back_to_tasks_parquet(v30: Path, episodes: list[Episode], tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write_v30(root, episodes)
    meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").drop_columns(["tasks"])
    pq.write_table(meta, root / "meta/episodes/chunk-000/file-000.parquet")
    n = len(episodes[1].state)
    ann = write_json(tmp_path / "a.json", annotations(KEYS[:1], n, rle_doc(n)))
    assert import_lerobot(root, ann, tmp_path / "b", episode_index=1) == []
    with open_bundle(tmp_path / "b") as b:
        assert b.manifest.task_instruction == TASKS[1]


# ---- problems --------------------------------------------------------------------------------


def test_annotation_problems_are_located_and_nothing_is_written(v30: Path, tmp_path: Path) -> None:
    doc = annotations(KEYS[:1], 20, rle_doc(20))
    doc["state"]["joints"]["arm_right_1_joint"] = {"name": "r_arm_99"}
    doc["state"]["joints"]["wing_joint"] = "torso"
    doc["cameras"]["observation.images.nope"] = doc["cameras"][KEYS[0]] | {"name": "nope"}
    ann = write_json(tmp_path / "annotations.json", doc)
    problems = import_lerobot(v30, ann, tmp_path / "b", episode_index=1)
    where = {p.where: p for p in problems}
    assert (
        "'r_arm_99' is not among the names"
        in where["annotations.json:state.joints.arm_right_1_joint"].problem
    )
    assert "not an actuated joint" in where["annotations.json:state.joints.wing_joint"].problem
    assert "is not a video feature" in where["annotations.json:cameras.observation.images.nope"].problem
    assert not (tmp_path / "b").exists()


def test_annotation_schema_errors(v30: Path, tmp_path: Path) -> None:
    doc = annotations(KEYS[:1], 20)
    del doc["robot_id"]
    doc["segments"][1]["end"] = 3
    problems = import_lerobot(v30, write_json(tmp_path / "ann.json", doc), tmp_path / "b", 1)
    assert {p.where for p in problems} >= {"ann.json:robot_id", "ann.json:segments[1]"}
    (tmp_path / "bad.json").write_text("{")
    assert "not valid JSON" in import_lerobot(v30, tmp_path / "bad.json", tmp_path / "b")[0].problem
    doc = annotations(KEYS[:1], 20)
    doc["robot_id"] = "r2d2"
    assert (
        import_lerobot(v30, write_json(tmp_path / "a.json", doc), tmp_path / "b")[0].where
        == "a.json:robot_id"
    )


def test_dataset_problems(v30: Path, tmp_path: Path) -> None:
    ann = write_json(tmp_path / "a.json", annotations(KEYS[:1], 20))
    assert import_lerobot(tmp_path / "nothing", ann, tmp_path / "b")[0].where == "meta/info.json"
    assert import_lerobot(v30, ann, tmp_path / "b", episode_index=7)[0].problem == "no episode 7"
    bad = tmp_path / "old"
    (bad / "meta").mkdir(parents=True)
    (bad / "meta/info.json").write_text(json.dumps({"codebase_version": "v1.6", "fps": 10}))
    assert import_lerobot(bad, ann, tmp_path / "b")[0].where == "meta/info.json:codebase_version"
    assert not (tmp_path / "b").exists()


def test_wrong_units_are_caught_by_the_validator(v21: Path, episodes: list[Episode], tmp_path: Path) -> None:
    doc = annotations(KEYS[:1], 20, rle_doc(20))
    doc["state"]["joints"]["arm_right_4_joint"] = {"name": "r_arm_3"}  # degrees taken as radians
    problems = import_lerobot(v21, write_json(tmp_path / "a.json", doc), tmp_path / "b", episode_index=1)
    bad_rows = np.flatnonzero(
        np.abs(episodes[1].state[:, 4]) > 2.3562
    )  # arm_right_4_joint limits [-0.39, 2.36]
    assert bad_rows.size
    assert problems[0].where == f"states.parquet:row {bad_rows[0]} column arm_right_4_joint"
    assert (tmp_path / "b" / schema.MANIFEST).is_file()  # kept for inspection


def test_missing_masks_for_contact_segment_are_reported(v30: Path, tmp_path: Path) -> None:
    ann = write_json(tmp_path / "a.json", annotations(KEYS[:1], 20))
    problems = import_lerobot(v30, ann, tmp_path / "b", episode_index=1)
    assert [p.where for p in problems] == ["cameras/head/masks/cup/000008.png"]


def test_integrate_base_velocity() -> None:
    t = np.arange(5) * 0.5
    v = np.tile([1.0, 0.0, 0.0], (5, 1))
    np.testing.assert_allclose(integrate_base_velocity(v, t)[:, 0], t)
    v = np.tile([0.0, 0.0, 0.2], (5, 1))
    np.testing.assert_allclose(integrate_base_velocity(v, t)[:, 2], 0.2 * t)
    v = np.array([[0.0, 0.0, math.pi], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    pose = integrate_base_velocity(v, np.array([0.0, 0.5, 1.5]))
    np.testing.assert_allclose(pose[2], [0.0, 1.0, math.pi / 2], atol=1e-12)  # turned left, then drove
