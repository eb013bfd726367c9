"""Perfect-foresight reference: each agent's best day plan knowing its bus's prices in advance.

For a day, agent i knows the hourly DLMP d_t and carbon intensity c_t at its bus and its own
uncontrollable load u_t. As a price-taker it maximises (5) over the day::

    max  sum_t a p_t^2 + b p_t - d_t (u_t + p_t + o_t P_tr)
    s.t. 0 <= p_t <= P_a_max (1),  o the contiguous run of Delta hours (2)-(4),
         sum_t c_t (u_t + p_t + o_t P_tr) <= allowance (7)  (omitted for Case II's ceiling)

For a fixed start the problem in p is a separable concave QP with one linear constraint; its
KKT conditions give p_t(lambda) = clip((b - d_t - lambda c_t) / (-2a), 0, P_a_max), with the
multiplier lambda >= 0 found by bisection (the emission is non-increasing in lambda). The
start is chosen by enumerating every feasible one. The prices come from clearing the day's
Case I demand through the DSO's real OPF; ``oracle`` then re-clears the plans and re-plans at
the new prices until the plans stop changing (a fixed point) or ``max_rounds`` is reached, and
settles the final plans at the prices of their own clearing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from deploy.experiments.market import RealMarket
from dso_service.market import clear_hour, hour_inputs
from load_agent.loads import LoadParams, settle

CHUNK_DAYS = 13
"""Days per batched OPF: an ieee123 block of 52 days took 8-10 GB (the OOM killer took it)."""
BISECTION_STEPS = 60
"""Halvings of the multiplier bracket: 2^-60 of its width, far below any $ or t resolution."""


@dataclass(frozen=True)
class DayTrace:
    """Cleared results of E days at the agent buses [E, T, A] and every bus's voltage."""

    dlmp_usd_per_mwh: np.ndarray
    ci_t_per_mwh: np.ndarray
    v_pu: np.ndarray  # [E, T, n_bus]
    ok: np.ndarray  # [E, T] the OPF reported "optimal"


class Clearing(RealMarket):
    """The DSO's clearing of a scenario's whole days with given agent demand (no learners)."""

    def uc_mw(self, days: Sequence[int]) -> np.ndarray:
        """[E, T, A] every agent's uncontrollable load on ``days`` (its own meter data)."""
        return self.uc_year[np.asarray(days, dtype=np.int64), : self.horizon]

    def clear_days(self, days: Sequence[int], demand_mw: np.ndarray) -> DayTrace:
        """Clear ``demand_mw`` [E, T, A] hour by hour, one batched OPF per hour and chunk of at
        most ``CHUNK_DAYS`` days (the block problem's memory grows with its size)."""
        days = np.asarray(days, dtype=np.int64)
        n_e, n_t, n_a = demand_mw.shape
        dlmp, ci = np.zeros((n_e, n_t, n_a)), np.zeros((n_e, n_t, n_a))
        v = np.zeros((n_e, n_t, self.grid.n_bus))
        ok = np.zeros((n_e, n_t), dtype=bool)
        for lo in range(0, n_e, CHUNK_DAYS):
            rows = slice(lo, min(lo + CHUNK_DAYS, n_e))
            for t in range(n_t):
                hour = hour_inputs(self.grid, self.profiles, days[rows], t)
                out = clear_hour(
                    self.opf,
                    self.grid,
                    hour,
                    self.agent_bus,
                    demand_mw[rows, t],
                    self.scn.agent_power_factor,
                )
                dlmp[rows, t], ci[rows, t] = out.dlmp_usd_per_mwh, out.ci_t_per_mwh
                v[rows, t] = [r.v_pu for r in out.results]
                ok[rows, t] = [r.status == "optimal" for r in out.results]
        return DayTrace(dlmp, ci, v, ok)


@dataclass(frozen=True)
class Plans:
    """Day plans of A agents over E days: adjustable power and transferable on/off [E, T, A]."""

    p_a_mw: np.ndarray
    o: np.ndarray

    def demand_mw(self, uc_mw: np.ndarray, loads: Sequence[LoadParams]) -> np.ndarray:
        """[E, T, A] total demand (6)."""
        return uc_mw + self.p_a_mw + self.o * np.array([p.p_tr_mw for p in loads])


def case1_plans(loads: Sequence[LoadParams], n_days: int, horizon: int = 24) -> Plans:
    """Case I: adjustable load at alpha = 1 every hour, transferable at its default start."""
    t = np.arange(horizon)[:, None]
    start = np.array([p.default_start_h for p in loads])
    delta = np.array([p.delta_h for p in loads])
    o = ((t >= start) & (t < start + delta)).astype(float)
    p_a = np.broadcast_to(np.array([p.p_a_max_mw for p in loads]), o.shape)
    return Plans(np.repeat(p_a[None], n_days, 0), np.repeat(o[None], n_days, 0))


def adjustable_plan(
    load: LoadParams, dlmp: np.ndarray, ci: np.ndarray, budget_t: np.ndarray | None
) -> np.ndarray:
    """Best adjustable power p [..., T] given prices [..., T] and emission budgets [...] (t)
    for p alone (None: no allowance). A negative budget gets p = 0 (the least it can emit)."""
    a, b, p_max = load.util_a, load.util_b, load.p_a_max_mw

    def p_of(lam: np.ndarray) -> np.ndarray:
        return np.clip((b - dlmp - lam[..., None] * ci) / (-2.0 * a), 0.0, p_max)

    zero = np.zeros(dlmp.shape[:-1])
    p = p_of(zero)
    if budget_t is None:
        return p
    budget = np.asarray(budget_t, dtype=float)
    over = (ci * p).sum(-1) > budget
    if not over.any():
        return p
    # every p_t is 0 once lambda c_t >= b - d_t: that bounds the multiplier
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(ci > 0, (b - dlmp) / ci, 0.0)
    lo, hi = zero.copy(), np.maximum(ratio.max(-1), 0.0) + 1.0
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        fits = (ci * p_of(mid)).sum(-1) <= budget
        hi, lo = np.where(fits, mid, hi), np.where(fits, lo, mid)
    return np.where(over[..., None], p_of(hi), p)


def best_plans(
    loads: Sequence[LoadParams],
    uc_mw: np.ndarray,
    trace: DayTrace,
    constrained: bool = True,
) -> Plans:
    """Each agent's perfect-foresight plan [E, T, A] as a price-taker at ``trace``'s prices:
    the adjustable QP for every feasible start, the start with the highest profit among those
    that meet the allowance (the least-emitting one if none does)."""
    n_e, n_t, n_a = uc_mw.shape
    p_a, o = np.zeros((n_e, n_t, n_a)), np.zeros((n_e, n_t, n_a))
    for i, load in enumerate(loads):
        d, c, u = trace.dlmp_usd_per_mwh[:, :, i], trace.ci_t_per_mwh[:, :, i], uc_mw[:, :, i]
        starts = np.arange(n_t - load.delta_h + 1)
        t = np.arange(n_t)
        on = ((t >= starts[:, None]) & (t < starts[:, None] + load.delta_h)).astype(float)  # [S, T]
        fixed_mw = u[:, None, :] + on[None] * load.p_tr_mw  # [E, S, T]
        fixed_t = (c[:, None, :] * fixed_mw).sum(-1)  # [E, S]
        budget = load.allowance_t - fixed_t if constrained else None
        dd, cc = (
            np.broadcast_to(d[:, None], fixed_mw.shape),
            np.broadcast_to(c[:, None], fixed_mw.shape),
        )
        p = adjustable_plan(load, dd, cc, budget)
        reward, cost = settle(fixed_mw + p, p, dd, cc, load)
        profit, emission = reward.sum(-1), cost.sum(-1)  # [E, S]
        feasible = (
            emission <= load.allowance_t + 1e-9 if constrained else np.ones_like(profit, bool)
        )
        score = np.where(feasible, profit, -np.inf)
        pick = np.where(feasible.any(-1), score.argmax(-1), emission.argmin(-1))  # [E]
        rows = np.arange(n_e)
        p_a[:, :, i], o[:, :, i] = p[rows, pick], on[pick]
    return Plans(p_a, o)


@dataclass(frozen=True)
class Outcome:
    """Plans cleared through the OPF and settled at their own prices: profit and emission
    [E, A] ($, t), the trace, and how many re-planning rounds it took."""

    plans: Plans
    trace: DayTrace
    profit_usd: np.ndarray
    emission_t: np.ndarray
    rounds: int
    converged: bool


def settle_plans(
    clearing: Clearing, days: Sequence[int], uc_mw: np.ndarray, plans: Plans
) -> tuple[DayTrace, np.ndarray, np.ndarray]:
    """Clear ``plans`` and settle each agent-day: (trace, profit [E, A] $, emission [E, A] t)."""
    loads = clearing.scn.agents
    trace = clearing.clear_days(days, plans.demand_mw(uc_mw, loads))
    reward, cost = settle(
        plans.demand_mw(uc_mw, loads),
        plans.p_a_mw,
        trace.dlmp_usd_per_mwh,
        trace.ci_t_per_mwh,
        loads,
    )
    return trace, reward.sum(1), cost.sum(1)


def case1(clearing: Clearing, days: Sequence[int]) -> Outcome:
    """The inflexible Case I cleared and settled."""
    uc = clearing.uc_mw(days)
    plans = case1_plans(clearing.scn.agents, len(days), clearing.scn.horizon)
    trace, profit, emission = settle_plans(clearing, days, uc, plans)
    return Outcome(plans, trace, profit, emission, 0, True)


def oracle(
    clearing: Clearing,
    days: Sequence[int],
    constrained: bool = True,
    max_rounds: int = 4,
    tol_mw: float = 1e-4,
    case1_trace: DayTrace | None = None,
) -> Outcome:
    """Perfect-foresight plans on ``days``: planned at the Case I prices (``case1_trace`` if
    the caller has cleared Case I already), then re-planned at the prices their own clearing
    gives until no agent's demand moves by more than ``tol_mw``."""
    uc = clearing.uc_mw(days)
    loads = clearing.scn.agents
    trace = case1_trace if case1_trace is not None else case1(clearing, days).trace
    plans = best_plans(loads, uc, trace, constrained)
    trace, profit, emission = settle_plans(clearing, days, uc, plans)
    for rounds in range(1, max_rounds + 1):
        new = best_plans(loads, uc, trace, constrained)
        moved = np.abs(new.demand_mw(uc, loads) - plans.demand_mw(uc, loads)).max()
        if moved <= tol_mw:
            return Outcome(plans, trace, profit, emission, rounds, True)
        plans = new
        trace, profit, emission = settle_plans(clearing, days, uc, plans)
    return Outcome(plans, trace, profit, emission, max_rounds, False)
