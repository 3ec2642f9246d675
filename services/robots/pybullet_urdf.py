"""The robot's URDF prepared for pybullet.

pybullet resolves ``package://`` URIs poorly and its shared-memory state
caps the number of joints; this writes (once, cached by content hash) a copy
with absolute mesh paths and the registry's ``pybullet_drop_links`` removed.
Link frames of every kept link are unchanged, so FK agrees with pinocchio.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

from services.robots.registry import example_robot_data_share, urdf_path
from services.robots.spec import RobotSpec


def _cache_dir() -> Path:
    root = os.environ.get("WANDA_CACHE_DIR") or os.path.join(tempfile.gettempdir(), "wanda-cache")
    path = Path(root) / "urdf"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _joint_link(joint: ET.Element, tag: str) -> str:
    el = joint.find(tag)
    return "" if el is None else el.get("link", "")


def pybullet_urdf(spec: RobotSpec) -> Path:
    """Path of a pybullet-loadable URDF for ``spec`` (absolute mesh paths, dropped links removed)."""
    share = str(example_robot_data_share())
    text = urdf_path(spec).read_text().replace("package://", share + "/")
    key = hashlib.sha256((text + repr(spec.pybullet_drop_links)).encode()).hexdigest()[:16]
    out = _cache_dir() / f"{spec.id}-{key}.urdf"
    if out.is_file():
        return out
    root = ET.fromstring(text)
    children: dict[str, list[str]] = {}
    for joint in root.findall("joint"):
        children.setdefault(_joint_link(joint, "parent"), []).append(_joint_link(joint, "child"))
    drop: set[str] = set()
    stack = [
        link.get("name", "")
        for link in root.findall("link")
        if any(fnmatch.fnmatchcase(link.get("name", ""), pat) for pat in spec.pybullet_drop_links)
    ]
    while stack:
        name = stack.pop()
        if name not in drop:
            drop.add(name)
            stack.extend(children.get(name, []))
    for joint in root.findall("joint"):
        if _joint_link(joint, "child") in drop:
            root.remove(joint)
    for link in root.findall("link"):
        if link.get("name") in drop:
            root.remove(link)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(ET.tostring(root, encoding="unicode"))
    tmp.replace(out)
    return out
