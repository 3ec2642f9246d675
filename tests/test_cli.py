"""The `wanda` command line, run as a user runs it (a subprocess), on real bundles."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bundle_factory import make_bundle
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def wanda(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "wanda", *args], capture_output=True, text=True, env=env, timeout=300, cwd=ROOT
    )


def test_validate_exit_codes_and_messages(tmp_path: Path) -> None:
    bundle = make_bundle(tmp_path / "b").path
    ok = wanda("demo", "validate", str(bundle))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "valid" in ok.stdout
    (bundle / "cameras" / "head" / "depth" / "000003.png").unlink()
    bad = wanda("demo", "validate", str(bundle))
    assert bad.returncode == 1
    assert "cameras/head/depth/000003.png" in bad.stdout and "hint:" in bad.stdout
    as_json = wanda("demo", "validate", "--json", str(bundle))
    problems = json.loads(as_json.stdout)
    assert any(p["where"] == "cameras/head/depth/000003.png" for p in problems)
    assert all({"where", "problem", "hint"} <= set(p) for p in problems)


def test_info_and_preview(tmp_path: Path) -> None:
    bundle = make_bundle(tmp_path / "b").path
    info = wanda("demo", "info", str(bundle))
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["n_frames"] == 12 and summary["robot"] == "tiago_dual"
    png = tmp_path / "sheet.png"
    prev = wanda("demo", "preview", str(bundle), "--out", str(png))
    assert prev.returncode == 0, prev.stderr
    img = np.asarray(Image.open(png))
    assert img.ndim == 3 and img.shape[0] >= 2 * 200 and img.std() > 5  # one row per sampled frame


def test_info_of_garbage_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text("{not json")
    res = wanda("demo", "info", str(tmp_path))
    assert res.returncode == 1
    assert "manifest.json" in res.stdout and "Traceback" not in res.stderr


def test_world_export(tmp_path: Path) -> None:
    res = wanda("world", "export", "--layout", "1", "--out", str(tmp_path / "w"), "--splats-per-m2", "30")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["layout_id"] == 1
    for name in ("collider.glb", "splats.ply", "world.json"):
        assert (tmp_path / "w" / name).stat().st_size > 0


@pytest.mark.parametrize("argv", [["demo", "record", "--task", "no_such_task", "--out", "x"], ["nope"]])
def test_bad_arguments_exit_nonzero(argv: list[str]) -> None:
    res = wanda(*argv)
    assert res.returncode == 2 and "usage:" in res.stderr


def test_record_with_unknown_robot_is_a_clear_error(tmp_path: Path) -> None:
    res = wanda("demo", "record", "--robot", "no_such_robot", "--out", str(tmp_path / "b"))
    assert res.returncode == 1
    assert "unknown robot 'no_such_robot'" in res.stderr and "tiago_dual" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "b").exists()


def test_record_never_clobbers_an_existing_folder(tmp_path: Path) -> None:
    keep = tmp_path / "thesis"
    keep.mkdir()
    (keep / "chapter1.tex").write_text("precious")
    res = wanda("demo", "record", "--out", str(keep))
    assert res.returncode == 1 and "exists and is not empty" in res.stderr
    res = wanda("demo", "record", "--out", str(keep), "--overwrite")  # not a previous bundle either
    assert res.returncode == 1 and "not a previous demo bundle" in res.stderr
    assert (keep / "chapter1.tex").read_text() == "precious"


@pytest.mark.parametrize("argv", [["--fps", "0"], ["--head-resolution", "0", "10"], ["--workers", "-1"]])
def test_record_rejects_nonpositive_numbers(argv: list[str], tmp_path: Path) -> None:
    res = wanda("demo", "record", "--out", str(tmp_path / "b"), *argv)
    assert res.returncode == 2 and "must be" in res.stderr


def test_spec_example_scales_with_flags() -> None:
    from services.spec import TaskSpec, example_spec

    res = wanda(
        "spec", "example", "--trajectories-per-scene", "3", "--resolution", "full", "--render-fps", "10"
    )
    assert res.returncode == 0, res.stderr
    spec = TaskSpec.model_validate_json(res.stdout)
    assert spec.trajectories_per_scene == 3 and spec.render.resolution == "full" and spec.render.fps == 10
    assert spec.scenes == example_spec("drop_trash").scenes  # the rest is the example's
    assert wanda("spec", "example", "--render-fps", "0").returncode == 2
