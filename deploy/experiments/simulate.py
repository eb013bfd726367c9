"""``lcdm simulate``: train and evaluate learners in one process on the real physics of a
scenario, without the bus, for quick experiments.

The DSO side is ``deploy.experiments.market.RealMarket`` (dso_service.market's hour_inputs +
clear_hour: the SOCP OPF's DLMP and the carbon-flow intensity) on the packaged profile year; the
agents' side is the learners driven by load_agent.episode_loop, which calls them as
load_agent/process.py does (one learner per agent, or one for all with a centralised algorithm;
consensus (53) over the scenario's graph after every training episode). What ``lcdm up`` splits
over processes comes from the same functions here: the days and episode seeds
(dso_service.days.draw_episode, drawn with the run's seed as the DSO draws them), each agent's
meter data (AgentSpec.meter_mw) and the learners' settings and seeds
(``deploy.scenario.processes.learner_config``). Evaluation: every held-out test day,
deterministic actions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from deploy.experiments.market import RealMarket
from deploy.scenario.model import Scenario, load_scenario
from deploy.scenario.processes import learner_config, speakers
from dso_service.days import draw_episode, eval_episodes
from load_agent.algos import Algo
from load_agent.episode_loop import EpisodeLog, run_days
from load_agent.learners import Learner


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
