"""Writer -> reader round trips: states exact, RGB through H.264 within a bound, depth and masks exact."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from bundle_factory import FactoryBundle, make_bundle, make_manifest, make_states, smooth_rgb
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.demo import schema
from services.demo.masks import rle_decode, rle_encode
from services.demo.media import VideoEncoder, VideoReader, iter_video
from services.demo.problems import BundleError
from services.demo.reader import bundle_info, open_bundle
from services.demo.states import StatesError, StatesTable
from services.demo.validate import validate_bundle
from services.demo.writer import BundleWriteError, BundleWriter

H264_MAE_BOUND = 8.0  # mean absolute error (0..255) of tiny 32x24 frames through yuv420p H.264 at crf 18


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(tmp_path_factory.mktemp("roundtrip") / "bundle")


@pytest.fixture(scope="module")
def written_rle_frames(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(
        tmp_path_factory.mktemp("roundtrip_rle") / "bundle", head_rgb="frames", head_masks="rle"
    )


def test_states_arrow_and_parquet_round_trip(tmp_path: Path) -> None:
    states = make_states(make_manifest())
    table = states.to_arrow()
    assert table.column_names[:5] == list(schema.STATE_COLUMNS)
    assert table.column_names[-2:] == ["gripper.right", "gripper.left"]
    assert table.column("frame_index").to_pylist() == list(range(12))
    back = StatesTable.from_arrow(table)
    assert back.joint_names == states.joint_names
    np.testing.assert_array_equal(back.joints, states.joints)
    np.testing.assert_array_equal(back.base, states.base)
    np.testing.assert_array_equal(back.timestamps, states.timestamps)
    states.write_parquet(tmp_path / "s.parquet")
    again = StatesTable.read_parquet(tmp_path / "s.parquet", states.joint_names, ["left", "right"])
    assert again.arms == ["left", "right"]
    np.testing.assert_array_equal(again.grippers["right"], states.grippers["right"])
    np.testing.assert_array_equal(again.joints, states.joints)


def test_states_shape_errors() -> None:
    with pytest.raises(StatesError, match="joints must have shape"):
        StatesTable(["a", "b"], np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 1)))
    with pytest.raises(StatesError, match="base must have shape"):
        StatesTable(["a"], np.arange(3.0), np.zeros((3, 2)), np.zeros((3, 1)))
    table = (
        StatesTable(["a"], np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 1))).to_arrow().drop_columns(["a"])
    )
    with pytest.raises(StatesError, match="missing column"):
        StatesTable.from_arrow(table, ["a"], [])


def test_written_bundle_is_valid_and_states_are_exact(written: FactoryBundle) -> None:
    assert validate_bundle(written.path, full=True) == []
    with open_bundle(written.path) as b:
        assert b.manifest == written.manifest
        assert b.states.joint_names == written.states.joint_names
        np.testing.assert_array_equal(b.states.joints, written.states.joints)
        np.testing.assert_array_equal(b.states.base, written.states.base)
        np.testing.assert_array_equal(b.states.timestamps, written.states.timestamps)
        for arm in ("right", "left"):
            np.testing.assert_array_equal(b.states.grippers[arm], written.states.grippers[arm])


def test_manifest_is_written_last_and_no_partial_dirs_remain(written: FactoryBundle) -> None:
    siblings = [p.name for p in written.path.parent.iterdir()]
    assert siblings == ["bundle"]
    files = sorted(written.path.rglob("*"), key=lambda p: p.stat().st_mtime_ns)
    assert files[-1].name in (schema.MANIFEST, "bundle")  # nothing written after the manifest


def test_video_rgb_within_bound_and_png_rgb_exact(written: FactoryBundle) -> None:
    with open_bundle(written.path) as b:
        sequential = list(b.iter_rgb("head"))
        assert len(sequential) == written.manifest.n_frames
        for i, frame in enumerate(sequential):
            assert frame.shape == (24, 32, 3) and frame.dtype == np.uint8
            mae = np.abs(frame.astype(np.int16) - written.rgb["head"][i]).mean()
            assert mae < H264_MAE_BOUND, (i, mae)
        for i in (11, 0, 5, 4, 11, 3):  # random access, including backwards jumps
            np.testing.assert_array_equal(b.rgb("head", i), sequential[i])
        for i in range(written.manifest.n_frames):
            np.testing.assert_array_equal(b.rgb("right_wrist", i), written.rgb["right_wrist"][i])
        assert [f.shape for f in b.iter_rgb("right_wrist")] == [(24, 32, 3)] * 12


def test_depth_exact_and_metres_with_nan(written: FactoryBundle) -> None:
    with open_bundle(written.path) as b:
        for cam in ("head", "right_wrist"):
            for i in (0, 7, 11):
                mm = b.depth_mm(cam, i)
                assert mm.dtype == np.uint16
                np.testing.assert_array_equal(mm, written.depth_mm[cam][i])
                m = b.depth_m(cam, i)
                assert m.dtype == np.float32
                assert np.isnan(m[:2, :3]).all()
                np.testing.assert_allclose(m[2:], written.depth_mm[cam][i][2:] / 1000.0, rtol=1e-6)


@pytest.mark.parametrize("which", ["png", "rle"])
def test_masks_exact(which: str, written: FactoryBundle, written_rle_frames: FactoryBundle) -> None:
    fb = written if which == "png" else written_rle_frames
    with open_bundle(fb.path) as b:
        for cam in ("head", "right_wrist"):
            for i in range(12):
                expected = fb.masks[(cam, "bottle")].get(i)
                got = b.mask(cam, "bottle", i)
                assert b.has_mask(cam, "bottle", i) == (expected is not None)
                if expected is None:
                    assert got is None
                else:
                    assert got is not None and got.dtype == np.bool_
                    np.testing.assert_array_equal(got, expected)
            assert b.mask(cam, "table", 8) is None


def test_frames_mode_bundle_is_valid_and_exact(written_rle_frames: FactoryBundle) -> None:
    fb = written_rle_frames
    assert validate_bundle(fb.path, full=True) == []
    rle = json.loads((fb.path / schema.mask_rle_path("head", "bottle")).read_text())
    assert rle["size"] == [24, 32] and sorted(rle["frames"], key=int) == [str(i) for i in range(6, 12)]
    with open_bundle(fb.path) as b:
        np.testing.assert_array_equal(b.rgb("head", 9), fb.rgb["head"][9])


def test_bundle_info(written: FactoryBundle) -> None:
    info = bundle_info(written.path)
    assert info["robot"] == "tiago_dual"
    assert info["n_frames"] == 12 and info["fps"] == 10.0 and info["duration_s"] == pytest.approx(1.2)
    assert info["cameras"]["head"]["resolution"] == [32, 24]
    assert info["cameras"]["right_wrist"]["rgb"] == "frames"
    assert info["objects"] == ["bottle", "table"]
    assert [s["kind"] for s in info["segments"]] == ["navigation", "contact"]
    total = sum(p.stat().st_size for p in written.path.rglob("*") if p.is_file())
    assert info["size_bytes"] == total > 0
    json.dumps(info)


def test_open_bundle_raises_typed_errors(tmp_path: Path, written: FactoryBundle) -> None:
    with pytest.raises(BundleError) as e:
        open_bundle(tmp_path / "nope")
    assert e.value.problems[0].problem == "not a directory"
    bad = tmp_path / "bad"
    shutil.copytree(written.path, bad)
    (bad / schema.STATES).write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(BundleError) as e:
        open_bundle(bad)
    assert e.value.problems[0].where == "states.parquet"
    (bad / schema.MANIFEST).write_text("{")
    with pytest.raises(BundleError) as e:
        open_bundle(bad)
    assert "not valid JSON" in e.value.problems[0].problem
    shutil.rmtree(bad)
    shutil.copytree(written.path, bad)
    (bad / schema.depth_frame_path("head", 3)).write_bytes(b"garbage")
    with open_bundle(bad) as b, pytest.raises(BundleError) as e:
        b.depth_mm("head", 3)
    assert e.value.problems[0].where == "cameras/head/depth/000003.png"
    with open_bundle(bad) as b, pytest.raises(BundleError):
        b.rgb("head", 12)


def test_writer_aborts_on_exception_and_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "b"
    manifest = make_manifest()
    with pytest.raises(RuntimeError), BundleWriter(out, manifest) as w:
        w.write_rgb("head", 0, np.zeros((24, 32, 3), np.uint8))
        raise RuntimeError("recorder crashed")
    assert list(tmp_path.iterdir()) == []


def test_writer_refuses_incomplete_bundles(tmp_path: Path) -> None:
    manifest = make_manifest()
    w = BundleWriter(tmp_path / "b", manifest)
    w.write_states(make_states(manifest))
    with pytest.raises(BundleWriteError, match="missing camera head: 12 of 12 rgb frames"):
        w.close()
    assert list(tmp_path.iterdir()) == []


def test_writer_input_checks(tmp_path: Path) -> None:
    manifest = make_manifest()
    w = BundleWriter(tmp_path / "b", manifest)
    with pytest.raises(BundleWriteError, match="in order"):
        w.write_rgb("head", 1, np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(BundleWriteError, match="uint16"):
        w.write_depth("head", 0, np.zeros((24, 32), np.float32))  # type: ignore[arg-type]
    with pytest.raises(BundleWriteError, match="unknown camera"):
        w.write_rgb("tail", 0, np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(BundleWriteError, match="unknown object"):
        w.write_mask("head", "cat", 0, np.zeros((24, 32), bool))
    with pytest.raises(BundleWriteError, match="outside"):
        w.write_depth("head", 12, np.zeros((24, 32), np.uint16))
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_writer_puts_states_in_manifest_order(tmp_path: Path) -> None:
    fb = make_bundle(tmp_path / "a")
    shuffled = StatesTable(
        joint_names=fb.states.joint_names[::-1],
        timestamps=fb.states.timestamps,
        base=fb.states.base,
        joints=fb.states.joints[:, ::-1],
        grippers=dict(reversed(list(fb.states.grippers.items()))),
    )
    manifest = fb.manifest
    with BundleWriter(tmp_path / "b", manifest) as w:
        for cam in manifest.cameras:
            for i in range(12):
                w.write_rgb(cam, i, fb.rgb[cam][i])
                w.write_depth(cam, i, fb.depth_mm[cam][i])
        w.write_states(shuffled)
    table = pq.read_table(tmp_path / "b" / schema.STATES)
    assert table.column_names[5:] == [*manifest.joint_names, "gripper.right", "gripper.left"]
    with open_bundle(tmp_path / "b") as b:
        np.testing.assert_array_equal(b.states.joints, fb.states.joints)
        np.testing.assert_array_equal(b.states.grippers["left"], fb.states.grippers["left"])
    w2 = BundleWriter(tmp_path / "c", manifest)
    with pytest.raises(BundleWriteError, match="must be manifest.joint_names"):
        w2.write_states(StatesTable(["a"], np.arange(12.0), np.zeros((12, 3)), np.zeros((12, 1))))
    w2.abort()


def test_writer_overwrite_rules(tmp_path: Path) -> None:
    out = tmp_path / "b"
    first = make_bundle(out)
    with pytest.raises(FileExistsError):
        BundleWriter(out, first.manifest)
    with pytest.raises(FileExistsError):
        make_bundle(out)
    (tmp_path / "empty").mkdir()
    make_bundle(tmp_path / "empty")  # an empty folder may be written into
    assert validate_bundle(tmp_path / "empty") == []
    manifest = first.manifest.model_copy(update={"task_instruction": "replaced"})
    with BundleWriter(out, manifest, overwrite=True) as w:
        for cam in manifest.cameras:
            for i in range(12):
                w.write_rgb(cam, i, first.rgb[cam][i])
                w.write_depth(cam, i, first.depth_mm[cam][i])
        w.write_states(first.states)
    assert bundle_info(out)["task"] == "replaced"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "empty"]


def test_video_reader_seeks_far_and_backwards(tmp_path: Path) -> None:
    path = tmp_path / "long.mp4"
    frames = smooth_rgb(150, 16, 16, seed=3)
    enc = VideoEncoder(path, 16, 16, fps=30.0)
    for f in frames:
        enc.add(f)
    enc.close()
    decoded = list(iter_video(path))
    assert len(decoded) == 150
    reader = VideoReader(path, fps=30.0)
    for i in (140, 10, 75, 76, 149, 0, 100):
        np.testing.assert_array_equal(reader.frame(i), decoded[i])
    reader.close()


def test_parquet_written_with_expected_types(written: FactoryBundle) -> None:
    table = pq.read_table(written.path / schema.STATES)
    assert str(table.schema.field("frame_index").type) == "int64"
    assert all(str(table.schema.field(c).type) == "double" for c in table.column_names[1:])


@settings(max_examples=60, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 9), st.integers(1, 9))))
def test_rle_round_trip(mask: np.ndarray) -> None:
    counts = rle_encode(mask)
    assert sum(counts) == mask.size
    assert counts[0] == 0 if mask.flat[0] else counts[0] > 0
    np.testing.assert_array_equal(rle_decode(counts, *mask.shape), mask)


def test_rle_known_values() -> None:
    mask = np.array([[1, 1, 0], [0, 1, 1]], dtype=bool)
    assert rle_encode(mask) == [0, 2, 2, 2]
    assert rle_encode(np.zeros((2, 2), bool)) == [4]
    with pytest.raises(ValueError):
        rle_decode([1, 2], 2, 2)
