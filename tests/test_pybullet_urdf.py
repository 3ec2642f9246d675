"""pybullet's copy of the robot URDF (services/robots/pybullet_urdf.py): visual mesh scales are baked
into mesh copies, mirrored ones re-wound, so that pybullet draws the URDF's geometry (its renderers
cache one shape per mesh file and frame whatever the scale, and do not re-wind a mirrored mesh)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh

from services.robots.model import load_robot
from services.robots.pybullet_urdf import decimated_mesh, pybullet_urdf
from services.robots.registry import example_robot_data_share, urdf_path


def _visual_meshes(root: ET.Element) -> dict[tuple[str, int], ET.Element]:
    """(link name, visual index) -> the visual's <mesh> element."""
    out = {}
    for link in root.findall("link"):
        for k, visual in enumerate(link.findall("visual")):
            mesh = visual.find("geometry/mesh")
            if mesh is not None:
                out[(link.get("name", ""), k)] = mesh
    return out


def _scale(mesh: ET.Element) -> np.ndarray:
    return np.array([float(v) for v in (mesh.get("scale") or "1 1 1").split()])


def _triangles(path: str | Path) -> np.ndarray:
    """(F, 3, 3) corners of the STL's triangles, in file order."""
    mesh = trimesh.load(str(path), force="mesh", process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    return np.asarray(mesh.triangles, dtype=np.float64)


def _signed_volume(triangles: np.ndarray) -> float:
    """Sum of the tetrahedra (origin, a, b, c): the enclosed volume of a closed mesh whose triangles
    wind counter-clockwise seen from outside (negative for an inside-out one)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_mirrored_visual_meshes_are_baked_and_rewound() -> None:
    robot = load_robot("tiago_dual")
    share = str(example_robot_data_share())
    original = _visual_meshes(ET.fromstring(urdf_path(robot.spec).read_text()))
    prepared = _visual_meshes(ET.parse(pybullet_urdf(robot.spec)).getroot())
    # pybullet gets no scaled visual mesh
    assert prepared and all(np.array_equal(_scale(m), np.ones(3)) for m in prepared.values())
    scaled = {key: m for key, m in original.items() if key in prepared and not np.allclose(_scale(m), 1.0)}
    mirrored = [key for key, m in scaled.items() if np.prod(_scale(m)) < 0]
    # tiago_dual: both arms and hands use the same mesh files, the left side's (and the right's first
    # link) scaled by -1 along one or three axes (a mirror) or two (a half turn)
    assert len(scaled) >= 10 and len(mirrored) >= 8
    assert ("hand_left_palm_link", 0) in mirrored and ("arm_left_2_link", 0) in mirrored
    for key, mesh in scaled.items():
        scale = _scale(mesh)
        source = Path(mesh.get("filename", "").replace("package://", share + "/"))
        if robot.spec.pybullet_visual_max_faces:
            source = decimated_mesh(source, robot.spec.pybullet_visual_max_faces)
        copy = Path(prepared[key].get("filename", ""))
        assert copy != source and copy.is_file(), key
        before, after = _triangles(source), _triangles(copy)
        # the same triangles, corners times the scale (STL stores float32), re-wound for a mirror
        expected = before * scale
        if np.prod(scale) < 0:
            expected = expected[:, ::-1]
        np.testing.assert_allclose(after, expected, atol=1e-6, err_msg=str(key))
        # outward stays outward: the signed volume keeps its sign (|det| = 1 for these scales)
        v_before, v_after = _signed_volume(before), _signed_volume(after)
        assert v_before > 0
        np.testing.assert_allclose(v_after, abs(np.prod(scale)) * v_before, rtol=1e-5, err_msg=str(key))
    # an unscaled visual keeps its (possibly decimated) mesh
    palm = Path(prepared[("hand_right_palm_link", 0)].get("filename", ""))
    assert "scaled" not in palm.name and palm.is_file()


def test_a_concave_link_collides_as_its_convex_parts() -> None:
    """PR2's base collision mesh holds its rear column: as one hull it fills the space over the base plate,
    and the checker saw the right fingertip 16 cm above the plate (meshes apart) as inside the base. As
    V-HACD parts (``pybullet_convex_decomposition``) the posture is free; without them it must fail."""
    from services.planning.checker import TrajectoryChecker
    from services.robots.model import Robot

    robot = load_robot("pr2")
    joints = robot.navigation_joints()
    # the right hand low over the base's front (a retreat the planner made), head turned away
    for name, v in {
        "torso_lift_joint": 0.063, "head_pan_joint": -0.515, "head_tilt_joint": 1.089,
        "r_shoulder_pan_joint": -0.512, "r_shoulder_lift_joint": 0.508, "r_upper_arm_roll_joint": -2.429,
        "r_elbow_flex_joint": -1.889, "r_forearm_roll_joint": -1.122, "r_wrist_flex_joint": -1.885,
        "r_wrist_roll_joint": 1.583,
    }.items():  # fmt: skip
        joints[robot.joint_index(name)] = v
    floor = np.array([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [5.0, 5.0, 0.0], [-5.0, 5.0, 0.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    with TrajectoryChecker(robot, floor, tris, {}) as parts:
        assert parts.self_overlap(joints)[0] == np.inf
    one_hull = Robot.from_spec(robot.spec.model_copy(update={"pybullet_convex_decomposition": []}))
    with TrajectoryChecker(one_hull, floor, tris, {}) as hull:
        depth, a, b = hull.self_overlap(joints)
    assert depth < -0.005 and {a, b} == {"base_link", "r_gripper_r_finger_tip_link"}, (depth, a, b)
