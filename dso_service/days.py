"""Which days of the profile year an episode runs, and its sampling seed, for the DSO process
and the in-process simulator alike: E distinct training days drawn by the DSO's RNG, or the
held-out test days in order; then the episode's seed (``EpisodeStart.seed``) from the same RNG."""

from __future__ import annotations

import math
from dataclasses import dataclass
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


@dataclass(frozen=True)
class EpisodeDraw:
    """What the DSO announces of an episode: its day indices [E] and its sampling seed."""

    days: np.ndarray
    seed: int


def draw_episode(
    split: Literal["train", "eval"], n_envs: int, episode: int, rng: np.random.Generator
) -> EpisodeDraw:
    """The days of ``episode_days`` and then the episode's seed, in the order the DSO's RNG
    draws them (so a simulator with the same seed sees the same days and seeds)."""
    days = episode_days(split, n_envs, episode, rng)
    return EpisodeDraw(days, int(rng.integers(0, 2**31 - 1)))


def eval_episodes(n_envs: int) -> int:
    """Episodes needed to cover every held-out test day once with E days per episode."""
    return math.ceil(len(load_profiles().test_days) / n_envs)
