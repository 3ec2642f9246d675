"""Carried objects, releases, canonical frames and replay windows of the source task, on hand-made data."""

from __future__ import annotations

import numpy as np
import trimesh

from services.geometry.transforms import yaw_pose
from services.planning.source_task import (
    ContactInput,
    SourceSegment,
    SourceTask,
    assemble_source_task,
    contact_window,
)


def _contact(
    index: int, obj: str, ee: np.ndarray, obj_track: np.ndarray, gripper: np.ndarray
) -> ContactInput:
    n = len(ee)
    return ContactInput(
        segment_index=index,
        label=f"c{index}",
        object=obj,
        arms=["right"],
        frames=np.arange(n) + 100 * index,
        T_world_obj_track=obj_track,
        mesh=trimesh.creation.cylinder(0.03, 0.1),
        T_world_ee={"right": ee},
        gripper={"right": gripper},
        joints=np.zeros((n, 3)),
        base=np.zeros((n, 3)),
    )


def test_grasp_carry_and_drop() -> None:
    n = 40
    # contact 0: the hand comes from 0.5 m away (free space), closes at frame 20 on the can, lifts it
    x = np.concatenate([np.linspace(0.5, 0.9, 20), np.full(n - 20, 0.9)])
    z = np.concatenate([np.full(25, 0.8), np.linspace(0.8, 0.9, n - 25)])
    ee = np.stack([yaw_pose(xi, 0.0, zi, 0.0) for xi, zi in zip(x, z, strict=True)])
    can = np.stack([yaw_pose(1.0, 0.0, max(zi, 0.8) - 0.0, 0.0) for zi in z])
    can[:25, 2, 3] = 0.8
    g = (np.arange(n) >= 20).astype(float)
    # contact 1: the can is carried to the bin (its track is the bin's); the gripper opens at frame 10
    ee1 = np.stack([yaw_pose(3.0, 1.0, 1.0, 0.0)] * 30)
    bin_track = np.stack([yaw_pose(3.2, 1.0, 0.2, 0.0)] * 30)
    g1 = (np.arange(30) < 10).astype(float)
    task = assemble_source_task(
        "tiago_dual",
        10.0,
        "drop it",
        ["a", "b", "c"],
        [
            SourceSegment("contact", 0, n, "c0", ["right"], "can"),
            SourceSegment("contact", 100, 130, "c1", ["right"], "bin"),
        ],
        [_contact(0, "can", ee, can, g), _contact(1, "bin", ee1, bin_track, g1)],
        {"can": True, "bin": False},
    )
    c0, c1 = task.contacts
    assert c0.carried_out == {"can": "right"} and c0.ref == 0
    np.testing.assert_allclose(c0.T_ee_obj_out["can"][:3, 3], [0.1, 0.0, 0.0], atol=1e-12)
    assert c1.carried_in == {"can": "right"} and c1.released == {"can": 10} and c1.carried_out == {}
    assert c1.ref == 0  # the bin is not carried in: relocated by its first frame
    assert task.objects["can"].symmetric and not task.objects["bin"].symmetric
    # the replayed window of contact 0: the hand is within 15 cm of its closing pose from frame 12, comes to
    # rest there at frame 20 (the window starts at rest), and rests until it lifts at frame 26
    assert contact_window(c0) == (20, 26)
    # the hand holds still over the bin: the whole drop segment is within 15 cm of the release pose
    assert contact_window(c1) == (0, 30)


def test_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    n = 10
    ee = np.stack([yaw_pose(0.5, 0.0, 0.8, 0.0)] * n)
    task = assemble_source_task(
        "tiago_dual",
        30.0,
        "x",
        ["a"],
        [SourceSegment("contact", 0, n, "c0", ["right"], "box")],
        [_contact(0, "box", ee, ee.copy(), np.zeros(n))],
        {"box": False},
        driven_base=np.ones((4, 3)),
    )
    task.save(tmp_path)
    back = SourceTask.load(tmp_path)
    np.testing.assert_allclose(back.contacts[0].T_world_ee["right"], ee)
    np.testing.assert_allclose(back.driven_base, np.ones((4, 3)))
    assert back.contacts[0].label == "c0" and back.fps == 30.0


def test_plan_report_summary_counts_yield_and_causes() -> None:
    from services.planning.report import summarize_reports

    def rep(world: str, attempts: list[list[dict]], data_s: float, cpu_s: float) -> dict:
        acc = sum(any(a["ok"] for a in t) for t in attempts)
        return {
            "world": world,
            "robot": "tiago",
            "summary": {"requested": len(attempts), "accepted": acc, "data_s": data_s, "cpu_s": cpu_s},
            "trajectories": [{"attempts": t} for t in attempts],
        }

    ok = {"ok": True}
    ik = {"ok": False, "cause": "ik"}
    col = {"ok": False, "cause": "collision"}
    s = summarize_reports([rep("a", [[ik, ok], [col, col]], 30.0, 10.0), rep("b", [[ik, ik]], 0.0, 5.0)])
    assert (s["requested"], s["accepted"], s["yield"]) == (3, 1, 0.3333)
    assert s["failed_attempts_by_cause"] == {"ik": 3, "collision": 2}
    assert s["failed_trajectories_by_cause"] == {"collision": 1, "ik": 1}
    assert s["data_s_per_core_s"] == 2.0 and s["by_world_robot"]["a tiago"]["yield"] == 0.5
