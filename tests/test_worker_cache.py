"""The worker cache (workers/cache.py): a world built once serves every later shard of the process.

What it rests on: a planner and a checker that planned and checked before give exactly what fresh ones
give (their caches answer for exact configurations; every plan starts from its own seed), the cache keeps
values under its byte cap, hands each out to one shard at a time, and drops what a failing shard held.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.expansion.config import CSEConfig
from services.geometry.transforms import yaw_pose
from services.planning.checker import TrajectoryChecker
from services.planning.planner import PlannerConfig, TrajectoryPlanner, build_planning_world
from services.planning.trajectory import Trajectory
from services.robots.model import load_robot
from tests.test_expansion_planner import PLACEMENT, START, TABLE_TOP_Z, make_scene, make_source
from workers.cache import WorkerCache, file_digest, folder_digest


class Closable:
    def __init__(self, name: str):
        self.name = name
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_a_reused_planner_and_checker_give_what_fresh_ones_give() -> None:
    robot = load_robot("tiago_dual")
    source = make_source(robot)
    world = build_planning_world("synthetic", make_scene(), robot)
    cfg = PlannerConfig(cse=CSEConfig())
    other = yaw_pose(0.9, 0.05, float(PLACEMENT[2, 3]), 0.6)
    assert abs(other[2, 3] - (TABLE_TOP_Z + 0.052)) < 1e-9
    warm = TrajectoryPlanner(robot, world, source, cfg)
    first = warm.plan({0: other}, START + np.array([0.2, -0.3, 0.4]), 5)  # fills every cache it has
    assert isinstance(first, Trajectory)
    reused = warm.plan({0: PLACEMENT}, START, 3)
    fresh = TrajectoryPlanner(robot, world, source, cfg).plan({0: PLACEMENT}, START, 3)
    assert isinstance(reused, Trajectory) and isinstance(fresh, Trajectory)
    pairs = [(reused.base, fresh.base), (reused.joints, fresh.joints)]
    pairs += list(zip(reused.objects.values(), fresh.objects.values(), strict=True))
    for a, b in pairs:
        np.testing.assert_array_equal(a, b)
    assert reused.feasibility["cse"] == fresh.feasibility["cse"]
    with TrajectoryChecker(
        robot, world.mesh.vertices, world.mesh.faces, {n: o.mesh for n, o in source.objects.items()}
    ) as checker:
        checker.check(first, source)
        again = checker.check(reused, source)
    with TrajectoryChecker(
        robot, world.mesh.vertices, world.mesh.faces, {n: o.mesh for n, o in source.objects.items()}
    ) as cold_checker:
        cold = cold_checker.check(fresh, source)
    assert again.ok and cold.ok
    assert again.counts == cold.counts and again.max_ee_pos_err_m == cold.max_ee_pos_err_m
    # and the comparison does see a different plan: the warm-up went elsewhere
    assert len(first.base) != len(fresh.base) or not np.array_equal(first.base, fresh.base)


def test_the_cache_keeps_under_its_cap_and_closes_what_it_evicts() -> None:
    cache = WorkerCache(cap_bytes=100)
    built: list[Closable] = []

    def build(name: str, size: int):  # type: ignore[no-untyped-def]
        def make() -> tuple[Closable, int]:
            built.append(Closable(name))
            return built[-1], size

        return make

    with cache.borrow("a", build("a", 60)) as (a, hit):
        assert not hit
    with cache.borrow("a", build("a", 60)) as (a2, hit):
        assert hit and a2 is a  # built once
    with cache.borrow("b", build("b", 30)) as (b, hit):
        assert not hit
    assert len(cache) == 2 and cache.size_bytes == 90
    with cache.borrow("c", build("c", 50)):  # 140 > 100: the least recently used (a) goes
        pass
    assert a.closed and not b.closed
    assert len(cache) == 2 and cache.size_bytes == 80 and cache.stats.evictions == 1
    with cache.borrow("huge", build("huge", 500)) as (huge, _):
        pass
    assert huge.closed and len(cache) == 2  # bigger than the cap: used once, never kept
    assert cache.stats.hits == 1 and cache.stats.misses == 4


def test_a_value_is_lent_to_one_shard_at_a_time_and_dropped_when_it_fails() -> None:
    cache = WorkerCache(cap_bytes=1000)
    with cache.borrow("w", lambda: (Closable("first"), 10)) as (first, _):
        # a second shard at the same time builds its own
        with cache.borrow("w", lambda: (Closable("second"), 10)) as (second, hit):
            assert not hit and second is not first
        assert len(cache) == 1
    # the first one came back while the twin sat there: one is kept, the other closed
    assert first.closed and not second.closed
    with pytest.raises(RuntimeError), cache.borrow("w", lambda: (Closable("x"), 10)) as (held, hit):
        assert hit and held is second
        raise RuntimeError("the shard failed")
    assert second.closed and len(cache) == 0  # not trusted after a failure
    nothing = WorkerCache(0)
    with nothing.borrow("w", lambda: (Closable("once"), 1)) as (once, _):
        pass
    assert once.closed and len(nothing) == 0


def test_digests_follow_content_not_paths(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for folder in (a, b):
        (folder / "sub").mkdir(parents=True)
        (folder / "mesh.ply").write_bytes(b"ply\n" + bytes(range(200)))
        (folder / "sub" / "task.json").write_text('{"fps": 30}')
    assert folder_digest(a) == folder_digest(b)
    assert file_digest([a / "mesh.ply"]) == file_digest([b / "mesh.ply"])
    (b / "sub" / "task.json").write_text('{"fps": 10}')
    assert folder_digest(a) != folder_digest(b)
    (b / "sub" / "task.json").rename(b / "sub" / "other.json")
    (b / "sub" / "other.json").write_text('{"fps": 30}')
    assert folder_digest(a) != folder_digest(b)  # a renamed input is another input
