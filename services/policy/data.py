"""A WANDA dataset read back for policy training, through our own LeRobot reader.

:func:`load_episodes` reads every episode of a LeRobot dataset (v2.x or v3.0,
:func:`services.demo.lerobot_dataset.open_episode`) into arrays: ``observation.state``, ``action`` and
``observation.environment_state`` with their names, as :mod:`services.packaging.episodes` lays them out.
``lerobot`` itself cannot be installed next to our torch pin, so this is the compact path a state-based policy
uses; videos are not decoded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from services.demo.lerobot_dataset import open_episode
from services.packaging.features import ACTION_KEY, ENV_STATE_KEY, STATE_KEY

FloatArray = NDArray[np.float64]


class PolicyDataError(ValueError):
    """The dataset cannot train this policy; the message says why."""


@dataclass(frozen=True)
class EpisodeArrays:
    """One episode's vectors, frame ``i`` at ``i / fps``."""

    state: FloatArray  # (N, S)
    action: FloatArray  # (N, A)
    environment_state: FloatArray  # (N, E)


@dataclass(frozen=True)
class PolicyDataset:
    """The episodes of one dataset and the names of their vectors' dimensions."""

    fps: float
    state_names: list[str]
    action_names: list[str]
    environment_names: list[str]
    episodes: list[EpisodeArrays]

    @property
    def frames(self) -> int:
        return sum(len(e.state) for e in self.episodes)


def load_episodes(root: Path) -> PolicyDataset:
    """Every episode of the LeRobot dataset at ``root`` (module docstring); it must carry an environment
    state (:class:`PolicyDataError` otherwise)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    if ENV_STATE_KEY not in info.get("features", {}):
        raise PolicyDataError(
            f"{root}: no {ENV_STATE_KEY} feature; a state-based policy needs the task objects' poses "
            "(datasets packaged by WANDA carry them)"
        )
    n = int(info["total_episodes"])
    if n < 1:
        raise PolicyDataError(f"{root}: the dataset has no episodes")
    episodes = []
    names: tuple[list[str], list[str], list[str]] | None = None
    for k in range(n):
        ep = open_episode(root, k)
        if names is None:
            names = (
                ep.feature_names(STATE_KEY),
                ep.feature_names(ACTION_KEY),
                ep.feature_names(ENV_STATE_KEY),
            )
        episodes.append(
            EpisodeArrays(
                ep.feature_values(STATE_KEY), ep.feature_values(ACTION_KEY), ep.feature_values(ENV_STATE_KEY)
            )
        )
    assert names is not None
    return PolicyDataset(float(info["fps"]), names[0], names[1], names[2], episodes)
