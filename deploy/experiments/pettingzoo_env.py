"""The market as a PettingZoo ``ParallelEnv``: one day of 24 cleared hours, one agent per load.

The DSO side is the simulator's ``RealMarket`` (the DSO's SOCP OPF, its DLMP and carbon-flow
intensity, on the packaged profile year); each agent is what one agent process holds over the
bus, and no more: its own ``LoadParams``, its own meter data and its own ``LoadState``, and the
public signals of a ``Signal`` (the forecast of this hour, the last hour cleared at every agent
bus). Observations come from ``load_agent.observation.observe``, the function the learner in
the agent process calls; demand (6) from ``loads.load_mw``, the mask (3)-(4) from
``loads.masked``, reward and cost from ``loads.settle`` (5), (7).

Spaces (``observation_space(agent)``, ``action_space(agent)``; units in ``metadata``)::

    observation  Box(d_pub + 7,) float32 = s_pub + the agent's private part, in order
                 (``metadata["observation"]`` names every component, its unit and range):
                 hour_sin, hour_cos [1], hour_frac [day], price [100 $/MWh],
                 grid_ci [1 t/MWh], res_avail[R] [1 MW], last_dlmp[A] [100 $/MWh],
                 last_ci[A] [1 t/MWh], last_demand[A] [1 MW];
                 uc_now [p_uc_mw], running, done [1], hours_done [Delta], hours_left [day],
                 emission_used, allowance_left [allowance]
    action       Dict(alpha: Box(1,) in [0, 1], o: Discrete(2)): the adjustable level (1)
                 and the transferable load on/off (2); alpha is clipped to [0, 1] and o
                 overridden where the mask forces it, as the learner does (a run starts when
                 o = 1 is first applied and then runs Delta hours; infos carry what was
                 applied and ``action_mask`` for the next hour: o = k allowed iff mask[k] = 1)
    reward       team welfare sum_i (a_i P_a,i^2 + b_i P_a,i - DLMP_i P_load,i) of the hour, $
                 (5), the same for every agent (the centralised learner's team reward)
    cost         infos[agent]["cost"] and ``costs[agent]``: the agent's own emission
                 ci_i P_load,i of the hour, t (7), against its daily allowance (Safety-
                 Gymnasium style; ``infos[agent]["allowance_t"]``)

An episode is one day: ``reset`` draws it with ``dso_service.days.draw_episode``, the function
``lcdm simulate`` and the DSO use, from the env's RNG (``reset(seed=s)`` re-seeds it; a reset
without a seed draws the next day). ``split`` keeps the days apart: "train" draws distinct
training days at random, "validation" and "test" walk their days in order, one per reset
(``reset(seed=...)`` starts the walk again). The validation days are every sixth training day
(``dso_service.days.split_days``), left out of "train"; with ``hold_out_validation=False``
"train" draws from every training day, and ``reset(seed=s)`` then gives the days ``lcdm
simulate --envs 1 --seed s`` trains on. The day ends after hour 23 (``terminations`` True:
V(s_T) = 0, as in the learner's GAE); the final observation has no forecast and no hour
(those components 0).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from deploy.experiments.market import ProfileDays, RealMarket
from deploy.scenario.model import load_scenario
from dso_service.days import Split, draw_episode, split_days
from load_agent.loads import LoadState, load_mw, masked, settle
from load_agent.observation import (
    ObservedClearing,
    ObsScales,
    PublicInputs,
    obs_features,
    observe,
    public_dim,
    public_inputs,
)


class MarketEnv(ParallelEnv[str, np.ndarray, dict[str, Any]]):
    """The scenario's loads as agents of one day of the real market (module docstring)."""

    metadata: dict[str, Any] = {
        "name": "lcdm_market_v0",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Path = "ieee33",
        split: Split = "train",
        hold_out_validation: bool = True,
        scales: ObsScales | None = None,
        market: RealMarket | None = None,
    ) -> None:
        """``market`` (default: built from ``scenario``, about a second) may be shared by the
        envs of one scenario, e.g. a training and a test env."""
        self.market = market if market is not None else RealMarket(load_scenario(scenario))
        self.scn = self.market.scn
        self.split: Split = split
        self.pool = split_days(split, hold_out_validation)
        self.scales = scales if scales is not None else ObsScales()
        self.horizon = self.market.horizon
        self.possible_agents = list(self.market.agent_ids)
        self.agents: list[str] = []
        self.loads = {a.agent_id: a for a in self.scn.agents}
        self.d_pub = public_dim(len(self.possible_agents), self.market.n_res)
        features = obs_features(self.possible_agents, self.market.n_res, self.scales)
        obs_space = spaces.Box(
            np.array([f.low for f in features], dtype=np.float32),
            np.array([f.high for f in features], dtype=np.float32),
            dtype=np.float32,
        )
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        self._action_spaces = {
            a: spaces.Dict(
                {"alpha": spaces.Box(0.0, 1.0, (1,), np.float32), "o": spaces.Discrete(2)}
            )
            for a in self.possible_agents
        }
        n_state = self.d_pub + (obs_space.shape[0] - self.d_pub) * len(self.possible_agents)
        self.state_space = spaces.Box(-np.inf, np.inf, (n_state,), np.float32)
        self.metadata = {
            **type(self).metadata,
            "observation": [dataclasses.asdict(f) for f in features],
            "action": [
                {"name": "alpha", "description": "adjustable level (1)", "unit": "P_a_max",
                 "low": 0.0, "high": 1.0},
                {"name": "o", "description": "transferable load on (1) or off (0) (2), "
                 "overridden where the mask (3)-(4) forces it", "unit": "1",
                 "low": 0, "high": 1},
            ],
        }  # fmt: skip
        self._rng = np.random.default_rng()
        self._episode = 0
        self._days: ProfileDays | None = None
        self._states: dict[str, LoadState] = {}
        self._last: ObservedClearing | None = None
        self._obs: dict[str, np.ndarray] = {}
        self.costs: dict[str, float] = {}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Dict:
        return self._action_spaces[agent]

    @property
    def day(self) -> int:
        """The profile-year index of the current episode's day."""
        if self._days is None:
            raise RuntimeError("reset() first")
        return int(self._days.days[0])

    @property
    def hour(self) -> int:
        """The hour of the day the next ``step`` clears (``horizon`` once the day is over)."""
        if self._days is None:
            raise RuntimeError("reset() first")
        return self._states[self.possible_agents[0]].t

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Draw the next day of the split (``seed``: re-seed the draw and start it again)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._episode = 0
            for k, space in enumerate(self._action_spaces.values()):
                space.seed(seed + k)
        kind = "train" if self.split == "train" else "eval"
        draw = draw_episode(kind, 1, self._episode, self._rng, self.pool)
        self._episode += 1
        self._days = self.market.days(draw)
        self._states = {a: LoadState([self.loads[a]], 1, self.horizon) for a in self.loads}
        self._last = None
        self.agents = list(self.possible_agents)
        self.costs = {}
        self._obs = self._observe(0)
        infos = {
            a: {"day": self.day, "episode_seed": draw.seed} | self._mask(a) for a in self.agents
        }
        return dict(self._obs), infos

    def step(self, actions: dict[str, dict[str, Any]]) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:  # fmt: skip
        """Clear one hour with every agent's action; the reward is the team welfare (5)."""
        if not self.agents or self._days is None:
            raise RuntimeError("the day is over: reset() first")
        if missing := [a for a in self.agents if a not in actions]:
            raise KeyError(f"no action for agents {missing}")
        t = self.hour
        n_agents = len(self.agents)
        alpha, o = np.zeros((1, n_agents)), np.zeros((1, n_agents), dtype=np.int64)
        p_a, demand = np.zeros((1, n_agents)), np.zeros((1, n_agents))
        for k, a in enumerate(self.agents):
            state = self._states[a]
            forced_on, free = state.mask()
            alpha[:, k] = np.clip(np.asarray(actions[a]["alpha"], dtype=float).reshape(-1), 0, 1)
            o[:, k] = masked(int(actions[a]["o"]), forced_on, free)[:, 0]
            state.step(o[:, k : k + 1])
            uc_now = self._days.uc_mw[:, t, k : k + 1]
            p_a_k, demand_k = load_mw(uc_now, alpha[:, k : k + 1], o[:, k : k + 1], [self.loads[a]])
            p_a[:, k], demand[:, k] = p_a_k[:, 0], demand_k[:, 0]
        cleared = self.market.clear(self._days, t, demand)
        own_reward, cost = np.zeros(n_agents), np.zeros(n_agents)
        for k, a in enumerate(self.agents):
            r, c = settle(
                demand[:, k : k + 1],
                p_a[:, k : k + 1],
                cleared.dlmp_usd_per_mwh[:, k : k + 1],
                cleared.ci_t_per_mwh[:, k : k + 1],
                [self.loads[a]],
            )
            self._states[a].add_emission(c)
            own_reward[k], cost[k] = r[0, 0], c[0, 0]
        self._last = cleared
        self._obs = self._observe(t + 1)
        team = float(own_reward.sum())
        self.costs = {a: float(cost[k]) for k, a in enumerate(self.agents)}
        infos = {
            a: {
                "cost": self.costs[a],
                "own_reward": float(own_reward[k]),
                "team_cost": float(cost.sum()),
                "allowance_t": self.loads[a].allowance_t,
                "alpha": float(alpha[0, k]),
                "o": int(o[0, k]),
                "demand_mw": float(demand[0, k]),
                "dlmp_usd_per_mwh": float(cleared.dlmp_usd_per_mwh[0, k]),
                "ci_t_per_mwh": float(cleared.ci_t_per_mwh[0, k]),
                "hour": t,
                "day": self.day,
            }
            | self._mask(a)
            for k, a in enumerate(self.agents)
        }
        done = t + 1 >= self.horizon
        agents = self.agents
        if done:
            self.agents = []
        return (
            {a: self._obs[a] for a in agents},
            dict.fromkeys(agents, team),
            dict.fromkeys(agents, done),
            dict.fromkeys(agents, False),
            infos,
        )

    def state(self) -> np.ndarray:
        """The centralised observation: s_pub and every agent's private part (what the
        centralised learners' actor and critics see), for CTDE algorithms."""
        parts = [self._obs[a][self.d_pub :] for a in self.possible_agents]
        return np.concatenate([self._obs[self.possible_agents[0]][: self.d_pub], *parts])

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None

    def _public(self, t: int) -> PublicInputs:
        """What a ``Signal(t)`` tells every agent: the forecast of hour t (none at the day's
        end) and the last hour cleared."""
        assert self._days is not None
        if t < self.horizon:
            return self.market.inputs(self._days, t, self._last)
        none = np.zeros(1)
        return public_inputs(
            t, none, none, np.zeros((1, self.market.n_res)), self._last, len(self.possible_agents)
        )

    def _observe(self, t: int) -> dict[str, np.ndarray]:
        """Each agent's observation from the public inputs and its own state and meter data."""
        assert self._days is not None
        inp = self._public(t)
        obs = {}
        for k, a in enumerate(self.possible_agents):
            uc_now = self._days.uc_mw[:, t, k : k + 1] if t < self.horizon else np.zeros((1, 1))
            obs[a] = observe(inp, self.scales, self._states[a], uc_now)[0]
        return obs

    def _mask(self, agent: str) -> dict[str, Any]:
        """``action_mask`` of the agent's next hour, as ``action_space(agent).sample`` takes it:
        o = k is allowed iff ``action_mask["o"][k]`` is 1."""
        state = self._states[agent]
        if state.t >= self.horizon:
            return {"action_mask": {"alpha": None, "o": np.zeros(2, dtype=np.int8)}}
        forced_on, free = state.mask()
        off, on = not forced_on[0, 0], forced_on[0, 0] or free[0, 0]
        return {"action_mask": {"alpha": None, "o": np.array([off, on], dtype=np.int8)}}
