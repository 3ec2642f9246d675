"""Run-length encoding of binary masks (the ``.rle.json`` mask format).

Runs are row-major (C order) and start with a background run, which is 0 when
the first pixel belongs to the object: ``[bg, fg, bg, fg, ...]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

BoolImage = NDArray[np.bool_]


def rle_encode(mask: BoolImage) -> list[int]:
    """Row-major run lengths of a boolean HxW mask, starting with a (possibly empty) background run."""
    flat = np.asarray(mask, dtype=bool).ravel()
    if flat.size == 0:
        return [0]
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], changes, [flat.size]))
    counts = np.diff(bounds)
    if flat[0]:
        counts = np.concatenate(([0], counts))
    return [int(c) for c in counts]


def rle_decode(counts: list[int], height: int, width: int) -> BoolImage:
    """Inverse of :func:`rle_encode`; raises ``ValueError`` if the runs do not cover ``height * width``."""
    runs = np.asarray(counts, dtype=np.int64)
    if runs.ndim != 1 or np.any(runs < 0):
        raise ValueError("run lengths must be a flat list of non-negative integers")
    if int(runs.sum()) != height * width:
        raise ValueError(f"run lengths sum to {int(runs.sum())}, expected {height * width}")
    values = (np.arange(runs.size) % 2).astype(bool)
    return np.repeat(values, runs).reshape(height, width)
