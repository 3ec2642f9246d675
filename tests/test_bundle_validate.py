"""One test per problem class of validate_bundle: corrupt a valid bundle one way, expect that problem."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from bundle_factory import FactoryBundle, edit_manifest, edit_states, make_bundle, smooth_rgb

from services.demo import schema
from services.demo.media import VideoEncoder
from services.demo.validate import Problem, validate_bundle
from services.demo.validate_media import sample_indices

Json = dict[str, Any]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(tmp_path_factory.mktemp("pristine") / "bundle")


@pytest.fixture(scope="module")
def pristine_rle(tmp_path_factory: pytest.TempPathFactory) -> FactoryBundle:
    return make_bundle(tmp_path_factory.mktemp("pristine_rle") / "bundle", head_masks="rle")


@pytest.fixture
def bundle(pristine: FactoryBundle, tmp_path: Path) -> Path:
    path = tmp_path / "bundle"
    shutil.copytree(pristine.path, path)
    return path


def where(problems: list[Problem]) -> list[str]:
    return [p.where for p in problems]


def find(problems: list[Problem], at: str, text: str = "") -> Problem:
    for p in problems:
        if p.where == at and text in p.problem:
            return p
    raise AssertionError(f"no problem at {at!r} containing {text!r}; got:\n" + "\n".join(map(str, problems)))


def write_video(path: Path, n: int, width: int = 32, height: int = 24) -> None:
    enc = VideoEncoder(path, width, height, fps=10.0)
    for f in smooth_rgb(n, height, width):
        enc.add(f)
    enc.close()


# ---- the valid baseline ----------------------------------------------------------


def test_valid_bundle_has_no_problems(bundle: Path) -> None:
    assert validate_bundle(bundle) == []
    assert validate_bundle(bundle, full=True) == []
    assert validate_bundle(bundle, check_media=False) == []


def test_problem_as_dict() -> None:
    p = Problem("manifest.json:fps", "must be positive", "use a larger value")
    assert p.as_dict() == {
        "where": "manifest.json:fps",
        "problem": "must be positive",
        "hint": "use a larger value",
    }


# ---- manifest ----------------------------------------------------------------------


def test_missing_manifest(bundle: Path) -> None:
    (bundle / schema.MANIFEST).unlink()
    problems = validate_bundle(bundle)
    assert where(problems) == ["manifest.json"]
    assert problems[0].problem == "missing"


def test_invalid_json(bundle: Path) -> None:
    (bundle / schema.MANIFEST).write_text('{"robot_id": "tiago_dual",')
    problems = validate_bundle(bundle)
    assert where(problems) == ["manifest.json"]
    assert "not valid JSON" in problems[0].problem


def test_manifest_not_an_object(bundle: Path) -> None:
    (bundle / schema.MANIFEST).write_text("[1, 2]")
    assert "must be a JSON object" in validate_bundle(bundle)[0].problem


def test_schema_errors_have_field_locations(bundle: Path) -> None:
    def edit(m: Json) -> None:
        m["cameras"]["head"]["width"] = -3
        del m["fps"]
        m["segments"][1]["end"] = 2  # before its start
        m["colour"] = "blue"

    edit_manifest(bundle, edit)
    problems = validate_bundle(bundle)
    find(problems, "manifest.json:cameras.head.width", "greater than 0")
    assert find(problems, "manifest.json:fps", "Field required").hint == "add this required field"
    find(problems, "manifest.json:segments[1]", "must be greater than start")
    find(problems, "manifest.json:colour", "Extra inputs")


def test_camera_name_that_would_leave_the_bundle(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["cameras"].update({"../evil": m["cameras"]["head"]}))
    find(validate_bundle(bundle), "manifest.json:cameras", "must match")


def test_unsupported_format_version(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m.update(format_version=2))
    problems = validate_bundle(bundle)
    assert where(problems) == ["manifest.json:format_version"]
    assert "unsupported format_version 2" in problems[0].problem


# ---- robot ---------------------------------------------------------------------------


def test_unknown_robot(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m.update(robot_id="r2d2"))
    p = find(validate_bundle(bundle), "manifest.json:robot_id", "unknown robot 'r2d2'")
    assert "tiago_dual" in p.hint


def test_joint_names_not_matching_robot(bundle: Path) -> None:
    def edit(m: Json) -> None:
        m["joint_names"][3] = "arm_left_3_jiont"

    edit_manifest(bundle, edit)
    problems = validate_bundle(bundle, check_media=False)
    find(problems, "manifest.json:joint_names[3]", "'arm_left_3_jiont' is not an actuated joint")
    find(problems, "manifest.json:joint_names", "missing actuated joint(s) of tiago_dual: arm_left_3_joint")
    find(problems, "states.parquet:column arm_left_3_jiont", "missing column")


def test_joint_order_differs(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["joint_names"].reverse())
    find(validate_bundle(bundle, check_media=False), "manifest.json:joint_names", "not in tiago_dual's order")


def test_unknown_arm(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["arms"].append("tail"))
    problems = validate_bundle(bundle, check_media=False)
    find(problems, "manifest.json:arms[2]", "unknown arm 'tail'")
    find(problems, "states.parquet:column gripper.tail", "missing column")


def test_unknown_camera_mount_frame(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["cameras"]["right_wrist"]["mount"].update(frame="wrist_cam_link"))
    p = find(validate_bundle(bundle), "manifest.json:cameras.right_wrist.mount.frame")
    assert "no frame 'wrist_cam_link'" in p.problem


def test_head_camera_not_among_cameras(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m.update(head_camera="front"))
    find(validate_bundle(bundle), "manifest.json:head_camera", "'front' is not one of the cameras")


# ---- segments ------------------------------------------------------------------------


def test_segment_out_of_bounds(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["segments"][1].update(end=20))
    find(validate_bundle(bundle), "manifest.json:segments[1]", "[6, 20) runs past the last frame")


def test_overlapping_segments(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["segments"][0].update(end=8))
    find(validate_bundle(bundle), "manifest.json:segments[1]", "[6, 12) overlaps segments[0] [0, 8)")


def test_concurrent_contact_segments_of_different_arms_are_allowed(bundle: Path) -> None:
    left = {"kind": "contact", "start": 8, "end": 12, "arms": ["left"], "object": "bottle"}
    edit_manifest(bundle, lambda m: m["segments"].append(left))
    assert validate_bundle(bundle) == []
    edit_manifest(bundle, lambda m: m["segments"][2].update(arms=["right"]))
    find(validate_bundle(bundle), "manifest.json:segments[2]", "overlaps segments[1]")


def test_contact_segment_unknown_object_and_arm(bundle: Path) -> None:
    edit_manifest(bundle, lambda m: m["segments"][1].update(object="cup", arms=["middle"]))
    problems = validate_bundle(bundle)
    find(problems, "manifest.json:segments[1].object", "unknown object 'cup'")
    find(problems, "manifest.json:segments[1].arms[0]", "arm 'middle' is not in manifest.arms")


# ---- states --------------------------------------------------------------------------


def test_states_missing(bundle: Path) -> None:
    (bundle / schema.STATES).unlink()
    find(validate_bundle(bundle), "states.parquet", "missing")


def test_states_unreadable(bundle: Path) -> None:
    (bundle / schema.STATES).write_bytes(b"PAR1" + bytes(range(256)) + b"PAR1")
    find(validate_bundle(bundle), "states.parquet", "unreadable parquet")


def test_states_length_mismatch(bundle: Path) -> None:
    edit_states(bundle, lambda c: [c.__setitem__(k, v[:-1]) for k, v in list(c.items())])
    find(validate_bundle(bundle), "states.parquet", "has 11 rows, manifest.n_frames is 12")


def test_states_missing_and_unexpected_columns(bundle: Path) -> None:
    def edit(c: dict[str, np.ndarray]) -> None:
        c["shoulder_cam_gain"] = c.pop("head_1_joint")

    edit_states(bundle, edit)
    problems = validate_bundle(bundle)
    find(problems, "states.parquet:column head_1_joint", "missing column")
    find(problems, "states.parquet:column shoulder_cam_gain", "unexpected column")


def test_non_monotonic_timestamps(bundle: Path) -> None:
    edit_states(bundle, lambda c: c["timestamp"].__setitem__(5, c["timestamp"][4]))
    p = find(validate_bundle(bundle), "states.parquet:row 5 column timestamp", "does not come after row 4")
    assert "strictly increase" in p.hint


def test_nan_and_inf_in_states(bundle: Path) -> None:
    def edit(c: dict[str, np.ndarray]) -> None:
        c["arm_left_2_joint"][3] = np.nan
        c["base_x"][7] = np.inf
        c["gripper.right"][2] = np.nan

    edit_states(bundle, edit)
    problems = validate_bundle(bundle)
    find(problems, "states.parquet:row 3 column arm_left_2_joint", "value is nan")
    find(problems, "states.parquet:row 7 column base_x", "value is inf")
    find(problems, "states.parquet:row 2 column gripper.right", "value is nan")
    assert len(problems) == 3


def test_joints_outside_limits_reports_the_first_rows_then_a_summary(bundle: Path) -> None:
    edit_states(bundle, lambda c: c["arm_right_3_joint"].__setitem__(slice(None), 5.0))
    problems = [p for p in validate_bundle(bundle) if "arm_right_3_joint" in p.where]
    assert where(problems) == [
        "states.parquet:row 0 column arm_right_3_joint",
        "states.parquet:row 1 column arm_right_3_joint",
        "states.parquet:row 2 column arm_right_3_joint",
        "states.parquet:column arm_right_3_joint",
    ]
    assert "5.000000 is outside the URDF limits [-0.785398, 3.926991]" in problems[0].problem
    assert "9 more offending row(s), 12 in all" in problems[3].problem


def test_joint_limit_tolerance(bundle: Path) -> None:
    edit_states(bundle, lambda c: c["torso_lift_joint"].__setitem__(4, 0.35 + 5e-7))
    assert validate_bundle(bundle, check_media=False) == []
    edit_states(bundle, lambda c: c["torso_lift_joint"].__setitem__(4, 0.35 + 1e-4))
    find(validate_bundle(bundle, check_media=False), "states.parquet:row 4 column torso_lift_joint")


def test_gripper_outside_unit_range(bundle: Path) -> None:
    edit_states(bundle, lambda c: c["gripper.left"].__setitem__(9, 1.5))
    find(validate_bundle(bundle), "states.parquet:row 9 column gripper.left", "outside [0, 1]")


def test_frame_index_not_sequential(bundle: Path) -> None:
    edit_states(bundle, lambda c: c["frame_index"].__setitem__(6, 7))
    find(validate_bundle(bundle), "states.parquet:row 6 column frame_index", "expected 6")


# ---- media: missing / extra frames -----------------------------------------------------


def test_missing_and_extra_rgb_frames(bundle: Path) -> None:
    (bundle / "cameras/right_wrist/rgb/000004.png").unlink()
    shutil.copy(bundle / "cameras/right_wrist/rgb/000003.png", bundle / "cameras/right_wrist/rgb/000012.png")
    problems = validate_bundle(bundle)
    find(problems, "cameras/right_wrist/rgb/000004.png", "missing RGB frame 4")
    find(problems, "cameras/right_wrist/rgb/000012.png", "is frame 12, beyond n_frames 12")


def test_missing_and_extra_depth_frames(bundle: Path) -> None:
    for i in (1, 2, 3, 4, 5):
        (bundle / schema.depth_frame_path("head", i)).unlink()
    (bundle / "cameras/head/depth/notes.txt").write_text("hi")
    problems = validate_bundle(bundle)
    for i in (1, 2, 3):
        find(problems, f"cameras/head/depth/{i:06d}.png", f"missing depth frame {i}")
    find(problems, "cameras/head/depth/", "2 more missing depth frames (5 of 12: frames 1-5)")
    find(problems, "cameras/head/depth/notes.txt", "not a frame file")


def test_missing_depth_folder(bundle: Path) -> None:
    shutil.rmtree(bundle / "cameras/right_wrist/depth")
    find(validate_bundle(bundle), "cameras/right_wrist/depth/", "missing folder")


def test_camera_without_depth_needs_no_depth_files(bundle: Path) -> None:
    shutil.rmtree(bundle / "cameras/right_wrist/depth")
    edit_manifest(bundle, lambda m: m["cameras"]["right_wrist"].update(depth=False))
    assert validate_bundle(bundle) == []


def test_video_frame_count_mismatch(bundle: Path) -> None:
    write_video(bundle / schema.rgb_video_path("head"), 10)
    find(validate_bundle(bundle), "cameras/head/rgb.mp4", "has 10 frames, manifest.n_frames is 12")


def test_missing_video(bundle: Path) -> None:
    (bundle / schema.rgb_video_path("head")).unlink()
    find(validate_bundle(bundle), "cameras/head/rgb.mp4", "missing")


# ---- media: corrupt, wrong dtype, wrong resolution --------------------------------------


def test_corrupt_depth_png(bundle: Path) -> None:
    (bundle / schema.depth_frame_path("head", 0)).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    find(validate_bundle(bundle), "cameras/head/depth/000000.png", "corrupt or unreadable image")


def test_corrupt_rgb_png(bundle: Path) -> None:
    path = bundle / schema.rgb_frame_path("right_wrist", 11)
    path.write_bytes(path.read_bytes()[:50])
    find(validate_bundle(bundle), "cameras/right_wrist/rgb/000011.png", "corrupt or unreadable image")


@pytest.mark.parametrize("damage", ["truncate", "random"])
def test_corrupt_video(bundle: Path, damage: str) -> None:
    path = bundle / schema.rgb_video_path("head")
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 3])
    else:
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))
    problems = [p for p in validate_bundle(bundle) if p.where == "cameras/head/rgb.mp4"]
    assert problems, "a damaged video must be reported"
    assert any(("corrupt" in p.problem) or ("frames" in p.problem) for p in problems)


@pytest.mark.parametrize("kind", ["8-bit", "rgb"])
def test_wrong_depth_dtype(bundle: Path, kind: str) -> None:
    img = np.full((24, 32), 120, np.uint8) if kind == "8-bit" else np.full((24, 32, 3), 1200, np.uint16)
    cv2.imwrite(str(bundle / schema.depth_frame_path("head", 11)), img)
    p = find(validate_bundle(bundle), "cameras/head/depth/000011.png", "16-bit single-channel")
    assert ("8-bit 1-channel" if kind == "8-bit" else "16-bit 3-channel") in p.problem


def test_depth_dtype_checked_only_on_sampled_frames_unless_full(tmp_path: Path) -> None:
    fb = make_bundle(tmp_path / "long", n_frames=48)
    sampled = sample_indices(48)
    assert sampled[0] == 0 and sampled[-1] == 47 and 18 <= len(sampled) <= 22
    unsampled = next(i for i in range(48) if i not in sampled)
    cv2.imwrite(str(fb.path / schema.depth_frame_path("head", unsampled)), np.zeros((24, 32), np.uint8))
    assert validate_bundle(fb.path) == []
    find(validate_bundle(fb.path, full=True), f"cameras/head/depth/{unsampled:06d}.png", "16-bit")


def test_wrong_depth_resolution(bundle: Path) -> None:
    cv2.imwrite(str(bundle / schema.depth_frame_path("right_wrist", 0)), np.zeros((12, 16), np.uint16))
    find(validate_bundle(bundle), "cameras/right_wrist/depth/000000.png", "resolution 16x12 differs")


def test_wrong_video_resolution(bundle: Path) -> None:
    write_video(bundle / schema.rgb_video_path("head"), 12, width=64, height=48)
    find(validate_bundle(bundle), "cameras/head/rgb.mp4", "resolution 64x48 differs from the camera's 32x24")


def test_wrong_rgb_frame_resolution(bundle: Path) -> None:
    cv2.imwrite(str(bundle / schema.rgb_frame_path("right_wrist", 5)), np.zeros((24, 30, 3), np.uint8))
    find(validate_bundle(bundle), "cameras/right_wrist/rgb/000005.png", "resolution 30x24")


# ---- masks ---------------------------------------------------------------------------------


def test_png_masks_missing_for_contact_segment(bundle: Path) -> None:
    for i in (8, 9, 11):
        (bundle / schema.mask_frame_path("head", "bottle", i)).unlink()
    p = find(validate_bundle(bundle), "cameras/head/masks/bottle/000008.png", "for 3 of 6 frames")
    assert "contact segments[1] (frames 8-9, 11)" in p.problem


def test_rle_masks_missing_for_contact_segment(pristine_rle: FactoryBundle, tmp_path: Path) -> None:
    path = tmp_path / "b"
    shutil.copytree(pristine_rle.path, path)
    assert validate_bundle(path) == []
    rle_path = path / schema.mask_rle_path("head", "bottle")
    doc = json.loads(rle_path.read_text())
    del doc["frames"]["9"]
    rle_path.write_text(json.dumps(doc))
    find(validate_bundle(path), "cameras/head/masks/bottle.rle.json:frames.9", "for 1 of 6 frames")
    rle_path.unlink()
    find(validate_bundle(path), "cameras/head/masks/bottle.rle.json:frames.6", "for 6 of 6 frames")


def test_bad_rle_document(pristine_rle: FactoryBundle, tmp_path: Path) -> None:
    path = tmp_path / "b"
    shutil.copytree(pristine_rle.path, path)
    rle_path = path / schema.mask_rle_path("right_wrist", "bottle")
    doc = json.loads(rle_path.read_text())
    doc["frames"]["7"] = [1, 2, 3]
    rle_path.write_text(json.dumps(doc))
    find(validate_bundle(path), "cameras/right_wrist/masks/bottle.rle.json:frames.7", "run lengths sum to 6")
    doc["frames"]["7"] = [-1, 769]
    rle_path.write_text(json.dumps(doc))
    find(
        validate_bundle(path),
        "cameras/right_wrist/masks/bottle.rle.json:frames.7[0]",
        "greater than or equal to 0",
    )
    doc["size"] = [12, 16]
    doc["frames"] = {"6": [192]}
    rle_path.write_text(json.dumps(doc))
    find(validate_bundle(path), "cameras/right_wrist/masks/bottle.rle.json:size", "differs from the camera's")


def test_masks_of_unknown_object_and_wrong_format(bundle: Path) -> None:
    shutil.copytree(bundle / "cameras/head/masks/bottle", bundle / "cameras/head/masks/cat")
    (bundle / "cameras/head/masks/bottle.rle.json").write_text('{"size": [24, 32], "frames": {}}')
    problems = validate_bundle(bundle)
    find(problems, "cameras/head/masks/cat", "masks of unknown object 'cat'")
    find(
        problems,
        "cameras/head/masks/bottle.rle.json",
        "rle masks, but camera head declares mask_format 'png'",
    )


def test_corrupt_mask_png(bundle: Path) -> None:
    (bundle / schema.mask_frame_path("head", "bottle", 7)).write_bytes(b"nope")
    find(validate_bundle(bundle), "cameras/head/masks/bottle/000007.png", "corrupt")


# ---- robustness ------------------------------------------------------------------------------


def test_never_raises_on_garbage(tmp_path: Path, bundle: Path) -> None:
    file = tmp_path / "file"
    file.write_text("x")
    assert where(validate_bundle(file)) == [str(file)]
    (bundle / schema.MANIFEST).unlink()
    (bundle / schema.MANIFEST).mkdir()
    assert where(validate_bundle(bundle)) == ["manifest.json"]
    (bundle / schema.MANIFEST).rmdir()
    (bundle / schema.MANIFEST).write_bytes(bytes(range(256)))
    assert "not valid JSON" in validate_bundle(bundle)[0].problem


def test_check_media_false_skips_media(bundle: Path) -> None:
    (bundle / schema.depth_frame_path("head", 0)).write_bytes(b"garbage")
    assert validate_bundle(bundle, check_media=False) == []
    assert validate_bundle(bundle) != []


def test_symlinked_frame_is_reported(bundle: Path, tmp_path: Path) -> None:
    target = bundle / schema.depth_frame_path("head", 4)
    outside = tmp_path / "outside.png"
    shutil.move(target, outside)
    target.symlink_to(outside)
    problems = validate_bundle(bundle)
    find(problems, "cameras/head/depth/000004.png", "symbolic link")
    find(problems, "cameras/head/depth/000004.png", "missing depth frame 4")
