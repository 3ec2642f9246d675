"""The robot's URDF prepared for pybullet.

pybullet resolves ``package://`` URIs poorly and its shared-memory state
caps the number of joints; this writes (once, cached by content hash) a copy
with absolute mesh paths and the registry's ``pybullet_drop_links`` removed, and
the collision meshes of its ``pybullet_convex_decomposition`` links as convex parts.
Link frames of every kept link are unchanged, so FK agrees with pinocchio.

Visual meshes with a non-unit ``scale`` are replaced by scaled copies (scale 1): pybullet's renderers
cache one shape per mesh file and local frame whatever the scale, so a mirrored twin (TIAGo++'s right arm
and hand reuse the left side's meshes with a negative scale) was drawn with its sibling's geometry, and a
mirroring scale was applied without reversing the triangle winding, drawing the mesh inside out. The
copies have the scale applied to their vertices and, for a mirroring scale, the winding reversed.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pybullet as p

from services.robots.model import FloatArray, Robot
from services.robots.registry import example_robot_data_share, model_urdf
from services.robots.spec import RobotSpec


def _cache_dir() -> Path:
    root = os.environ.get("WANDA_CACHE_DIR") or os.path.join(tempfile.gettempdir(), "wanda-cache")
    path = Path(root) / "urdf"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _joint_link(joint: ET.Element, tag: str) -> str:
    el = joint.find(tag)
    return "" if el is None else el.get("link", "")


def _is_visual(root: ET.Element, mesh: ET.Element) -> bool:
    return any(mesh in list(visual.iter("mesh")) for visual in root.iter("visual"))


def decimated_mesh(path: Path, max_faces: int) -> Path:
    """A copy of STL mesh ``path`` with at most ``max_faces`` triangles (quadric decimation), cached.

    Only rendering sees it: the software rasterisers here spend most of a robot render on
    its ~150k visual triangles. Other formats (which may carry textures) are kept as they are.
    """
    if path.suffix.lower() != ".stl" or not path.is_file():
        return path
    key = hashlib.sha256(f"{path}:{path.stat().st_size}:{max_faces}".encode()).hexdigest()[:12]
    out = _cache_dir() / "meshes" / f"{path.stem}-{key}.stl"
    if out.is_file():
        return out
    import trimesh

    mesh = trimesh.load(str(path), force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) <= max_faces:
        return path
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}.stl")
    mesh.simplify_quadric_decimation(face_count=max_faces).export(str(tmp))
    tmp.replace(out)
    return out


def _scaled(path: Path, scale: tuple[float, float, float]) -> Path:
    """A copy of STL mesh ``path`` with ``scale`` applied to its vertices (winding reversed when the
    scale mirrors), cached; the mesh itself when the scale is 1 or the file is not an STL."""
    if scale == (1.0, 1.0, 1.0) or path.suffix.lower() != ".stl" or not path.is_file():
        return path
    key = hashlib.sha256(f"{path}:{path.stat().st_size}:{scale}".encode()).hexdigest()[:12]
    out = _cache_dir() / "meshes" / f"{path.stem}-scaled-{key}.stl"
    if out.is_file():
        return out
    import numpy as np
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh):
        return path
    vertices = np.asarray(mesh.vertices) * np.asarray(scale)
    faces = np.asarray(mesh.faces)
    if scale[0] * scale[1] * scale[2] < 0:
        faces = faces[:, ::-1]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}.stl")
    trimesh.Trimesh(vertices, faces, process=False).export(str(tmp))
    tmp.replace(out)
    return out


# the joints a planar-base copy (``pybullet_urdf(..., planar_base=True)``) adds above the URDF's root link:
# world x, world y (prismatic) and yaw about z (continuous), in this order
PLANAR_BASE_JOINTS = ("wanda_base_x", "wanda_base_y", "wanda_base_yaw")
_PLANAR_LINKS = ("wanda_world", "wanda_base_x_link", "wanda_base_y_link")
# pybullet warns about a link without inertial data (and gives it 1 kg): these get a token one
_TOKEN_INERTIAL = (
    '<inertial><mass value="0.001"/>'
    '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial>'
)


def _add_planar_base(root: ET.Element) -> None:
    """Put the URDF's root link on x, y and yaw joints from a new fixed world link (``PLANAR_BASE_JOINTS``).
    The root link's frame is then exactly ``(x, y, 0, yaw)``: one joint reset poses base and arms together,
    where a base reset followed by a joint reset updates every link twice."""
    children = {_joint_link(j, "child") for j in root.findall("joint")}
    (base,) = [link.get("name", "") for link in root.findall("link") if link.get("name") not in children]
    for name in _PLANAR_LINKS:
        root.insert(0, ET.fromstring(f'<link name="{name}">{_TOKEN_INERTIAL}</link>'))
    chain = [*_PLANAR_LINKS, base]
    for (joint, kind, axis), parent, child in zip(
        (
            (PLANAR_BASE_JOINTS[0], "prismatic", "1 0 0"),
            (PLANAR_BASE_JOINTS[1], "prismatic", "0 1 0"),
            (PLANAR_BASE_JOINTS[2], "continuous", "0 0 1"),
        ),
        chain[:-1],
        chain[1:],
        strict=True,
    ):
        limit = '<limit lower="-1000" upper="1000" effort="0" velocity="0"/>' if kind == "prismatic" else ""
        root.append(
            ET.fromstring(
                f'<joint name="{joint}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="{axis}"/>{limit}</joint>'
            )
        )


def convex_parts(path: Path) -> Path:
    """An OBJ of mesh ``path`` as approximately convex parts (pybullet's V-HACD), cached: pybullet collides a
    robot link's mesh as its one convex hull, and a concave link's hull fills space the link leaves free
    (the PR2 base's hull spans from its rear column to its front corners, 16 cm above the base plate). An
    OBJ of several objects loads as a compound of their hulls."""
    key = hashlib.sha256(f"{path}:{path.stat().st_size}:vhacd-v1".encode()).hexdigest()[:12]
    out = _cache_dir() / "meshes" / f"{path.stem}-parts-{key}.obj"
    if out.is_file():
        return out
    import trimesh

    out.parent.mkdir(parents=True, exist_ok=True)
    src = out.with_suffix(f".src{os.getpid()}.obj")
    trimesh.load(str(path), force="mesh").export(str(src))
    tmp = out.with_suffix(f".tmp{os.getpid()}.obj")
    log = out.with_suffix(f".log{os.getpid()}")
    p.vhacd(str(src), str(tmp), str(log), resolution=200000)
    src.unlink(missing_ok=True)
    log.unlink(missing_ok=True)
    tmp.replace(out)
    return out


def pybullet_urdf(spec: RobotSpec, planar_base: bool = False) -> Path:
    """Path of a pybullet-loadable URDF for ``spec`` (absolute mesh paths, dropped links removed); with
    ``planar_base`` its root link on the ``PLANAR_BASE_JOINTS`` (load it with a fixed base)."""
    share = str(example_robot_data_share())
    text = model_urdf(spec)[0].replace("package://", share + "/")
    key = hashlib.sha256(
        (
            text
            + repr(spec.pybullet_drop_links)
            + repr(spec.pybullet_visual_max_faces)
            + "scaled-v1"
            + repr(spec.pybullet_convex_decomposition)
            + ("planar-v1" if planar_base else "")
        ).encode()
    ).hexdigest()[:16]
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
    for link in root.findall("link"):
        if any(fnmatch.fnmatchcase(link.get("name", ""), pat) for pat in spec.pybullet_convex_decomposition):
            for mesh in (m for c in link.findall("collision") for m in c.iter("mesh")):
                mesh.set("filename", str(convex_parts(Path(mesh.get("filename", "")))))
    for mesh in root.iter("mesh"):
        if not _is_visual(root, mesh):
            continue
        path = Path(mesh.get("filename", ""))
        if spec.pybullet_visual_max_faces:
            path = decimated_mesh(path, spec.pybullet_visual_max_faces)
        values = [float(v) for v in mesh.get("scale", "1 1 1").split()]
        scale = (values[0], values[1], values[2]) if len(values) == 3 else (1.0, 1.0, 1.0)
        scaled = _scaled(path, scale)
        if scaled != path:
            mesh.attrib.pop("scale", None)
            path = scaled
        mesh.set("filename", str(path))
    if planar_base:
        _add_planar_base(root)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(ET.tostring(root, encoding="unicode"))
    tmp.replace(out)
    return out


def load_pybullet_robot(client: int, robot: Robot, planar_base: bool = False) -> tuple[int, dict[str, int]]:
    """Load ``robot`` into pybullet client ``client`` with a fixed base, locked joints at their values.

    Returns the body id and the joint-name -> pybullet joint index map. The base link is the
    URDF root (``base_footprint``), posed with ``resetBasePositionAndOrientation``; with ``planar_base``
    the root stands on the ``PLANAR_BASE_JOINTS`` instead (see :func:`set_pybullet_state`).
    """
    body = p.loadURDF(str(pybullet_urdf(robot.spec, planar_base)), useFixedBase=True, physicsClientId=client)
    index = {
        p.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
        for j in range(p.getNumJoints(body, physicsClientId=client))
    }
    for name, value in robot.locked_values.items():
        if name in index:
            p.resetJointState(body, index[name], value, physicsClientId=client)
    return body, index


def set_pybullet_state(
    client: int, body: int, index: dict[str, int], base_xyyaw: FloatArray, joint_values: dict[str, float]
) -> None:
    """Pose the robot body: planar base ``(x, y, yaw)`` in the world frame (on its planar joints when
    loaded with them) and the named joints."""
    x, y, yaw = (float(v) for v in base_xyyaw)
    if PLANAR_BASE_JOINTS[0] in index:
        for name, value in zip(PLANAR_BASE_JOINTS, (x, y, yaw), strict=True):
            p.resetJointState(body, index[name], value, physicsClientId=client)
    else:
        p.resetBasePositionAndOrientation(
            body, [x, y, 0.0], p.getQuaternionFromEuler([0.0, 0.0, yaw]), physicsClientId=client
        )
    for name, value in joint_values.items():
        if name in index:
            p.resetJointState(body, index[name], float(value), physicsClientId=client)
