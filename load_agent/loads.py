"""Aggregated flexible loads (1)-(7): parameters, hourly settlement and the transferable state.

One aggregated load i at bus n_i consumes (6)::

    P_load = P_uc + alpha * P_a_max + o * P_tr,    alpha in [0, 1] (1),  o in {0, 1} (2)

with a concave utility of the adjustable part a P_a^2 + b P_a (5), a daily carbon allowance (7),
and a transferable load that runs Delta_i contiguous hours exactly once a day (3)-(4).
``LoadState`` enforces (3)-(4) by construction with a feasibility mask over o.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class LoadParams(BaseModel):
    """One aggregated flexible load, private to its agent."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    agent_id: str = Field(description="the agent's bus name, e.g. '12'")
    p_uc_mw: float = Field(gt=0, description="MW of the uncontrollable series at 1.0 p.u.")
    p_a_max_mw: float = Field(ge=0, description="adjustable load at alpha = 1 (1), MW")
    util_a: float = Field(lt=0, description="quadratic utility coefficient (5), $/MW^2h, < 0")
    util_b: float = Field(gt=0, description="linear utility coefficient (5), $/MWh, > 0")
    p_tr_mw: float = Field(ge=0, description="transferable load power when on (2), MW")
    delta_h: int = Field(ge=1, le=24, description="contiguous run length Delta_i (3)-(4), h")
    default_start_h: int = Field(ge=0, le=23, description="start hour without flexibility")
    allowance_t: float = Field(gt=0, description="daily carbon allowance (7), t")

    @model_validator(mode="after")
    def _default_run_fits(self) -> LoadParams:
        if self.default_start_h + self.delta_h > 24:
            raise ValueError(
                f"default run {self.default_start_h}+{self.delta_h} h does not fit in a day"
            )
        return self


def _column(params: LoadParams | Sequence[LoadParams], name: str) -> np.ndarray | float:
    """One parameter: a scalar (one load) or an [n_loads] array (broadcasts over the last axis)."""
    if isinstance(params, LoadParams):
        return float(getattr(params, name))
    return np.array([getattr(p, name) for p in params], dtype=float)


def utility(p_a_mw: np.ndarray, params: LoadParams | Sequence[LoadParams]) -> np.ndarray:
    """Hourly utility a P_a^2 + b P_a of the adjustable load (5), $; loads on the last axis."""
    p_a = np.asarray(p_a_mw, dtype=float)
    return _column(params, "util_a") * p_a**2 + _column(params, "util_b") * p_a


def load_mw(
    uc_mw: np.ndarray,
    alpha: np.ndarray,
    o: np.ndarray,
    params: LoadParams | Sequence[LoadParams],
) -> tuple[np.ndarray, np.ndarray]:
    """(P_a, P_load) in MW: the adjustable load alpha P_a_max (1) and the demand
    P_uc + P_a + o P_tr (6) of one hour; loads on the last axis."""
    p_a = np.asarray(alpha, dtype=float) * _column(params, "p_a_max_mw")
    return p_a, np.asarray(uc_mw, dtype=float) + p_a + np.asarray(o) * _column(params, "p_tr_mw")


def masked(o: np.ndarray, forced_on: np.ndarray, free: np.ndarray) -> np.ndarray:
    """The on/off decisions the feasibility mask allows (3)-(4): ``o`` where it is free, the
    forced value (``forced_on``, else off) elsewhere; int64 in {0, 1}."""
    return np.where(free, o, forced_on).astype(np.int64)


def settle(
    p_load_mw: np.ndarray,
    p_a_mw: np.ndarray,
    dlmp_usd_per_mwh: np.ndarray,
    ci_t_per_mwh: np.ndarray,
    params: LoadParams | Sequence[LoadParams],
) -> tuple[np.ndarray, np.ndarray]:
    """Reward and cost of one hour: (utility - DLMP * P_load in $, ci * P_load in t) (5), (7)."""
    p_load = np.asarray(p_load_mw, dtype=float)
    reward = utility(p_a_mw, params) - np.asarray(dlmp_usd_per_mwh, dtype=float) * p_load
    return reward, np.asarray(ci_t_per_mwh, dtype=float) * p_load


class LoadState:
    """Transferable-load state and cumulative emission of n loads over E parallel days.

    Mask over o at hour t (so (3)-(4) hold by construction):
    - started and fewer than Delta hours done: forced on (the run is contiguous);
    - started and Delta hours done: forced off (never twice a day);
    - not started and hours left == Delta: forced on (last chance to fit the run);
    - otherwise free.
    """

    def __init__(self, params: Sequence[LoadParams], n_envs: int, horizon: int = 24) -> None:
        self.params = list(params)
        self.delta = np.array([p.delta_h for p in self.params], dtype=np.int64)
        self.horizon = horizon
        if np.any(self.delta > horizon):
            raise ValueError(f"a run length {self.delta.max()} h exceeds the horizon {horizon} h")
        shape = (n_envs, len(self.params))
        self.t = 0
        self.started = np.zeros(shape, dtype=bool)
        self.hours_done = np.zeros(shape, dtype=np.int64)
        self.cum_emission_t = np.zeros(shape, dtype=float)

    @property
    def running(self) -> np.ndarray:
        """[E, n] the transferable load is mid-run (started, not yet Delta hours)."""
        return self.started & (self.hours_done < self.delta)

    @property
    def hours_left(self) -> int:
        """Hours left in the day including the current one."""
        return self.horizon - self.t

    def mask(self) -> tuple[np.ndarray, np.ndarray]:
        """(forced_on, free), both [E, n] bool, for the current hour; forced off is neither."""
        forced_on = self.running | (~self.started & (self.hours_left == self.delta))
        free = ~self.started & (self.hours_left > self.delta)
        return forced_on, free

    def starts_left(self) -> np.ndarray:
        """[E, n] the hours at which the run can still start, this one included (0 once
        started): o is free where there are at least 2, forced on at the last chance (1)."""
        left = np.maximum(self.hours_left - self.delta + 1, 0)
        return np.where(self.started, 0, left).astype(np.int64)

    def default_schedule(self) -> np.ndarray:
        """[E, n] o of the inflexible Case I: on during [default_start, default_start + Delta)."""
        start = np.array([p.default_start_h for p in self.params])
        on = (self.t >= start) & (self.t < start + self.delta)
        return np.broadcast_to(on, self.started.shape).astype(np.int64)

    def step(self, o: np.ndarray) -> None:
        """Apply this hour's on/off decisions (must respect ``mask``) and advance the hour."""
        if self.t >= self.horizon:
            raise RuntimeError("the day is over: no hour left to step")
        o = np.asarray(o).astype(bool)
        forced_on, free = self.mask()
        if np.any(forced_on & ~o) or np.any(~forced_on & ~free & o):
            raise ValueError(f"hour {self.t}: on/off decisions violate the feasibility mask")
        self.started |= o
        self.hours_done += o
        self.t += 1

    def add_emission(self, cost_t: np.ndarray) -> None:
        """Accumulate settled emission (t) of the last hour."""
        self.cum_emission_t += np.asarray(cost_t, dtype=float)
