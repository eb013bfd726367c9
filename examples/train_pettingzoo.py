"""Independent REINFORCE on the market's PettingZoo env, CleanRL-style in one file.

Each agent has a tiny torch policy over its own observation (what its process would see over
the bus): alpha = sigmoid(z), z ~ Normal, and o ~ Bernoulli, whose log-probability counts only
where the feasibility mask leaves o free. It learns from the team welfare (5) less a penalty
of ``--penalty`` $/t on its own daily emission above its allowance (7), the reward-to-go
standardised over the day. Then it is evaluated with deterministic actions on held-out test
days, beside Case I (alpha = 1, the default start) on the same days::

    pip install -e '.[env]'   # or: pip install pettingzoo gymnasium
    python examples/train_pettingzoo.py --episodes 20 --eval-days 13
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from deploy.experiments.oracle import case1_plans
from deploy.experiments.pettingzoo_env import MarketEnv

Actor = Callable[[MarketEnv, dict[str, np.ndarray], dict[str, Any]], dict[str, Any]]


class Policy(nn.Module):
    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, 32), nn.Tanh(), nn.Linear(32, 2))
        self.log_std = nn.Parameter(torch.tensor(-1.0))

    def act(self, obs: np.ndarray, o_mask: np.ndarray, deterministic: bool) -> tuple[dict, Any]:
        mean, logit = self.net(torch.as_tensor(obs)).unbind(-1)
        normal = torch.distributions.Normal(mean, self.log_std.exp())
        bern = torch.distributions.Bernoulli(logits=logit)
        z = mean.detach() if deterministic else normal.sample()
        o = (bern.probs > 0.5).float().detach() if deterministic else bern.sample()
        logp = normal.log_prob(z) + (bern.log_prob(o) if o_mask.all() else 0.0)
        return {"alpha": torch.sigmoid(z).detach().numpy()[None], "o": int(o)}, logp


def evaluate(env: MarketEnv, n_days: int, actor: Actor) -> dict[str, float]:
    """Mean team welfare ($/day), team emission (t/day) and share of agent-days over allowance."""
    welfare, emission, over = [], [], []
    for k in range(n_days):
        obs, infos = env.reset(seed=0 if k == 0 else None)  # the test days in order
        day_welfare, day_cost = 0.0, dict.fromkeys(env.agents, 0.0)
        while env.agents:
            obs, rew, _, _, infos = env.step(actor(env, obs, infos))
            day_welfare += next(iter(rew.values()))
            for a in infos:
                day_cost[a] += infos[a]["cost"]
        welfare.append(day_welfare)
        emission.append(sum(day_cost.values()))
        over += [day_cost[a] > env.loads[a].allowance_t for a in day_cost]
    return {"welfare_usd": np.mean(welfare), "emission_t": np.mean(emission), "over": np.mean(over)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-days", type=int, default=13)
    parser.add_argument("--penalty", type=float, default=200.0, help="$/t over the allowance")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env = MarketEnv(split="train")
    agents = env.possible_agents
    policies = {a: Policy(env.observation_space(a).shape[0]) for a in agents}
    opts = {a: torch.optim.Adam(policies[a].parameters(), lr=args.lr) for a in agents}
    for episode in range(args.episodes):
        obs, infos = env.reset(seed=args.seed if episode == 0 else None)
        logps: dict[str, list[Any]] = {a: [] for a in agents}
        rewards, cost = [], dict.fromkeys(agents, 0.0)
        while env.agents:
            actions = {}
            for a in env.agents:
                actions[a], logp = policies[a].act(obs[a], infos[a]["action_mask"]["o"], False)
                logps[a].append(logp)
            obs, rew, _, _, infos = env.step(actions)
            rewards.append(rew[agents[0]])
            for a in agents:
                cost[a] += infos[a]["cost"]
        to_go = torch.tensor(np.cumsum(rewards[::-1])[::-1].copy())
        for a in agents:
            ret = to_go - args.penalty * max(0.0, cost[a] - env.loads[a].allowance_t)
            loss = -(torch.stack(logps[a]) * (ret - ret.mean()) / (ret.std() + 1e-8)).sum()
            opts[a].zero_grad()
            loss.backward()
            opts[a].step()
        welfare, emission = sum(rewards), sum(cost.values())
        print(f"episode {episode:3d} day {env.day:3d}: {welfare:8.2f} $, {emission:.3f} t")

    test = MarketEnv(split="test", market=env.market)
    plans = case1_plans(test.scn.agents, 1, test.horizon)

    def learnt(env: MarketEnv, obs: dict[str, np.ndarray], infos: dict[str, Any]) -> dict:
        return {
            a: policies[a].act(obs[a], infos[a]["action_mask"]["o"], True)[0] for a in env.agents
        }

    def case1(env: MarketEnv, obs: dict[str, np.ndarray], infos: dict[str, Any]) -> dict:
        o = plans.o[0, env.hour]  # alpha = 1 and the default start hour
        return {a: {"alpha": np.ones(1), "o": int(o[k])} for k, a in enumerate(env.agents)}

    for name, actor in (("REINFORCE", learnt), ("Case I", case1)):
        res = evaluate(test, args.eval_days, actor)
        print(
            f"{name:9s} on {args.eval_days} test days: welfare {res['welfare_usd']:.2f} $/day, "
            f"emission {res['emission_t']:.3f} t/day, agent-days over allowance {res['over']:.0%}"
        )


if __name__ == "__main__":
    main()
