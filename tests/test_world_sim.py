"""The demo house spawned in pybullet: colliders, poses, textures and segmentation in renders."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from services.demo.sim.layout import BOX, CAN, DINING_TABLE, house_layout
from services.demo.sim.world import SpawnedWorld, render, robot_eye, spawn_world
from services.rendering.egl import disable_egl, enable_egl


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SpawnedWorld]:
    client = p.connect(p.DIRECT)
    enable_egl(client)  # falls back to TinyRenderer when EGL is unavailable
    spawned = spawn_world(client, house_layout(0), tmp_path_factory.mktemp("assets"))
    yield spawned
    disable_egl(client)
    p.disconnect(client)


def test_bodies_are_named_and_posed(world: SpawnedWorld) -> None:
    L = world.layout
    assert set(world.static) == {b.name for b in L.static}
    assert set(world.objects) == set(L.objects)
    assert len(set(world.names_by_id())) == len(L.static) + len(L.objects)
    for name, spec in L.objects.items():
        assert world.object_pose(name) == pytest.approx(spec.T_world_obj, abs=1e-9)
        mass = p.getDynamicsInfo(world.objects[name], -1, physicsClientId=world.client)[0]
        assert mass == pytest.approx(spec.mass)
    for body_id in world.static.values():
        assert p.getDynamicsInfo(body_id, -1, physicsClientId=world.client)[0] == 0.0


def test_can_collider_matches_layout(world: SpawnedWorld) -> None:
    can = world.layout.objects[CAN]
    lo, hi = (np.array(v) for v in p.getAABB(world.objects[CAN], physicsClientId=world.client))
    centre = can.T_world_obj[:3, 3]
    half = np.array(can.extents) / 2
    assert lo == pytest.approx(centre - half, abs=1e-3)
    assert hi == pytest.approx(centre + half, abs=1e-3)
    # rays straight down: on the can, on the dining table beside it, on the floor
    table = world.layout.tables[DINING_TABLE]
    starts = [[*centre[:2], 2.0], [table.center[0] - 0.3, table.center[1], 2.0], [0.0, -2.0, 2.0]]
    hits = p.rayTestBatch(starts, [[s[0], s[1], -1.0] for s in starts], physicsClientId=world.client)
    assert hits[0][0] == world.objects[CAN]
    assert hits[0][3][2] == pytest.approx(can.pose.xyz[2] + can.extents[2] / 2, abs=1e-3)
    assert hits[1][0] == world.static[DINING_TABLE] and hits[1][3][2] == pytest.approx(table.z, abs=1e-3)
    assert hits[2][0] == world.static["floor"] and hits[2][3][2] == pytest.approx(0.0, abs=1e-3)


def test_objects_rest_under_gravity(world: SpawnedWorld) -> None:
    c = world.client
    state = p.saveState(physicsClientId=c)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        for _ in range(240):  # 1 s at the default 240 Hz
            p.stepSimulation(physicsClientId=c)
        for name, spec in world.layout.objects.items():
            moved = world.object_pose(name)[:3, 3] - spec.T_world_obj[:3, 3]
            assert np.linalg.norm(moved) < 2e-3, name
    finally:
        p.restoreState(state, physicsClientId=c)
        p.removeState(state, physicsClientId=c)
    world.reset_objects()


def test_robot_view_shows_textured_table_and_can(world: SpawnedWorld) -> None:
    eye, _ = robot_eye(world.layout)
    can_centre = world.layout.objects[CAN].T_world_obj[:3, 3]
    view = render(world.client, eye, can_centre, width=320, height=240, fov_deg=55)
    assert view.rgb.shape == (240, 320, 3)
    can_px = view.seg == world.objects[CAN]
    assert can_px.sum() > 30
    rows, cols = np.nonzero(can_px)
    assert abs(rows.mean() - 120) < 12 and abs(cols.mean() - 160) < 12  # the can is where we looked
    # depth on the can: distance along the optical axis to its near surface
    axis = (can_centre - eye) / np.linalg.norm(can_centre - eye)
    expected = float((can_centre - eye) @ axis) - 0.033
    assert np.median(view.depth[can_px]) == pytest.approx(expected, abs=0.02)
    # the can's label is mostly red, the table around it textured (not a flat colour)
    red = view.rgb[can_px].astype(float)
    assert (red[:, 0] > red[:, 1] + 40).mean() > 0.5
    table_px = view.seg == world.static[DINING_TABLE]
    assert table_px.sum() > 2000
    assert view.rgb[table_px].astype(float).mean(axis=1).std() > 8.0
    for name in ("floor", "wall_north"):
        assert (view.seg == world.static[name]).sum() > 500, name


def test_teleport_objects_and_two_clients(world: SpawnedWorld, tmp_path: Path) -> None:
    T = world.layout.objects[BOX].T_world_obj.copy()
    T[:3, 3] += [0.1, -0.05, 0.2]
    world.set_object_pose(BOX, T)
    assert world.object_pose(BOX) == pytest.approx(T, abs=1e-9)
    world.reset_objects()
    other = p.connect(p.DIRECT)
    try:
        second = spawn_world(other, house_layout(1), tmp_path)
        assert set(second.objects) == {CAN, BOX}
        assert p.getNumBodies(physicsClientId=world.client) == len(world.static) + len(world.objects)
        assert second.object_pose(CAN) == pytest.approx(second.layout.objects[CAN].T_world_obj, abs=1e-9)
    finally:
        p.disconnect(other)
