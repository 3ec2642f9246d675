"""Robot registry: YAML entries under ``registry/`` validated into :class:`RobotSpec`.

Extra registry folders can be added with the ``WANDA_ROBOT_REGISTRY`` env var
(``os.pathsep``-separated); an entry there overrides a built-in one of the
same id. Adding a robot never needs a code change.
"""

from __future__ import annotations

import functools
import os
import site
import sysconfig
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml
from pydantic import ValidationError

from services.robots.spec import RobotSpec

BUILTIN_REGISTRY = Path(__file__).with_name("registry")


class UnknownRobotError(KeyError):
    """The robot id names no registry entry."""

    def __init__(self, robot_id: str, known: list[str]):
        super().__init__(robot_id)
        self.robot_id = robot_id
        self.known = known

    def __str__(self) -> str:
        return f"unknown robot {self.robot_id!r}; registered robots: {', '.join(self.known)}"


class RegistryEntryError(ValueError):
    """A registry YAML file is malformed."""


def registry_dirs() -> list[Path]:
    extra = [Path(p) for p in os.environ.get("WANDA_ROBOT_REGISTRY", "").split(os.pathsep) if p]
    return [BUILTIN_REGISTRY, *extra]


def _entries() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for d in registry_dirs():
        if d.is_dir():
            for f in sorted(d.glob("*.yaml")):
                found[f.stem] = f
    return found


def known_robots() -> list[str]:
    return sorted(_entries())


@functools.lru_cache(maxsize=32)
def _load_file(path: Path) -> RobotSpec:
    try:
        raw = yaml.safe_load(path.read_text())
        spec = RobotSpec.model_validate(raw)
    except (yaml.YAMLError, ValidationError) as exc:
        raise RegistryEntryError(f"{path}: {exc}") from exc
    if spec.id != path.stem:
        raise RegistryEntryError(f"{path}: id {spec.id!r} must equal the file name {path.stem!r}")
    return spec


def get_robot_spec(robot_id: str) -> RobotSpec:
    entries = _entries()
    if robot_id not in entries:
        raise UnknownRobotError(robot_id, sorted(entries))
    return _load_file(entries[robot_id])


def example_robot_data_share() -> Path:
    """The ``share`` folder that ``package://example-robot-data/...`` URIs resolve against."""
    candidates = [Path(sysconfig.get_paths()["purelib"]), *(Path(p) for p in site.getsitepackages())]
    for base in candidates:
        share = base / "cmeel.prefix" / "share"
        if (share / "example-robot-data" / "robots").is_dir():
            return share
    raise FileNotFoundError("example-robot-data is not installed (pip install example-robot-data)")


def urdf_path(spec: RobotSpec) -> Path:
    path = example_robot_data_share() / "example-robot-data" / "robots" / spec.urdf
    if not path.is_file():
        raise FileNotFoundError(f"robot {spec.id}: URDF {path} not found")
    return path


@functools.lru_cache(maxsize=16)
def _model_urdf(path: Path, range_rad: float) -> tuple[str, tuple[str, ...]]:
    root = ET.fromstring(path.read_text())
    continuous = []
    for joint in root.findall("joint"):
        if joint.get("type") != "continuous":
            continue
        continuous.append(joint.get("name", ""))
        joint.set("type", "revolute")
        limit = joint.find("limit")
        if limit is None:  # a continuous joint need not give one; a revolute one must (no speed limit here)
            limit = ET.SubElement(joint, "limit", {"effort": "0", "velocity": "1e6"})
        limit.set("lower", repr(-range_rad))
        limit.set("upper", repr(range_rad))
    return ET.tostring(root, encoding="unicode"), tuple(continuous)


def model_urdf(spec: RobotSpec) -> tuple[str, tuple[str, ...]]:
    """The URDF every model of ``spec`` is built from (kinematics, collision, renderers) and the names of
    the joints it turned from continuous into revolute over ``+-spec.continuous_joint_range_rad``.

    Why: pinocchio models a continuous joint by ``(cos, sin)`` (nq 2, nv 1), so a configuration would no
    longer be the base plus one value per joint. An angle over more than a full turn each way keeps one
    value per DoF and lets a trajectory roll through +-pi without a 2 pi jump (IK picks the equivalent angle
    nearest its seed: :meth:`services.robots.model.Robot.nearest_equivalent`)."""
    return _model_urdf(urdf_path(spec), spec.continuous_joint_range_rad)
