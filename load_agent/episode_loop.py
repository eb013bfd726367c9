"""The in-process episode loop: learners and a market in one process, without the bus.

It calls the learners through exactly the API the agent process uses (begin_episode / act /
settle / update) and runs consensus (53) with ``consensus.mix`` over
``critic_vector`` for learners that share their critic, after every training episode, as
load_agent/process.py does over the bus. What clears an hour is a ``Market``, passed in: the
DSO's real OPF in ``lcdm simulate`` (deploy/simulate.py), or the synthetic linear rule of the
tests' harness. This module imports only load_agent.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from load_agent.consensus import consensus_distance, mix, weights_row
from load_agent.learner_interface import AgentLearner, checked_demand
from load_agent.observation import ObservedClearing, PublicInputs


class Days(Protocol):
    """E days of a market; ``uc_mw`` [E, T, A] is every agent's own meter data (MW), ``seed``
    the episode's sampling seed (``EpisodeStart.seed``; None: learners continue their RNG)."""

    @property
    def uc_mw(self) -> np.ndarray: ...

    @property
    def seed(self) -> int | None: ...


class Market(Protocol):
    """What the DSO side does each hour: publish the forecast, clear the agents' demand."""

    agent_ids: list[str]
    horizon: int

    def inputs(self, days: Days, t: int, last: ObservedClearing | None) -> PublicInputs: ...

    def clear(self, days: Days, t: int, demand_mw: np.ndarray) -> ObservedClearing: ...


@dataclass(frozen=True)
class EpisodeLog:
    """One episode: every agent's return ($) and emission (t) on each day, [E, A]; the
    consensus distance after the round; each learner's update diagnostics; the DLMP at every
    agent's bus and its transferable load, [E, T, A] (what the start-hour analysis prices)."""

    returns: np.ndarray
    costs: np.ndarray
    consensus_distance: float
    diagnostics: list[dict[str, float]]
    dlmp_usd_per_mwh: np.ndarray
    p_tr_mw: np.ndarray

    @property
    def team_return(self) -> float:
        """Mean over the E days of the team's return ($)."""
        return float(self.returns.sum(1).mean())

    @property
    def agent_cost(self) -> np.ndarray:
        """[A] mean over the E days of each agent's emission (t)."""
        return self.costs.mean(0)

    @property
    def day_cost(self) -> np.ndarray:
        """[E] the team's emission on every day (t)."""
        return self.costs.sum(1)


def consensus_round(
    groups: Sequence[tuple[AgentLearner, Sequence[int]]],
    agent_ids: Sequence[str],
    edges: Sequence[tuple[str, str]],
) -> float:
    """One round of (53) among the learners that share their critic; returns the distance
    after mixing (0.0 when none shares)."""
    sharing = [(lr, agent_ids[cols[0]]) for lr, cols in groups if lr.shares_critic]
    if not sharing:
        return 0.0
    vectors = {aid: lr.critic_vector() for lr, aid in sharing}
    sharing_ids = list(vectors)
    for lr, aid in sharing:
        row = weights_row(aid, sharing_ids, edges)
        received = {j: vectors[j] for j in row if j != aid}
        lr.load_critic_vector(mix(aid, vectors[aid], received, row))
    return consensus_distance([lr.critic_vector() for lr, _ in sharing])


def run_days(
    groups: Sequence[tuple[AgentLearner, Sequence[int]]],
    market: Market,
    episodes: Iterable[Days],
    edges: Sequence[tuple[str, str]],
    train: bool = True,
    deterministic: bool = False,
) -> list[EpisodeLog]:
    """Drive ``groups`` (a learner and the agent columns it controls) through one episode per
    element of ``episodes``; consensus after every training episode."""
    n_agents = len(market.agent_ids)
    logs = []
    for days in episodes:
        n_envs = days.uc_mw.shape[0]
        for learner, cols in groups:
            learner.begin_episode(days.uc_mw[:, :, list(cols)], train=train, seed=days.seed)
        last: ObservedClearing | None = None
        rewards = np.zeros((n_envs, n_agents))
        costs = np.zeros((n_envs, n_agents))
        valid = np.ones((n_envs, 1), dtype=bool)
        dlmp = np.zeros((n_envs, market.horizon, n_agents))
        p_tr = np.zeros((n_envs, market.horizon, n_agents))
        for t in range(market.horizon):
            inp = market.inputs(days, t, last)
            demand = np.zeros((n_envs, n_agents))
            for learner, cols in groups:
                own = learner.act(inp, deterministic)
                demand[:, list(cols)] = checked_demand(
                    type(learner).__name__, own, n_envs, len(cols)
                )
            last = market.clear(days, t, demand)
            dlmp[:, t] = last.dlmp_usd_per_mwh
            for learner, cols in groups:
                c = list(cols)
                r, k = learner.settle(last.dlmp_usd_per_mwh[:, c], last.ci_t_per_mwh[:, c], valid)
                rewards[:, c] += r
                costs[:, c] += k
        for learner, cols in groups:
            p_tr[:, :, list(cols)] = learner.episode_loads()[1]
        diags = [learner.update() for learner, _ in groups]
        distance = consensus_round(groups, market.agent_ids, edges) if train else 0.0
        logs.append(EpisodeLog(rewards, costs, distance, diags, dlmp, p_tr))
    return logs
