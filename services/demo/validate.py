"""Check a demo bundle and report every problem with its location and a fix.

:func:`validate_bundle` never raises: each check runs guarded, so damaged or
hostile input yields problems, not exceptions. Locations read like
``manifest.json:segments[2]``, ``states.parquet:row 17 column arm_right_3_joint``
or ``cameras/head/depth/000042.png``. Media checks live in
:mod:`services.demo.validate_media`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray
from pydantic import ValidationError

from services.demo import schema
from services.demo.problems import MAX_REPORTED, Problem, ProblemCollector, problems_from_validation_error
from services.demo.reader import unsupported_version_problem
from services.demo.schema import Manifest, Segment
from services.demo.states import column_as_float
from services.demo.validate_media import check_media_files
from services.robots.model import Robot, load_robot
from services.robots.registry import UnknownRobotError, get_robot_spec, known_robots

__all__ = ["Problem", "validate_bundle"]

LIMIT_TOL = 1e-6  # rad (m for prismatic joints): slack on URDF position limits
GRIPPER_TOL = 1e-6


def validate_bundle(path: Path, *, check_media: bool = True, full: bool = False) -> list[Problem]:
    """Every problem found in the bundle folder ``path`` (empty when valid).

    ``check_media`` checks images and videos (existence of every frame; decoding
    of the first, last and ~20 evenly spaced frames, or all with ``full``).
    """
    out = ProblemCollector()
    root = Path(path)
    if not root.is_dir():
        out.add(
            str(root), "not a directory", "pass the bundle folder; extract archives with safe_extract first"
        )
        return out.problems
    manifest = out.guard(schema.MANIFEST, _check_manifest, out, root)
    if manifest is None:
        return out.problems
    robot = out.guard(f"{schema.MANIFEST}:robot_id", _check_robot, out, manifest)
    out.guard(f"{schema.MANIFEST}:cameras", _check_cameras, out, manifest, robot)
    out.guard(f"{schema.MANIFEST}:objects", _check_objects, out, manifest)
    out.guard(f"{schema.MANIFEST}:segments", _check_segments, out, manifest)
    out.guard(schema.STATES, _check_states, out, root, manifest, robot)
    if check_media:
        out.guard("cameras/", check_media_files, out, root, manifest, full)
    return out.problems


# ---- manifest ----------------------------------------------------------------


def _check_manifest(out: ProblemCollector, root: Path) -> Manifest | None:
    path = root / schema.MANIFEST
    if not path.is_file():
        out.add(
            schema.MANIFEST,
            "missing",
            "a bundle needs manifest.json at its root (written last by the writer)",
        )
        return None
    try:
        raw: Any = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as exc:
        out.add(schema.MANIFEST, f"not valid JSON ({exc})", "fix the JSON syntax")
        return None
    if not isinstance(raw, dict):
        out.add(
            schema.MANIFEST, f"must be a JSON object, got {type(raw).__name__}", "see docs/demo-bundle.md"
        )
        return None
    if "format_version" in raw and raw["format_version"] != schema.FORMAT_VERSION:
        out.extend([unsupported_version_problem(raw["format_version"])])
        return None
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        out.extend(problems_from_validation_error(exc, schema.MANIFEST))
        return None


def _check_robot(out: ProblemCollector, m: Manifest) -> Robot | None:
    try:
        get_robot_spec(m.robot_id)
    except UnknownRobotError:
        out.add(
            f"{schema.MANIFEST}:robot_id",
            f"unknown robot {m.robot_id!r}",
            f"use a registered robot ({', '.join(known_robots())}) or add a registry entry for it",
        )
        return None
    robot = load_robot(m.robot_id)
    _check_joint_names(out, m, robot)
    _check_arms(out, m, robot)
    return robot


def _check_joint_names(out: ProblemCollector, m: Manifest, robot: Robot) -> None:
    where = f"{schema.MANIFEST}:joint_names"
    expected = list(robot.joint_names)
    seen: set[str] = set()
    for i, name in enumerate(m.joint_names):
        if name in seen:
            out.add(f"{where}[{i}]", f"duplicate joint {name!r}", "list each joint once")
        seen.add(name)
        if name not in expected:
            out.add(
                f"{where}[{i}]",
                f"{name!r} is not an actuated joint of {robot.id}",
                f"remove it; the actuated joints are {', '.join(expected)}",
            )
    missing = [j for j in expected if j not in seen]
    if missing:
        out.add(
            where,
            f"missing actuated joint(s) of {robot.id}: {', '.join(missing)}",
            "states must give every actuated joint (hold unrecorded ones at their neutral value)",
        )
    elif len(m.joint_names) == len(expected) and m.joint_names != expected:
        out.add(where, f"joints are not in {robot.id}'s order", f"list them as {', '.join(expected)}")


def _check_arms(out: ProblemCollector, m: Manifest, robot: Robot) -> None:
    known = list(robot.spec.arms)
    for i, arm in enumerate(m.arms):
        if arm not in known:
            out.add(
                f"{schema.MANIFEST}:arms[{i}]", f"unknown arm {arm!r} of {robot.id}", f"use one of {known}"
            )
        elif arm in m.arms[:i]:
            out.add(f"{schema.MANIFEST}:arms[{i}]", f"duplicate arm {arm!r}", "list each arm once")


def _check_cameras(out: ProblemCollector, m: Manifest, robot: Robot | None) -> None:
    if m.head_camera not in m.cameras:
        out.add(
            f"{schema.MANIFEST}:head_camera",
            f"head_camera {m.head_camera!r} is not one of the cameras {sorted(m.cameras)}",
            "name the head (scene) camera, whose masks annotate contact segments",
        )
    if robot is None:
        return
    for name, cam in m.cameras.items():
        if not robot.has_frame(cam.mount.frame):
            out.add(
                f"{schema.MANIFEST}:cameras.{name}.mount.frame",
                f"robot {robot.id} has no frame {cam.mount.frame!r}",
                "mount the camera on a URDF frame of the robot (e.g. a link or optical frame)",
            )


def _check_objects(out: ProblemCollector, m: Manifest) -> None:
    for i, obj in enumerate(m.objects):
        if obj.name in m.object_names()[:i]:
            out.add(
                f"{schema.MANIFEST}:objects[{i}].name",
                f"duplicate object {obj.name!r}",
                "name objects uniquely",
            )


# ---- segments ----------------------------------------------------------------


def _segments_conflict(a: Segment, b: Segment) -> bool:
    # Contact segments of disjoint arms may run concurrently (one arm holds while the other acts);
    # anything else must not overlap in time.
    if a.start >= b.end or b.start >= a.end:
        return False
    return not (a.kind == b.kind == "contact" and not set(a.arms) & set(b.arms))


def _check_segments(out: ProblemCollector, m: Manifest) -> None:
    n = m.n_frames
    objects = m.object_names()
    for i, seg in enumerate(m.segments):
        where = f"{schema.MANIFEST}:segments[{i}]"
        if seg.end > n:
            out.add(
                where,
                f"range [{seg.start}, {seg.end}) runs past the last frame (n_frames is {n})",
                "ranges are half-open [start, end) with end <= n_frames",
            )
        if seg.kind != "contact":
            continue
        if seg.object not in objects:
            out.add(
                f"{where}.object", f"unknown object {seg.object!r}", f"use one of manifest.objects {objects}"
            )
        for k, arm in enumerate(seg.arms):
            if arm not in m.arms:
                out.add(f"{where}.arms[{k}]", f"arm {arm!r} is not in manifest.arms", f"use one of {m.arms}")
    order = sorted(range(len(m.segments)), key=lambda i: (m.segments[i].start, m.segments[i].end))
    for pos, i in enumerate(order):
        for j in order[pos + 1 :]:
            a, b = m.segments[i], m.segments[j]
            if b.start >= a.end:
                break
            if _segments_conflict(a, b):
                out.add(
                    f"{schema.MANIFEST}:segments[{j}]",
                    f"[{b.start}, {b.end}) overlaps segments[{i}] [{a.start}, {a.end})",
                    "segments must not overlap (ranges are half-open: one may start where another ends)",
                )


# ---- states ------------------------------------------------------------------


def _report_rows(
    out: ProblemCollector, column: str, rows: NDArray[np.intp], describe: Callable[[int], str], hint: str
) -> None:
    """Report the first offending rows of ``column`` individually and the rest as one summary."""
    first = [(f"{schema.STATES}:row {int(r)} column {column}", describe(int(r))) for r in rows[:MAX_REPORTED]]
    last = int(rows[-1]) if rows.size else 0
    out.limited(
        first,
        int(rows.size),
        hint,
        f"{schema.STATES}:column {column}",
        lambda rest: f"{rest} more offending row(s), {rows.size} in all (the last is row {last})",
    )


def _says(template: str, values: NDArray[np.float64]) -> Callable[[int], str]:
    """Describe row ``r`` by formatting ``template`` with ``v = values[r]``."""
    return lambda r: template.format(v=values[r])


def _check_states(out: ProblemCollector, root: Path, m: Manifest, robot: Robot | None) -> None:
    path = root / schema.STATES
    if not path.is_file():
        out.add(schema.STATES, "missing", "a bundle needs states.parquet (one row per frame)")
        return
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises many unrelated types for damaged files
        out.add(schema.STATES, f"unreadable parquet ({type(exc).__name__}: {exc})", "rewrite states.parquet")
        return
    grippers = [schema.gripper_column(a) for a in m.arms]
    value_columns = ["timestamp", "base_x", "base_y", "base_yaw", *m.joint_names, *grippers]
    expected = ["frame_index", *value_columns]
    for name in table.column_names:
        if name not in expected:
            out.add(
                f"{schema.STATES}:column {name}",
                "unexpected column (not a state column, manifest joint or gripper.<arm>)",
                "remove it, or add the joint/arm to the manifest",
            )
    columns: dict[str, NDArray[np.float64]] = {}
    for name in expected:
        if name not in table.column_names:
            out.add(
                f"{schema.STATES}:column {name}", "missing column", "write one float64 column per state value"
            )
            continue
        col_type = table.schema.field(name).type
        if not (pa.types.is_floating(col_type) or pa.types.is_integer(col_type)):
            out.add(f"{schema.STATES}:column {name}", f"type {col_type}, expected float64", "store numbers")
            continue
        columns[name] = column_as_float(table, name)
    if table.num_rows != m.n_frames:
        out.add(
            schema.STATES,
            f"has {table.num_rows} rows, manifest.n_frames is {m.n_frames}",
            "write exactly one row per frame (or fix n_frames)",
        )
    if "frame_index" in columns:
        fi = columns["frame_index"]
        bad = np.flatnonzero(fi != np.arange(fi.size))
        _report_rows(
            out,
            "frame_index",
            bad,
            lambda r: f"frame_index is {fi[r]:g}, expected {r}",
            "number rows 0..n_frames-1",
        )
    for name in value_columns:
        if name in columns:
            v = columns[name]
            bad = np.flatnonzero(~np.isfinite(v))
            _report_rows(out, name, bad, _says("value is {v}", v), "states must be finite numbers")
    if "timestamp" in columns:
        t = columns["timestamp"]
        with np.errstate(invalid="ignore"):
            step_ok = np.diff(t) > 0
        finite_pair = np.isfinite(t[1:]) & np.isfinite(t[:-1])
        bad = np.flatnonzero(finite_pair & ~step_ok) + 1
        _report_rows(
            out,
            "timestamp",
            bad,
            lambda r: f"timestamp {t[r]:.6f} s does not come after row {r - 1}'s {t[r - 1]:.6f} s",
            "timestamps must strictly increase",
        )
    if robot is not None:
        lower = dict(zip(robot.joint_names, robot.lower_limits, strict=True))
        upper = dict(zip(robot.joint_names, robot.upper_limits, strict=True))
        for name in m.joint_names:
            if name in columns and name in lower:
                v, lo, hi = columns[name], float(lower[name]), float(upper[name])
                bad = np.flatnonzero(np.isfinite(v) & ((v < lo - LIMIT_TOL) | (v > hi + LIMIT_TOL)))
                _report_rows(
                    out,
                    name,
                    bad,
                    _says(f"{{v:.6f}} is outside the URDF limits [{lo:.6f}, {hi:.6f}]", v),
                    "clip the recorded joints to the robot's limits or check the joint mapping/units",
                )
    for name in grippers:
        if name in columns:
            v = columns[name]
            bad = np.flatnonzero(np.isfinite(v) & ((v < -GRIPPER_TOL) | (v > 1 + GRIPPER_TOL)))
            _report_rows(
                out,
                name,
                bad,
                _says("gripper closure {v:.6f} is outside [0, 1]", v),
                "0 open .. 1 closed",
            )
