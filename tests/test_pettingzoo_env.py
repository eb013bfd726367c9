"""The PettingZoo env of the market (deploy.experiments.pettingzoo_env): the PettingZoo API, its
seeding and splits, what an agent observes, and its results against the simulator's market,
loads and learners for the same days and actions."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from deploy.experiments.market import RealMarket
from deploy.experiments.oracle import case1_plans
from deploy.experiments.pettingzoo_env import MarketEnv
from deploy.experiments.simulate import make_groups
from deploy.scenario.model import load_scenario
from dso_service.days import EpisodeDraw, draw_episode, split_days
from dso_service.profiles import load_profiles
from load_agent.episode_loop import run_days
from load_agent.loads import settle
from load_agent.observation import PRIVATE_DIM

Policy = Callable[[MarketEnv, int], dict[str, dict[str, Any]]]
ALPHA = (0.1, 0.3, 0.5, 0.7, 0.9)


@pytest.fixture(scope="module")
def market() -> RealMarket:
    return RealMarket(load_scenario("ieee33"))


def always_on(env: MarketEnv, t: int) -> dict[str, dict[str, Any]]:
    """A fixed level per agent and o = 1 every hour (the mask makes it a run from hour 0)."""
    return {a: {"alpha": np.array([ALPHA[k]]), "o": 1} for k, a in enumerate(env.agents)}


def case1(env: MarketEnv, t: int) -> dict[str, dict[str, Any]]:
    """Case I (the oracle's plans): alpha = 1 and the transferable load at its default start."""
    o = case1_plans([env.loads[a] for a in env.agents], 1, env.horizon).o[0, t]
    return {a: {"alpha": np.ones(1), "o": int(o[k])} for k, a in enumerate(env.agents)}


def run_day(env: MarketEnv, policy: Policy, seed: int | None = None) -> dict[str, np.ndarray]:
    """One day: observations [T + 1, A, d], team rewards [T], own costs and applied o [T, A]."""
    obs, infos = env.reset(seed=seed)
    seen, rewards, costs, o = [np.stack(list(obs.values()))], [], [], []
    while env.agents:
        assert env.hour == len(rewards)
        masks = {a: infos[a]["action_mask"]["o"] for a in env.agents}
        obs, rew, _, _, infos = env.step(policy(env, len(rewards)))
        assert all(masks[a][i["o"]] == 1 for a, i in infos.items()), "o applied as the mask allows"
        assert all(env.observation_space(a).contains(x) for a, x in obs.items())
        assert len(set(rew.values())) == 1, "every agent gets the team reward"
        assert {a: i["cost"] for a, i in infos.items()} == env.costs
        seen.append(np.stack(list(obs.values())))
        rewards.append(rew[env.possible_agents[0]])
        costs.append([infos[a]["cost"] for a in env.possible_agents])
        o.append([infos[a]["o"] for a in env.possible_agents])
    return {
        "obs": np.array(seen),
        "reward": np.array(rewards),
        "cost": np.array(costs),
        "o": np.array(o),
    }


def test_parallel_api(market: RealMarket) -> None:
    env = MarketEnv(market=market)
    parallel_api_test(env, num_cycles=30)
    (dim,) = env.observation_space("12").shape
    assert dim == env.d_pub + PRIVATE_DIM == len(env.metadata["observation"])
    assert all(f["unit"] for f in env.metadata["observation"] + env.metadata["action"])
    assert env.state().shape == env.state_space.shape


def test_seed_draws_the_day_as_lcdm_simulate(market: RealMarket) -> None:
    env = MarketEnv(market=market)
    first, again = run_day(env, always_on, seed=3), run_day(env, always_on, seed=3)
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    days = {seed: env.reset(seed=seed)[1]["12"]["day"] for seed in range(6)}
    assert len(set(days.values())) > 1, "different seeds draw different days"
    # without the validation hold-out, reset(seed) then reset() give lcdm simulate --envs 1's days
    env = MarketEnv(market=market, hold_out_validation=False)
    rng = np.random.default_rng(11)
    expected = [draw_episode("train", 1, k, rng) for k in range(3)]
    got = [env.reset(seed=11 if k == 0 else None)[1]["17"] for k in range(3)]
    assert [(g["day"], g["episode_seed"]) for g in got] == [
        (int(d.days[0]), d.seed) for d in expected
    ]


def test_splits_keep_their_days_apart(market: RealMarket) -> None:
    train, validation, test = (split_days(s) for s in ("train", "validation", "test"))
    assert len(validation) == len(test) == 52
    assert not (
        set(train) & set(validation) or set(train) & set(test) or set(validation) & set(test)
    )
    assert sorted([*train, *validation, *test]) == list(range(365))
    for split, pool in (("train", train), ("validation", validation), ("test", test)):
        env = MarketEnv(market=market, split=split)
        days = [env.reset(seed=0 if k == 0 else None)[1]["12"]["day"] for k in range(4)]
        assert set(days) <= set(pool)
        if split != "train":  # held-out days are walked in order
            assert days == list(pool[:4])
    np.testing.assert_array_equal(test, load_profiles().test_days)
    with pytest.raises(ValueError, match="validation"):
        MarketEnv(market=market, split="validation", hold_out_validation=False)


def test_an_agent_observes_nothing_of_another_agents_private_data(market: RealMarket) -> None:
    """Agent j's private parameters that do not change its demand (its allowance, its utility)
    change j's observations and nobody else's."""
    env = MarketEnv(market=market)
    base = run_day(env, always_on, seed=5)
    j = env.possible_agents.index("22")
    env.loads["22"] = env.loads["22"].model_copy(
        update={"allowance_t": 3.0, "util_a": -100.0, "util_b": 10.0}
    )
    other = run_day(env, always_on, seed=5)
    others = [k for k in range(len(env.possible_agents)) if k != j]
    np.testing.assert_array_equal(base["obs"][:, others], other["obs"][:, others])
    np.testing.assert_array_equal(base["cost"], other["cost"])
    assert not np.array_equal(base["obs"][:, j], other["obs"][:, j])
    # the public part is the same for every agent, the private part its own
    np.testing.assert_array_equal(base["obs"][:, 0, : env.d_pub], base["obs"][:, j, : env.d_pub])


def test_a_fixed_policy_earns_what_the_market_and_the_loads_settle(market: RealMarket) -> None:
    env = MarketEnv(market=market)
    got = run_day(env, always_on, seed=8)
    loads = market.scn.agents
    days = market.days(EpisodeDraw(np.array([env.day]), 0))
    delta = np.array([p.delta_h for p in loads])
    p_a = np.array(ALPHA) * np.array([p.p_a_max_mw for p in loads])
    for t in range(market.horizon):
        o = (t < delta).astype(float)  # what the mask makes of "on every hour"
        demand = days.uc_mw[:, t] + p_a + o * np.array([p.p_tr_mw for p in loads])
        cleared = market.clear(days, t, demand)
        reward, cost = settle(
            demand, p_a[None], cleared.dlmp_usd_per_mwh, cleared.ci_t_per_mwh, loads
        )
        np.testing.assert_array_equal(got["o"][t], o)
        assert abs(got["reward"][t] - reward.sum()) < 1e-9
        np.testing.assert_allclose(got["cost"][t], cost[0], rtol=0, atol=1e-9)


def test_case1_gives_the_simulators_result(market: RealMarket) -> None:
    """The env under Case I's actions against ``lcdm simulate``'s loop with case1 learners."""
    env = MarketEnv(market=market, split="test")
    got = run_day(env, case1, seed=0)
    groups = make_groups(market.scn, market.n_res, "case1", 0, {})
    days = market.days(EpisodeDraw(np.array([env.day]), 0))
    (log,) = run_days(groups, market, [days], market.scn.edges, train=False, deterministic=True)
    assert abs(got["reward"].sum() - log.team_return) < 1e-9
    np.testing.assert_allclose(got["cost"].sum(0), log.agent_cost, rtol=0, atol=1e-9)
