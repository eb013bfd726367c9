"""Which days of the profile year an episode runs, for the DSO process, the launcher and the
in-process simulator alike: E distinct training days drawn by the DSO's RNG, or the held-out
test days in order."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from dso_service.profiles import load_profiles


def episode_days(
    split: Literal["train", "eval"], n_envs: int, episode: int, rng: np.random.Generator
) -> np.ndarray:
    """Training: E distinct training days drawn by ``rng``; evaluation: the held-out test days
    in order, E per episode (the last episode wraps around to fill E; ``rng`` is not used)."""
    profiles = load_profiles()
    if split == "train":
        return rng.choice(profiles.train_days, size=n_envs, replace=False).astype(np.int64)
    test = np.asarray(profiles.test_days, dtype=np.int64)
    return test[(episode * n_envs + np.arange(n_envs)) % len(test)]


def eval_episodes(n_envs: int) -> int:
    """Episodes needed to cover every held-out test day once with E days per episode."""
    return math.ceil(len(load_profiles().test_days) / n_envs)
