"""Going over a carbon allowance (7), counted both ways, each named by its definition.

The paper's violation rate is the excess of the mean emission over the allowance, relative to
it: a day under offsets a day over. The safe-RL count (cost rate) looks at every day: the
share of (agent-)days over their allowance and their mean relative excess, where a day under
counts 0 and offsets nothing. Every table, log and metrics file computes them here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

AT_ALLOWANCE_T = 1e-9
"""A day within this (t) of its allowance is at it, not over (a plan held to the allowance by
a solver lands on it up to the solver's tolerance)."""


def violation_rate(emission_t: ArrayLike, allowance_t: float) -> float:
    """The paper's violation rate: max(0, mean emission - allowance) / allowance."""
    return max(0.0, float(np.mean(emission_t)) - allowance_t) / allowance_t


def days_over(emission_t: ArrayLike, allowance_t: ArrayLike) -> float:
    """The share of days (every element of ``emission_t``) over their allowance (broadcast)."""
    return float((np.asarray(emission_t) > np.asarray(allowance_t) + AT_ALLOWANCE_T).mean())


def mean_excess(emission_t: ArrayLike, allowance_t: ArrayLike) -> float:
    """The mean over days of each day's relative excess max(0, e - allowance) / allowance."""
    allowance = np.asarray(allowance_t, dtype=float)
    return float((np.clip(np.asarray(emission_t) - allowance, 0, None) / allowance).mean())
