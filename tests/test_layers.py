"""The import-linter contracts of pyproject.toml (``[tool.importlinter]``) hold on this tree and break on a
deliberately bad import: Corrective State Expansion importing the planner, and the engine importing the
simulator."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "shared", "workers", "api", "wanda")
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_tree_keeps_every_layer_contract() -> None:
    res = _lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


@pytest.mark.parametrize(
    ("module", "bad_import", "broken"),
    [
        ("services/expansion/config.py", "import services.planning.planner", "does not import the planner"),
        (
            "services/planning/base_path.py",
            "import services.demo.sim.layout",
            "used by nothing of the engine",
        ),
        ("shared/storage.py", "import services.planning.trajectory", "shared imports nothing of the engine"),
    ],
)
def test_a_bad_import_breaks_its_contract(tmp_path: Path, module: str, bad_import: str, broken: str) -> None:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "static"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{bad_import}  # deliberately against the layers\n")
    res = _lint(tmp_path)
    assert res.returncode != 0, res.stdout
    assert "0 broken" not in res.stdout, res.stdout
    broken_section = res.stdout.split("Broken contracts", 1)[1]
    assert broken in broken_section, res.stdout
