"""Teleoperation noise for scripted demos: band-limited tremor and drift (:func:`smooth_noise`). The motion
profiles the scripts are made of are :mod:`services.geometry.motion`."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def smooth_noise(
    rng: np.random.Generator, n: int, dim: int, sigma: float, cutoff_frames: float
) -> FloatArray:
    """Band-limited Gaussian noise (n, dim) with per-sample std ``sigma``: a teleoperator's tremor/drift.

    White noise filtered by a Gaussian kernel of std ``cutoff_frames`` and rescaled to ``sigma``.
    """
    if n == 0:
        return np.zeros((0, dim))
    pad = int(4 * cutoff_frames) + 1
    white = rng.normal(size=(n + 2 * pad, dim))
    k = np.exp(-0.5 * (np.arange(-pad, pad + 1) / max(cutoff_frames, 1e-6)) ** 2)
    k /= np.sqrt(np.sum(k**2))
    filt = np.stack([np.convolve(white[:, j], k, mode="same") for j in range(dim)], axis=1)[pad : pad + n]
    return sigma * filt
