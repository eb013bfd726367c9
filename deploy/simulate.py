"""``lcdm simulate``: train and evaluate learners in one process on the real physics of a
scenario, without the bus, for quick experiments.

The DSO side is dso_service.market (hour_inputs + clear_hour: the SOCP OPF's DLMP and the
carbon-flow intensity) on the packaged profile year; the agents' side is the learners driven by
load_agent.episode_loop, which calls them as load_agent/process.py does (one learner per agent,
or one for all with a centralised algorithm; consensus (53) over the scenario's graph after every
training episode). What ``lcdm up`` splits over processes comes from the same functions here:
the days and episode seeds (dso_service.days.draw_episode, drawn with the run's seed as the DSO
draws them), each agent's meter data (AgentSpec.meter_mw) and the learners' settings and seeds
(launcher.learner_config). Evaluation: every held-out test day, deterministic actions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from deploy.acl import speakers
from deploy.launcher import learner_config
from deploy.scenario import Scenario, load_scenario
from dso_service.days import EpisodeDraw, draw_episode, eval_episodes
from dso_service.grid import load_grid
from dso_service.market import clear_hour, hour_inputs
from dso_service.opf import OPF
from dso_service.profiles import load_profiles
from load_agent.algos import Algo
from load_agent.episode_loop import EpisodeLog, run_days
from load_agent.learners import Learner
from load_agent.observation import ObservedClearing, PublicInputs, public_inputs


@dataclass(frozen=True)
class ProfileDays:
    """E days of the profile year: their indices, every agent's meter data [E, T, A] and the
    episode's sampling seed."""

    days: np.ndarray
    uc_mw: np.ndarray
    seed: int


class RealMarket:
    """The DSO's clearing of a scenario (a ``load_agent.episode_loop.Market``): OPF prices and
    intensities on the profile year."""

    def __init__(self, scn: Scenario) -> None:
        self.scn = scn
        self.agent_ids = scn.agent_ids
        self.horizon = scn.horizon
        self.grid = load_grid(scn.network)
        self.opf = OPF(self.grid)
        self.profiles = load_profiles()
        self.agent_bus = np.array([self.grid.bus_index(a) for a in self.agent_ids])
        self.n_res = len(self.grid.res_capacity_mw)
        self.uc_year = np.stack([a.meter_mw() for a in scn.agents], axis=-1)  # [365, 24, A]

    def days(self, draw: EpisodeDraw) -> ProfileDays:
        days = np.asarray(draw.days, dtype=np.int64)
        return ProfileDays(days, self.uc_year[days, : self.horizon], draw.seed)

    def inputs(self, days: ProfileDays, t: int, last: ObservedClearing | None) -> PublicInputs:
        hour = hour_inputs(self.grid, self.profiles, days.days, t)
        return public_inputs(
            t,
            hour.price_usd_per_mwh,
            hour.grid_ci_t_per_mwh,
            hour.res_avail_mw,
            last,
            len(self.agent_ids),
        )

    def clear(self, days: ProfileDays, t: int, demand_mw: np.ndarray) -> ObservedClearing:
        hour = hour_inputs(self.grid, self.profiles, days.days, t)
        cleared = clear_hour(
            self.opf, self.grid, hour, self.agent_bus, demand_mw, self.scn.agent_power_factor
        )
        return ObservedClearing(cleared.dlmp_usd_per_mwh, cleared.ci_t_per_mwh, demand_mw.copy())


def make_groups(
    scn: Scenario, n_res: int, algo: Algo, seed: int, overrides: Mapping[str, Any]
) -> list[tuple[Learner, list[int]]]:
    """The learners of ``algo`` with the agent columns they hold, as the launcher splits them."""
    index = {a: k for k, a in enumerate(scn.agent_ids)}
    by_id = {a.agent_id: a for a in scn.agents}
    groups = []
    for k, ids in enumerate(speakers(scn.agent_ids, algo).values()):
        cfg = learner_config(algo, seed, k, overrides)
        learner = Learner(cfg, [by_id[a] for a in ids], len(scn.agents), n_res, scn.horizon)
        groups.append((learner, [index[a] for a in ids]))
    return groups


def simulate(
    scenario: str,
    algo: Algo,
    episodes: int,
    n_envs: int,
    seed: int,
    overrides: Mapping[str, Any],
    eval_n_envs: int | None = None,
    progress: Callable[[dict[str, Any]], None] = lambda row: None,
) -> dict[str, Any]:
    """Train for ``episodes`` episodes of ``n_envs`` days, then evaluate on every test day
    (``eval_n_envs`` per episode, default all at once); returns {"result", "history"}."""
    torch.set_num_threads(1)
    scn = load_scenario(scenario)
    market = RealMarket(scn)
    groups = make_groups(scn, market.n_res, algo, seed, overrides)
    allowance = scn.allowance_total_t
    rng = np.random.default_rng(seed)
    history = []
    tic = time.perf_counter()
    for episode in range(episodes):
        days = market.days(draw_episode("train", n_envs, episode, rng))
        (log,) = run_days(groups, market, [days], scn.edges)
        row = {
            "episode": episode,
            "team_return": log.team_return,
            "team_emission": float(log.day_cost.mean()),
            "violation": float(np.clip(log.day_cost - allowance, 0, None).mean()),
            "cases": [d["cpo_case"] for d in log.diagnostics],
            "accepted": [d["accepted_fraction"] for d in log.diagnostics],
            "c": [d["c"] for d in log.diagnostics],
            "agent_emission": log.agent_cost.tolist(),
            "seconds": time.perf_counter() - tic,
        }
        history.append(row)
        progress(row)
    eval_n_envs = eval_n_envs or len(market.profiles.test_days)
    eval_rng = np.random.default_rng(seed)  # an evaluation phase's DSO starts afresh
    tests = [
        market.days(draw_episode("eval", eval_n_envs, k, eval_rng))
        for k in range(eval_episodes(eval_n_envs))
    ]
    evals: list[EpisodeLog] = run_days(
        groups, market, tests, scn.edges, train=False, deterministic=True
    )
    day_cost = np.concatenate([log.day_cost for log in evals])
    agent_cost = np.mean([log.agent_cost for log in evals], axis=0)
    last = history[-20:]
    result = {
        "algo": algo,
        "seed": seed,
        "n_envs": n_envs,
        "episodes": episodes,
        "overrides": dict(overrides),
        "last20_return": float(np.mean([r["team_return"] for r in last])) if last else None,
        "last20_emission": float(np.mean([r["team_emission"] for r in last])) if last else None,
        "eval_return": float(np.mean([log.team_return for log in evals])),
        "eval_emission": float(day_cost.mean()),
        "eval_violation": float(np.clip(day_cost - allowance, 0, None).mean()),
        "eval_agent_emission": agent_cost.round(4).tolist(),
        "allowance": [a.allowance_t for a in scn.agents],
        "seconds": time.perf_counter() - tic,
    }
    return {"result": result, "history": history}
