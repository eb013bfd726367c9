"""Which days of the profile year an episode runs, and its sampling seed, for the DSO process
and the in-process simulator alike: E distinct training days drawn by the DSO's RNG, or the
held-out test days in order; then the episode's seed (``EpisodeStart.seed``) from the same RNG.
``split_days`` names the year's splits, validation days included (a fixed set of training
days: the learning curves of ``lcdm simulate --validate-every`` and the PettingZoo env's)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dso_service.profiles import load_profiles

Split = Literal["train", "validation", "test"]
VALIDATION_EVERY = 6
"""Every sixth training day (from the fourth) is a validation day: 52, like the test days."""


def split_days(split: Split, hold_out_validation: bool = True) -> np.ndarray:
    """The profile year's days of ``split``: the held-out test days, the validation days
    (``VALIDATION_EVERY``-th training days), or the training days less those (all of them
    with ``hold_out_validation=False``, when there is no validation split)."""
    profiles = load_profiles()
    train = np.asarray(profiles.train_days, dtype=np.int64)
    validation = train[VALIDATION_EVERY // 2 :: VALIDATION_EVERY]
    if split == "test":
        return np.asarray(profiles.test_days, dtype=np.int64)
    if not hold_out_validation:
        if split == "validation":
            raise ValueError("split 'validation' needs hold_out_validation=True")
        return train
    return validation if split == "validation" else np.setdiff1d(train, validation)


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
