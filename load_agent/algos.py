"""The algorithms as data: what each one shares, constrains and steps with.

``ALGOS`` is the one table; the learner branches on an algorithm's ``AlgoSpec`` fields, never on
its name. ``load_agent.learner_kind`` turns each name into a ``LearnerKind`` (what the launcher
and the CLI need), as it turns a plug-in ``module:Class`` into one.

| algo         | loads | actor reward r_t             | critic input | cost constraint     | step |
|--------------|-------|------------------------------|--------------|---------------------|------|
| cmacpo       | own   | own r_i, consensus V (43)    | public+own   | own allowance (7)   | CPO  |
| macpo        | own   | own r_i, local V             | public+own   | own allowance       | CPO  |
| case2        | own   | own r_i, consensus V         | public+own   | none                | TRPO |
| cpo          | all   | team reward (sum)            | public+all   | total allowance     | CPO  |
| ppo-penalty  | all   | team reward - penalty        | public+all   | penalty in reward   | PPO  |
| ppo-lag      | all   | team reward                  | public+all   | Lagrange multiplier | PPO  |
| case1        | own   | -                            | -            | -                   | none |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Algo = Literal["cmacpo", "macpo", "cpo", "ppo-penalty", "ppo-lag", "case1", "case2"]


@dataclass(frozen=True)
class AlgoSpec:
    """One algorithm. ``centralised``: one learner holds every load and its critics see every
    private input; ``shares_critic``: consensus (53) averages the reward critic over the graph;
    ``constraint``: how the allowance enters (trust-region: the CPO step's linearised constraint);
    ``step``: the actor update (trpo is cpo without the cost; none: a fixed default schedule)."""

    centralised: bool
    shares_critic: bool
    constraint: Literal["none", "trust-region", "penalty", "lagrange"]
    step: Literal["cpo", "trpo", "ppo", "none"]

    @property
    def learns(self) -> bool:
        return self.step != "none"

    @property
    def trust_region(self) -> bool:
        return self.step in ("cpo", "trpo")


ALGOS: dict[Algo, AlgoSpec] = {
    "cmacpo": AlgoSpec(
        centralised=False, shares_critic=True, constraint="trust-region", step="cpo"
    ),
    "macpo": AlgoSpec(
        centralised=False, shares_critic=False, constraint="trust-region", step="cpo"
    ),
    "cpo": AlgoSpec(centralised=True, shares_critic=False, constraint="trust-region", step="cpo"),
    "ppo-penalty": AlgoSpec(
        centralised=True, shares_critic=False, constraint="penalty", step="ppo"
    ),
    "ppo-lag": AlgoSpec(centralised=True, shares_critic=False, constraint="lagrange", step="ppo"),
    "case1": AlgoSpec(centralised=False, shares_critic=False, constraint="none", step="none"),
    "case2": AlgoSpec(centralised=False, shares_critic=True, constraint="none", step="trpo"),
}
