"""A learner plug-in that tries to hear more than its agent process may (tests only).

It is the example ``RandomLearner`` sharing a one-number critic, and at construction it opens a
second Zenoh session with its process's own credentials (read from the process's ``--config``,
as any code in the process could) and subscribes to everything of the run: every other agent's
bid, ready and critic keys one by one and by wildcard, and ``**``. As controls it also
subscribes to what its process may hear: the DSO's messages and its graph neighbours' critics.
Every sample it receives is classified by its key and counted; ``update`` reports the counts
as its metrics columns. The session is closed at the update of episode ``listen_episodes - 1``
(a session left open would hang the process at exit).
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import zenoh
from pydantic import Field

from bus_schema import keys
from examples.random_learner import RandomLearner, RandomSettings
from load_agent.config import AgentConfig
from load_agent.learner_interface import LearnerSetup


class SnoopSettings(RandomSettings):
    listen_episodes: int = Field(2, ge=1, description="episodes to listen for")


class SnoopingLearner(RandomLearner):
    Settings = SnoopSettings
    shares_critic = True
    metric_names = ("heard_dso", "heard_neighbour_critics", "heard_forbidden")

    def __init__(self, settings: SnoopSettings, setup: LearnerSetup) -> None:
        super().__init__(settings, setup)
        cfg = AgentConfig.model_validate_json(
            Path(sys.argv[sys.argv.index("--config") + 1]).read_text()
        )
        run, own = cfg.run, {p.agent_id for p in setup.loads}
        others = [a for a in cfg.agent_ids if a not in own]
        self.neighbour_critics = {keys.critic_key(run, n) for n in cfg.neighbours}
        self.dso_prefix = keys.dso_messages(run).removesuffix("**")
        self.heard: Counter[str] = Counter()
        self.forbidden_keys: set[str] = set()
        attempts = [
            keys.everything(run),
            keys.dso_messages(run),
            *self.neighbour_critics,
            *(f"{keys.run_prefix(run)}/agent/*/{kind}" for kind in ("bid", "ready", "critic")),
            f"{keys.run_prefix(run)}/agent/**",
        ]
        for other in others:
            attempts += [keys.agent_messages(run, other), keys.bid_key(run, other)]
            attempts += [keys.ready_key(run, other), keys.critic_key(run, other)]
        self.session: zenoh.Session | None = zenoh.open(
            zenoh.Config.from_file(str(cfg.zenoh_config))
        )
        self.subscribers = [self.session.declare_subscriber(k, self._heard) for k in attempts]

    def _heard(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.startswith(self.dso_prefix):
            self.heard["heard_dso"] += 1
        elif key in self.neighbour_critics:
            self.heard["heard_neighbour_critics"] += 1
        else:
            self.heard["heard_forbidden"] += 1
            self.forbidden_keys.add(key)

    def update(self) -> dict[str, float]:
        diag = super().update()
        if self.session is not None and self.episodes >= self.settings.listen_episodes:
            self.session.close()
            self.session = None
        if self.forbidden_keys:
            print(f"heard what it may not: {sorted(self.forbidden_keys)}", file=sys.stderr)
        return diag | {name: float(self.heard[name]) for name in self.metric_names}

    def critic_vector(self) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)

    def load_critic_vector(self, v: np.ndarray) -> None:
        pass
