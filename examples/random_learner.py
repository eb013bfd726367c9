"""A learner plug-in: random decisions within the feasibility mask, for ``--algo``.

    PYTHONPATH=. lcdm up --algo examples.random_learner:RandomLearner --set p_start=0.3
    PYTHONPATH=. lcdm simulate --algo examples.random_learner:RandomLearner --episodes 3

Every hour each load draws its adjustable level alpha uniformly in [alpha_low, 1] (1) and
starts its transferable run with probability p_start where the mask (3)-(4) leaves it free.
The draws are seeded by the learner's seed, the episode's seed and the group of days, so a run
is reproducible and an episode run again after a fault draws the same. It does not learn:
``update`` reports the episode's mean alpha, logged as its own metrics column. The interface it
implements is ``load_agent.learner_interface.AgentLearner`` (docs/design.md#learner-plug-ins).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from load_agent.learner_interface import LearnerSetup
from load_agent.loads import LoadState, load_mw, masked, settle
from load_agent.observation import PublicInputs


class RandomSettings(BaseModel):
    """What ``--set`` may change."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    p_start: float = Field(0.2, ge=0, le=1, description="chance a free run starts in an hour")
    alpha_low: float = Field(0.0, ge=0, le=1, description="the lowest adjustable level drawn")


@dataclass
class _Days:
    """One group of days: its meter data [n, T, loads], mask state, generator and hours."""

    uc_mw: np.ndarray
    state: LoadState
    rng: np.random.Generator
    hours: list[dict[str, np.ndarray]] = field(default_factory=list)


class RandomLearner:
    Settings = RandomSettings
    centralised = False  # one process per load
    shares_critic = False  # no consensus: nothing to share
    metric_names = ("mean_alpha",)

    def __init__(self, settings: RandomSettings, setup: LearnerSetup) -> None:
        self.settings, self.setup = settings, setup
        self.loads = list(setup.loads)
        self.episodes = 0
        self.groups: list[_Days] = []

    def begin_episode(
        self,
        uc_mw: np.ndarray,
        train: bool,
        seed: int | None = None,
        group_sizes: Sequence[int] | None = None,
    ) -> None:
        sizes = list(group_sizes or [len(uc_mw)])
        starts = np.cumsum([0, *sizes[:-1]])
        episode_seed = self.episodes if seed is None else seed
        self.groups = [
            _Days(
                uc_mw[s : s + n],
                LoadState(self.loads, n, self.setup.horizon),
                np.random.default_rng([self.setup.seed, episode_seed, g]),
            )
            for g, (s, n) in enumerate(zip(starts, sizes, strict=True))
        ]

    def discard_episode(self) -> None:
        self.groups = []

    def act(self, inp: PublicInputs, deterministic: bool, group: int = 0) -> np.ndarray:
        days = self.groups[group]
        forced_on, free = days.state.mask()
        alpha = days.rng.uniform(self.settings.alpha_low, 1.0, free.shape)
        o = masked(days.rng.random(free.shape) < self.settings.p_start, forced_on, free)
        uc_now = days.uc_mw[:, days.state.t]
        days.state.step(o)
        p_a, demand = load_mw(uc_now, alpha, o, self.loads)
        p_tr = o * np.array([p.p_tr_mw for p in self.loads])
        days.hours.append({"alpha": alpha, "p_a": p_a, "p_tr": p_tr, "demand": demand})
        return demand

    def settle(
        self,
        dlmp_usd_per_mwh: np.ndarray,
        ci_t_per_mwh: np.ndarray,
        valid: np.ndarray,
        group: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        hour = self.groups[group].hours[-1]
        return settle(hour["demand"], hour["p_a"], dlmp_usd_per_mwh, ci_t_per_mwh, self.loads)

    def update(self) -> dict[str, float]:
        self.episodes += 1
        return {"mean_alpha": float(np.mean([h["alpha"] for g in self.groups for h in g.hours]))}

    def episode_loads(self) -> tuple[np.ndarray, np.ndarray]:
        def stacked(name: str) -> np.ndarray:
            return np.concatenate([np.stack([h[name] for h in g.hours], 1) for g in self.groups])

        return stacked("p_a"), stacked("p_tr")

    def state_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        if not isinstance(d.get("episodes"), int):
            raise ValueError(f"episodes: missing or not an int in {sorted(d)}")
        self.episodes = d["episodes"]
