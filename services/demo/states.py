"""Per-frame robot state of a demo bundle (``states.parquet``).

Columns: ``frame_index`` (int64), ``timestamp`` (s, float64), ``base_x``,
``base_y`` (m) and ``base_yaw`` (rad) — the base frame in the odometry/world
frame, z up — then one float64 column per actuated joint (rad, or m for
prismatic joints) named as in ``Manifest.joint_names``, then one float64
column ``gripper.<arm>`` per arm (closure, 0 open .. 1 closed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from services.demo.schema import STATE_COLUMNS, gripper_column

FloatArray = NDArray[np.float64]

GRIPPER_PREFIX = "gripper."


class StatesError(ValueError):
    """A states table is malformed (missing column, wrong shape, non-numeric data)."""


@dataclass
class StatesTable:
    """Robot state per frame.

    ``timestamps`` (N,) s; ``base`` (N, 3) ``[x, y, yaw]`` of the base in the world
    frame (m, m, rad); ``joints`` (N, J) in ``joint_names`` order; ``grippers`` maps
    an arm name to its (N,) closure in [0, 1].
    """

    joint_names: list[str]
    timestamps: FloatArray
    base: FloatArray
    joints: FloatArray
    grippers: dict[str, FloatArray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        n = self.timestamps.shape[0]
        self.base = np.asarray(self.base, dtype=np.float64)
        self.joints = np.asarray(self.joints, dtype=np.float64)
        self.joint_names = list(self.joint_names)
        if self.base.shape != (n, 3):
            raise StatesError(f"base must have shape ({n}, 3), got {self.base.shape}")
        if self.joints.shape != (n, len(self.joint_names)):
            raise StatesError(
                f"joints must have shape ({n}, {len(self.joint_names)}), got {self.joints.shape}"
            )
        if len(set(self.joint_names)) != len(self.joint_names):
            raise StatesError("joint_names has duplicates")
        grippers = {}
        for arm, values in self.grippers.items():
            arr = np.asarray(values, dtype=np.float64).reshape(-1)
            if arr.shape != (n,):
                raise StatesError(f"gripper {arm!r} must have shape ({n},), got {arr.shape}")
            grippers[arm] = arr
        self.grippers = grippers

    @property
    def n_frames(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def arms(self) -> list[str]:
        return list(self.grippers)

    def to_arrow(self) -> pa.Table:
        """The table with the ``states.parquet`` columns, in canonical order."""
        cols: dict[str, pa.Array] = {
            "frame_index": pa.array(np.arange(self.n_frames, dtype=np.int64)),
            "timestamp": pa.array(self.timestamps),
            "base_x": pa.array(self.base[:, 0]),
            "base_y": pa.array(self.base[:, 1]),
            "base_yaw": pa.array(self.base[:, 2]),
        }
        for j, name in enumerate(self.joint_names):
            cols[name] = pa.array(np.ascontiguousarray(self.joints[:, j]))
        for arm, values in self.grippers.items():
            cols[gripper_column(arm)] = pa.array(values)
        return pa.table(cols)

    @staticmethod
    def from_arrow(
        table: pa.Table, joint_names: list[str] | None = None, arms: list[str] | None = None
    ) -> StatesTable:
        """Inverse of :meth:`to_arrow`.

        Without ``joint_names``/``arms`` every non-reserved column is a joint and
        every ``gripper.<arm>`` column a gripper, in file order. Raises
        :class:`StatesError` when a column is missing or not numeric.
        """
        names = table.column_names
        if joint_names is None:
            joint_names = [c for c in names if c not in STATE_COLUMNS and not c.startswith(GRIPPER_PREFIX)]
        if arms is None:
            arms = [c[len(GRIPPER_PREFIX) :] for c in names if c.startswith(GRIPPER_PREFIX)]
        wanted = [
            "timestamp",
            "base_x",
            "base_y",
            "base_yaw",
            *joint_names,
            *(gripper_column(a) for a in arms),
        ]
        missing = [c for c in wanted if c not in names]
        if missing:
            raise StatesError(f"missing column(s): {', '.join(missing)}")

        def col(name: str) -> FloatArray:
            return column_as_float(table, name)

        return StatesTable(
            joint_names=list(joint_names),
            timestamps=col("timestamp"),
            base=np.stack([col("base_x"), col("base_y"), col("base_yaw")], axis=1)
            if table.num_rows
            else np.zeros((0, 3)),
            joints=np.stack([col(n) for n in joint_names], axis=1)
            if joint_names and table.num_rows
            else np.zeros((table.num_rows, len(joint_names))),
            grippers={a: col(gripper_column(a)) for a in arms},
        )

    def write_parquet(self, path: Path) -> None:
        pq.write_table(self.to_arrow(), path, compression="zstd")

    @staticmethod
    def read_parquet(
        path: Path, joint_names: list[str] | None = None, arms: list[str] | None = None
    ) -> StatesTable:
        return StatesTable.from_arrow(pq.read_table(path), joint_names, arms)


def column_as_float(table: pa.Table, name: str) -> FloatArray:
    """Column ``name`` as float64 with nulls as NaN; :class:`StatesError` if it is not numeric."""
    column = table.column(name)
    if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise StatesError(f"column {name!r} has type {column.type}, expected float64")
    column = pc.cast(column, pa.float64())
    return np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
