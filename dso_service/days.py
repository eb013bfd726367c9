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
    split: Literal["train", "eval"],
    n_envs: int,
    episode: int,
    rng: np.random.Generator,
    pool: np.ndarray | None = None,
) -> np.ndarray:
    """Training: E distinct days of ``pool`` drawn by ``rng``; evaluation: the days of ``pool``
    in order, E per episode (the last episode wraps around to fill E; ``rng`` is not used).
    ``pool`` defaults to the profile year's training days, or its held-out test days."""
    profiles = load_profiles()
    if split == "train":
        days = profiles.train_days if pool is None else pool
        return rng.choice(days, size=n_envs, replace=False).astype(np.int64)
    days = np.asarray(profiles.test_days if pool is None else pool, dtype=np.int64)
    return days[(episode * n_envs + np.arange(n_envs)) % len(days)]


@dataclass(frozen=True)
class EpisodeDraw:
    """What the DSO announces of an episode: its day indices [E] and its sampling seed."""

    days: np.ndarray
    seed: int


def draw_episode(
    split: Literal["train", "eval"],
    n_envs: int,
    episode: int,
    rng: np.random.Generator,
    pool: np.ndarray | None = None,
) -> EpisodeDraw:
    """The days of ``episode_days`` and then the episode's seed, in the order the DSO's RNG
    draws them (so a simulator with the same seed sees the same days and seeds)."""
    days = episode_days(split, n_envs, episode, rng, pool)
    return EpisodeDraw(days, int(rng.integers(0, 2**31 - 1)))


def eval_episodes(n_envs: int) -> int:
    """Episodes needed to cover every held-out test day once with E days per episode."""
    return math.ceil(len(load_profiles().test_days) / n_envs)
