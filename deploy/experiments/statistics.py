"""Interval estimates over seeds for ``lcdm reproduce``'s tables, computed, not eyeballed.

Seeds are the unit of replication: each run's test days are averaged first, so a method is a
sample of one score per seed. Intervals are 95% percentile bootstrap intervals (as rliable
reports them), stratified by method: a two-method statistic resamples each method's seeds on
their own; a paired one resamples the seeds both methods ran. With one task (one scenario)
rliable's stratified bootstrap is this one, so ``scipy.stats.bootstrap`` serves it without
rliable's dependencies (arch, statsmodels, seaborn). The generator is seeded: a table
computed twice from the same runs is the same table.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import BaseModel
from scipy import stats

CONFIDENCE = 0.95
RESAMPLES = 10_000
RNG_SEED = 0
"""The bootstrap's generator seed (fixed: the same runs give the same intervals)."""

Verdict = Literal["better", "worse", "not resolved"]


class Estimate(BaseModel):
    """A point estimate and its 95% bootstrap interval (NaN where fewer than two seeds)."""

    value: float
    low: float
    high: float

    def contains(self, null: float) -> bool:
        """Whether the interval holds ``null`` (an interval not computed holds everything)."""
        return not (self.low > null or self.high < null)

    def cell(self, scale: float = 1.0, digits: int = 1) -> str:
        """``value [low, high]`` scaled (100 for percentages), ``value`` without an interval."""
        v, lo, hi = (f"{scale * x:.{digits}f}" for x in (self.value, self.low, self.high))
        return v if np.isnan(self.low) else f"{v} [{lo}, {hi}]"


def _bootstrap(
    samples: tuple[np.ndarray, ...], statistic: Callable[..., np.ndarray], paired: bool = False
) -> Estimate:
    """``statistic`` of ``samples`` with its percentile interval, each sample resampled on its
    own (or the pairs together when ``paired``)."""
    samples = tuple(np.asarray(s, dtype=float) for s in samples)
    value = float(statistic(*samples, axis=-1))
    if min(len(s) for s in samples) < 2:
        return Estimate(value=value, low=np.nan, high=np.nan)
    res = stats.bootstrap(
        samples,
        statistic,
        paired=paired,
        vectorized=True,
        n_resamples=RESAMPLES,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(RNG_SEED),
    )
    ci = res.confidence_interval
    return Estimate(value=value, low=float(ci.low), high=float(ci.high))


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def _iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle half (``trim_mean`` cutting 25% each end)."""
    return stats.trim_mean(x, 0.25, axis=axis)


def _improvement(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 over every pair of a seed of x and a seed of y."""
    x, y = np.moveaxis(x, axis, -1)[..., :, None], np.moveaxis(y, axis, -1)[..., None, :]
    return ((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1))


def mean(x: np.ndarray) -> Estimate:
    """The mean over seeds of one score per seed, with its interval."""
    return _bootstrap((x,), _mean)


def iqm(x: np.ndarray) -> Estimate:
    """The interquartile mean over seeds (robust to one outlying seed), with its interval."""
    return _bootstrap((x,), _iqm)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> Estimate:
    """The probability that a seed of x scores higher than a seed of y (ties count half),
    with its interval; 0.5 is no difference."""
    return _bootstrap((x, y), _improvement)


def paired_difference(x: np.ndarray, y: np.ndarray) -> Estimate:
    """Mean of x - y over [seeds, days] pairs of the same seed and day, with its interval: the
    days are averaged within each seed, the seeds resampled."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(
            f"paired_difference: x {x.shape} and y {y.shape} must be one [seeds, days]"
        )
    return _bootstrap(((x - y).mean(1),), _mean)


def verdict(improvement: Estimate, difference: Estimate) -> Verdict:
    """better / worse where both intervals exclude no difference (0.5, 0) on the same side;
    otherwise not resolved."""
    if improvement.low > 0.5 and difference.low > 0:
        return "better"
    if improvement.high < 0.5 and difference.high < 0:
        return "worse"
    return "not resolved"
