"""In-process test harness: a synthetic price-and-intensity model driving learners (tests only).

Neither the OPF nor the bus: each hour the "grid" clears all agents' demands with

    dlmp_j = price_t * (1 + 0.03 j) + K_DLMP * (D_t - D_REF)        ($/MWh, j = agent index)
    ci_j   = grid_ci_t + K_CI * D_t                                  (t/MWh)

where D_t is the total agent demand (MW). The daily shapes (in ``SyntheticGrid``) have cheap,
clean midday hours (solar) and an expensive, dirty evening peak; days differ by seeded noise.
``SyntheticGrid`` is a ``load_agent.episode_loop.Market``: ``run`` drives learners through it
with the package's episode loop (the agent process's API, consensus (53) after training
episodes).

Loads (``harness_loads``): the ieee33 agents at buses 12, 17, 19, 22, 25 with Table I's
Delta = [4, 3, 5, 3, 4] h and the paper's total allowance of 4.25 t/day split in proportion to
size. p_uc 0.16-0.24 MW, p_a_max 0.18-0.26 MW, p_tr 0.10-0.18 MW, util_a -220..-340 $/MW^2h,
util_b 170..230 $/MWh. With these (default starts, mean over 200 days) each agent's emission
is 0.43-0.52 of its allowance at alpha = 0, 0.77-0.86 at alpha = 0.5 (about the initial random
policy) and 1.14-1.22 at alpha = 1, which is roughly where an unconstrained agent goes (the
marginal utility stays above the price for most hours), so the allowance binds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from load_agent.episode_loop import EpisodeLog, run_days
from load_agent.learner_interface import AgentLearner
from load_agent.loads import LoadParams
from load_agent.observation import ObservedClearing, PublicInputs, public_inputs

HORIZON = 24
N_RES = 2
K_DLMP = 12.0
D_REF = 2.5
K_CI = 0.0085
AGENT_IDS = ("12", "17", "19", "22", "25")
RING = tuple((AGENT_IDS[k], AGENT_IDS[(k + 1) % 5]) for k in range(5))
TOTAL_ALLOWANCE_T = 4.25


def harness_loads() -> list[LoadParams]:
    """The five ieee33 agents with parameters chosen so the allowance binds (module docstring)."""
    p_uc = np.array([0.20, 0.16, 0.24, 0.18, 0.22])
    p_a = np.array([0.22, 0.18, 0.26, 0.20, 0.24])
    p_tr = np.array([0.14, 0.10, 0.18, 0.12, 0.16])
    util_a = np.array([-280.0, -220.0, -340.0, -250.0, -300.0])
    util_b = np.array([200.0, 170.0, 230.0, 185.0, 215.0])
    delta = [4, 3, 5, 3, 4]
    start = [18, 8, 17, 19, 9]
    size = p_uc + p_a
    allowance = TOTAL_ALLOWANCE_T * size / size.sum()
    return [
        LoadParams(
            agent_id=AGENT_IDS[k],
            p_uc_mw=p_uc[k],
            p_a_max_mw=p_a[k],
            util_a=util_a[k],
            util_b=util_b[k],
            p_tr_mw=p_tr[k],
            delta_h=delta[k],
            default_start_h=start[k],
            allowance_t=float(allowance[k]),
        )
        for k in range(5)
    ]


@dataclass(frozen=True)
class Days:
    """E synthetic days: forecasts [E, T] (res [E, T, R]) and uncontrollable load [E, T, A] MW."""

    price_usd_per_mwh: np.ndarray
    grid_ci_t_per_mwh: np.ndarray
    res_avail_mw: np.ndarray
    uc_mw: np.ndarray
    seed: int | None = None


class SyntheticGrid:
    """Daily shapes with seeded day-to-day noise and the linear clearing rule above."""

    def __init__(self, loads: Sequence[LoadParams], ci_scale: float = 1.0) -> None:
        self.loads = list(loads)
        self.agent_ids = [p.agent_id for p in self.loads]
        self.horizon = HORIZON
        h = np.arange(HORIZON, dtype=float)
        solar = np.clip(np.sin(np.pi * (h - 6.0) / 12.0), 0.0, None)
        evening = np.exp(-(((h - 19.0) / 2.5) ** 2))
        morning = np.exp(-(((h - 9.0) / 2.5) ** 2))
        self.price_shape = 50.0 + 20.0 * morning + 35.0 * evening - 15.0 * solar
        self.ci_shape = ci_scale * (0.10 - 0.05 * solar + 0.025 * evening)
        self.solar = solar
        self.uc_shape = 0.6 + 0.25 * morning + 0.45 * evening
        self.p_uc = np.array([p.p_uc_mw for p in self.loads])

    def sample_days(self, rng: np.random.Generator, n_envs: int) -> Days:
        e = (n_envs, 1)
        price_usd_per_mwh = self.price_shape * (1 + 0.1 * rng.standard_normal(e))
        price_usd_per_mwh = price_usd_per_mwh + 3.0 * rng.standard_normal((n_envs, HORIZON))
        ci = self.ci_shape * (1 + 0.1 * rng.standard_normal(e))
        pv = 0.5 * self.solar * rng.uniform(0.5, 1.0, e)
        wind = 0.3 * rng.uniform(0.3, 1.0, (n_envs, HORIZON))
        uc = (
            self.uc_shape[None, :, None]
            * self.p_uc
            * (1 + 0.05 * rng.standard_normal((n_envs, HORIZON, len(self.loads))))
        )
        return Days(price_usd_per_mwh, ci, np.stack([pv, wind], axis=-1), uc)

    def inputs(self, days: Days, t: int, last: ObservedClearing | None) -> PublicInputs:
        n_agents = len(self.agent_ids)
        return public_inputs(
            t,
            days.price_usd_per_mwh[:, t],
            days.grid_ci_t_per_mwh[:, t],
            days.res_avail_mw[:, t],
            last,
            n_agents,
        )

    def clear(self, days: Days, t: int, demand_mw: np.ndarray) -> ObservedClearing:
        total = demand_mw.sum(axis=1, keepdims=True)
        bus = 1.0 + 0.03 * np.arange(demand_mw.shape[1])
        dlmp = days.price_usd_per_mwh[:, t : t + 1] * bus + K_DLMP * (total - D_REF)
        ci = np.broadcast_to(days.grid_ci_t_per_mwh[:, t : t + 1] + K_CI * total, demand_mw.shape)
        return ObservedClearing(dlmp, ci.copy(), demand_mw.copy())


def run(
    groups: Sequence[tuple[AgentLearner, Sequence[int]]],
    grid: SyntheticGrid,
    episodes: int,
    n_envs: int,
    seed: int,
    edges: Sequence[tuple[str, str]] = RING,
    train: bool = True,
    deterministic: bool = False,
) -> list[EpisodeLog]:
    """``run_days`` on ``episodes`` episodes of ``n_envs`` synthetic days drawn with ``seed``,
    over the ring by default."""
    rng = np.random.default_rng(seed)
    days = (grid.sample_days(rng, n_envs) for _ in range(episodes))
    return run_days(groups, grid, days, edges, train, deterministic)
