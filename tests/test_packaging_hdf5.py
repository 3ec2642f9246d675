"""robomimic-style HDF5 writer: the LeRobot tests' synthetic trajectories and real small videos in, the file
opened with h5py the way robomimic opens it and checked against the inputs; then the package stage's
``hdf5`` format on a real local storage holding a plan, render chunks and a source task."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import av
import h5py
import numpy as np
import pytest
from bundle_factory import smooth_rgb
from test_packaging_lerobot import CAMERAS, FPS, LENGTHS, TASKS, H, Inputs, W, make_features, make_inputs

from services.demo.media import iter_video
from services.packaging.dataset import create_writer
from services.packaging.episodes import Episode, episode_from_trajectory, json_metadata
from services.packaging.features import PackagingError, camera_key
from services.packaging.hdf5 import HDF5_FILE, Hdf5Writer, obs_key
from services.planning.source_task import SourceTask
from services.planning.trajectory import Trajectory, TrajectorySegment
from services.rendering.video import CameraVideoWriter
from services.spec import TaskSpec
from shared.storage import LocalStorage
from workers.stages.base import ShardContext, artifact_key
from workers.stages.package import PackageStage

OBS = {"state", "head_image", "right_wrist_image", "head_depth"}


def open_like_robomimic(path: Path) -> h5py.File:
    """robomimic's ``SequenceDataset.hdf5_file`` open call."""
    return h5py.File(path, "r", swmr=True, libver="latest", rdcc_nbytes=1e10)


def robomimic_demos(f: h5py.File, filter_key: str | None = None) -> list[str]:
    """robomimic's ``SequenceDataset.load_demo_info`` demo list: a filter key's names, else every group
    under ``data``, sorted by the number after ``demo_``."""
    if filter_key is not None:
        demos = [elem.decode("utf-8") for elem in np.array(f[f"mask/{filter_key}"][:])]
    else:
        demos = list(f["data"].keys())
    return [demos[i] for i in np.argsort([int(d[5:]) for d in demos])]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    return make_inputs(tmp_path_factory.mktemp("inputs"))


@pytest.fixture(scope="module")
def hdf5_root(tmp_path_factory: pytest.TempPathFactory, inputs: Inputs) -> Path:
    root = tmp_path_factory.mktemp("hdf5") / "ds"
    with create_writer(root, make_features(inputs.trajectories[0]), "tiago_dual", "hdf5") as w:
        assert isinstance(w, Hdf5Writer)
        for i, ep in enumerate(inputs.episodes):
            assert w.add_episode(ep) == i
    return root


def test_layout_and_attributes(hdf5_root: Path, inputs: Inputs) -> None:
    assert sorted(p.name for p in hdf5_root.iterdir()) == [HDF5_FILE]
    assert sorted(p.name for p in hdf5_root.parent.iterdir()) == ["ds"]  # no staging folder left
    with open_like_robomimic(hdf5_root / HDF5_FILE) as f:
        assert sorted(f) == ["data", "mask"]
        data = f["data"]
        demos = [f"demo_{i}" for i in range(len(LENGTHS))]
        assert robomimic_demos(f) == demos and robomimic_demos(f, "train") == demos
        assert sorted(f["mask"]) == ["train"]
        assert int(data.attrs["total"]) == sum(LENGTHS)
        assert data.attrs["fps"] == FPS and data.attrs["robot_type"] == "tiago_dual"
        assert json.loads(data.attrs["state_names"]) == inputs.episodes[0].state_names
        assert json.loads(data.attrs["action_names"]) == inputs.episodes[0].action_names
        assert json.loads(data.attrs["tasks"]) == ["pick up the can", "put the can in the bin"]
        assert json.loads(data.attrs["obs_keys"]) == {
            "observation.state": "state",
            "observation.images.head": "head_image",
            "observation.images.right_wrist": "right_wrist_image",
            "observation.depth.head": "head_depth",
        }
        env = json.loads(data.attrs["env_args"])
        assert env["env_name"] == "wanda/tiago_dual" and env["type"] is None
        assert env["env_kwargs"]["fps"] == FPS
        assert env["env_kwargs"]["obs_shapes"] == {
            "state": [8],
            "head_image": [H, W, 3],
            "right_wrist_image": [H, W, 3],
            "head_depth": [H, W, 1],
        }
        # robomimic's get_shape_metadata_from_dataset reads the first demo's shapes
        first = data[list(data.keys())[0]]
        assert first["actions"].shape[1] == 8
        for e, n in enumerate(LENGTHS):
            demo = data[f"demo_{e}"]
            assert int(demo.attrs["num_samples"]) == n
            assert sorted(demo) == ["actions", "dones", "obs", "rewards"]
            assert set(demo["obs"]) == OBS
            assert demo["actions"].shape == (n, 8) and demo["actions"].dtype == np.float32
            assert demo["obs/state"].shape == (n, 8) and demo["obs/state"].dtype == np.float32
            for cam in CAMERAS:
                image = demo[f"obs/{cam}_image"]
                assert image.shape == (n, H, W, 3) and image.dtype == np.uint8
                assert image.chunks == (1, H, W, 3) and image.compression == "gzip"
                assert image.compression_opts == 4
            depth = demo["obs/head_depth"]
            assert depth.shape == (n, H, W, 1) and depth.dtype == np.uint16 and depth.attrs["unit"] == "mm"
            assert depth.chunks == (1, H, W, 1) and depth.compression == "gzip"
            assert demo["rewards"].shape == (n,) and demo["dones"].shape == (n,)


def test_values_equal_the_episodes(hdf5_root: Path, inputs: Inputs) -> None:
    with h5py.File(hdf5_root / HDF5_FILE, "r") as f:
        for e, (n, ep) in enumerate(zip(LENGTHS, inputs.episodes, strict=True)):
            demo = f[f"data/demo_{e}"]
            np.testing.assert_array_equal(demo["actions"][()], ep.action)
            np.testing.assert_array_equal(demo["obs/state"][()], ep.state)
            for cam in CAMERAS:
                # every frame of the camera video, decoded with PyAV, byte for byte
                np.testing.assert_array_equal(demo[f"obs/{cam}_image"][()], inputs.rgb[e][camera_key(cam)])
            np.testing.assert_array_equal(demo["obs/head_depth"][()][..., 0], inputs.depth[e])
            # robomimic reads one frame at a time from the per-frame chunks
            np.testing.assert_array_equal(
                demo["obs/head_image"][n // 2], inputs.rgb[e][camera_key("head")][n // 2]
            )
            np.testing.assert_array_equal(demo["rewards"][()], np.zeros(n))
            np.testing.assert_array_equal(demo["dones"][()], np.r_[np.zeros(n - 1), 1])


def test_metadata_round_trip_and_filter(hdf5_root: Path, inputs: Inputs) -> None:
    with h5py.File(hdf5_root / HDF5_FILE, "r") as f:
        metas = []
        for e, ep in enumerate(inputs.episodes):
            demo = f[f"data/demo_{e}"]
            assert json.loads(demo.attrs["ep_meta"]) == {"lang": TASKS[e]}
            meta = json.loads(demo.attrs["metadata"])
            assert meta == json_metadata(ep.metadata)
            assert meta["world"] == f"sim_layout/{e}" and meta["seed"] == 100 + e
            assert meta["expansion_seed"] == 1000 + e and meta["source_demo"] == "demo-7"
            assert meta["placement"] == {"0": np.eye(4).tolist()}
            assert [s["kind"] for s in meta["segments"]] == ["navigation", "contact"]
            metas.append(meta)
        cse = [f"demo_{e}" for e, m in enumerate(metas) if m["expansion"] == "cse"]
        assert cse == ["demo_1"]


def _corrupt_middle_packet(src: Path, out: Path) -> None:
    """``src`` with the payload of its middle video packet flipped: demuxing still counts every packet
    (the episode checks pass), decoding that packet fails."""
    with av.open(str(src)) as c:
        packets = [(p.pos, p.size) for p in c.demux(c.streams.video[0]) if p.size]
    pos, size = packets[len(packets) // 2]
    data = bytearray(src.read_bytes())
    for i in range(pos + 4, pos + size):
        data[i] ^= 0xFF
    out.write_bytes(bytes(data))


def test_writer_is_atomic(tmp_path: Path, inputs: Inputs) -> None:
    root = tmp_path / "out" / "ds"
    features = make_features(inputs.trajectories[0])
    # an exception after an episode was written: nothing left, not even the staging folder
    with pytest.raises(RuntimeError, match="boom"), Hdf5Writer.create(root, features, "tiago_dual") as w:
        w.add_episode(inputs.episodes[0])
        raise RuntimeError("boom")
    assert list((tmp_path / "out").iterdir()) == []
    # a video that fails while its frames are decoded into the file (an exception in add_episode)
    ep = inputs.episodes[1]
    bad_video = tmp_path / "bad_head.mp4"
    _corrupt_middle_packet(ep.videos[camera_key("head")], bad_video)
    bad = Episode(**{**ep.__dict__, "videos": {**ep.videos, camera_key("head"): bad_video}})
    with pytest.raises(PackagingError, match="head"), Hdf5Writer.create(root, features, "tiago_dual") as w:
        w.add_episode(inputs.episodes[0])
        w.add_episode(bad)
    assert list((tmp_path / "out").iterdir()) == []
    w2 = Hdf5Writer.create(root, features, "tiago_dual")
    with pytest.raises(PackagingError, match="head"):
        w2.add_episode(bad)
    with pytest.raises(PackagingError, match="broken"):
        w2.finalize()
    w2.abort()
    assert list((tmp_path / "out").iterdir()) == []
    # a rejected episode leaves the writer usable; finalize without episodes is refused
    w3 = Hdf5Writer.create(root, features, "tiago_dual")
    with pytest.raises(PackagingError, match="no episodes"):
        w3.finalize()
    with pytest.raises(PackagingError, match="5 columns"):
        w3.add_episode(Episode(**{**ep.__dict__, "state": ep.state[:, :5]}))
    assert not root.exists()
    assert w3.add_episode(inputs.episodes[2]) == 0
    assert w3.finalize() == root and w3.path == root / HDF5_FILE
    with h5py.File(root / HDF5_FILE, "r") as f:
        assert list(f["data"]) == ["demo_0"] and int(f["data"].attrs["total"]) == LENGTHS[2]
    # an existing dataset is kept unless overwrite=True, which replaces it whole
    with pytest.raises(PackagingError, match="exists"):
        Hdf5Writer.create(root, features, "tiago_dual")
    with Hdf5Writer.create(root, features, "tiago_dual", overwrite=True, compression_level=1) as w4:
        w4.add_episode(inputs.episodes[0])
        w4.add_episode(inputs.episodes[1])
    with h5py.File(root / HDF5_FILE, "r") as f:
        assert int(f["data"].attrs["total"]) == LENGTHS[0] + LENGTHS[1]
        assert f["data/demo_1/obs/head_image"].compression_opts == 1
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ds"]
    with pytest.raises(PackagingError, match="gzip level"):
        Hdf5Writer.create(tmp_path / "other", features, "tiago_dual", compression_level=10)


def test_obs_key_names() -> None:
    assert obs_key("observation.state") == "state"
    assert obs_key("observation.images.left_wrist") == "left_wrist_image"
    assert obs_key("observation.depth.head") == "head_depth"
    with pytest.raises(PackagingError, match="no HDF5 observation"):
        obs_key("action")


# ---- the package stage --------------------------------------------------------------------------------


def _stage_trajectory(n: int) -> Trajectory:
    t = np.arange(n) / FPS
    return Trajectory(
        robot_id="tiago_dual",
        world="sim_layout/3",
        fps=float(FPS),
        seed=77,
        joint_names=["torso_lift_joint", "arm_right_1_joint"],
        base=np.stack([0.2 * t, 0.05 * t, 0.1 * t], axis=1),
        joints=np.stack([0.1 + 0.01 * t, np.sin(t)], axis=1),
        grippers={"right": np.linspace(0.0, 1.0, n)},
        objects={},
        object_contact={},
        cameras={},
        segments=[TrajectorySegment("navigation", 0, n, "nav")],
        feasibility={"accepted": True, "expansion_type": "ose"},
        placement={},
    )


def test_package_stage_writes_and_uploads_the_hdf5_dataset(tmp_path: Path) -> None:
    """The stage's ``hdf5`` format: render chunks joined, the file uploaded under ``<robot>/hdf5/``."""
    job = "job-hdf5"
    storage = LocalStorage(tmp_path / "store")
    n, split = 13, 8  # two render shards of one trajectory: steps [0, 8) and [8, 13)
    traj = _stage_trajectory(n)
    traj_file = traj.save(tmp_path / "traj_0000.npz")
    storage.put_file(artifact_key(job, "plan", 0, traj_file.name), traj_file)
    source = SourceTask("tiago_dual", float(FPS), "pick up the can", traj.joint_names, [], [], {})
    for name, path in source.save(tmp_path / "source").items():
        storage.put_file(artifact_key(job, "reconstruct", 0, name), path)
    frames = smooth_rgb(n, H, W, seed=5)
    chunks: list[np.ndarray] = []
    renders: list[dict[str, Any]] = []
    for position, (start, end) in enumerate([(0, split), (split, n)]):
        chunk = tmp_path / f"render{position}" / "head.mp4"
        chunk.parent.mkdir()
        with CameraVideoWriter(chunk, W, H, FPS) as w:
            w.add_many(frames[start:end])
        storage.put_file(artifact_key(job, "render", position, "head.mp4"), chunk)
        chunks.append(np.stack(list(iter_video(chunk))))
        renders.append(
            {
                "position": position,
                "world": traj.world,
                "robot": "tiago_dual",
                "trajectory": traj_file.name,
                "plan_position": 0,
                "steps": [start, end],
                "cameras": {"head": {"size": [W, H], "video": "head.mp4"}},
                "domain_randomization": {"ambient": 0.4},
            }
        )
    spec = TaskSpec.model_validate(
        {
            "seed": 9,
            "render": {"fps": FPS, "cameras": ["head"]},
            "outputs": {"formats": ["hdf5", "lerobot_v2.1"]},
        }
    )
    ctx = ShardContext(job, "package", 0, spec.model_dump(mode="json"), None, storage, tmp_path / "scratch")
    (tmp_path / "scratch").mkdir()
    result = PackageStage().run(ctx, {"robot": "tiago_dual", "renders": renders})

    assert result["episodes"] == 1 and result["frames"] == n
    assert set(result["formats"]) == {"hdf5", "lerobot_v2.1"}
    hdf5_size = (tmp_path / "store" / ctx.key("tiago_dual/hdf5/dataset.hdf5")).stat().st_size
    assert result["formats"]["hdf5"] == {"files": 1, "bytes": hdf5_size}
    uploaded = {a.name: a.content_type for a in ctx.artifacts if a.name.startswith("tiago_dual/hdf5/")}
    assert uploaded == {"tiago_dual/hdf5/dataset.hdf5": "application/x-hdf5"}
    assert any(a.name == "tiago_dual/lerobot_v2.1/meta/info.json" for a in ctx.artifacts)

    local = tmp_path / "dataset.hdf5"
    storage.get_file(ctx.key("tiago_dual/hdf5/dataset.hdf5"), local)
    expected = episode_from_trajectory(traj, {}, "pick up the can")
    with open_like_robomimic(local) as f:
        assert robomimic_demos(f, "train") == ["demo_0"]
        demo = f["data/demo_0"]
        assert int(demo.attrs["num_samples"]) == n and int(f["data"].attrs["total"]) == n
        assert set(demo["obs"]) == {"state", "head_image"}
        np.testing.assert_array_equal(demo["obs/state"][()], expected.state)
        np.testing.assert_array_equal(demo["actions"][()], expected.action)
        assert json.loads(f["data"].attrs["state_names"]) == expected.state_names
        # the two render chunks joined without re-encoding: their decoded frames, end to end
        np.testing.assert_array_equal(demo["obs/head_image"][()], np.concatenate(chunks))
        assert json.loads(demo.attrs["ep_meta"]) == {"lang": "pick up the can"}
        meta = json.loads(demo.attrs["metadata"])
        assert meta["world"] == "sim_layout/3" and meta["trajectory"] == traj_file.name
        assert (meta["trajectory_seed"], meta["job_seed"], meta["expansion_type"]) == (77, 9, "ose")
        assert meta["source_demo"] is None and meta["domain_randomization"] == {"ambient": 0.4}
