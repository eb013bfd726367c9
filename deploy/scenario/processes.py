"""The processes a scenario is split into: the agent ids each speaks for, each agent's
neighbours on the communication graph, and each process's learner settings.

The one split the launcher (``deploy.run``), the router's access control (``deploy.bus``) and
the in-process simulator (``deploy.experiments.simulate``) share, so it imports none of them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from bus_schema import keys
from load_agent.learner_kind import LearnerSpec, learner_kind

CENTRAL_PROCESS = "agent-central"
"""The one process of a centralised learner, speaking for every agent id."""


def neighbours(agent_ids: Sequence[str], edges: Sequence[tuple[str, str]]) -> dict[str, set[str]]:
    """Undirected adjacency of the communication graph; every edge end must be a known agent."""
    adj: dict[str, set[str]] = {a: set() for a in agent_ids}
    for a, b in edges:
        for end in (a, b):
            if end not in adj:
                raise ValueError(f"edge ({a!r}, {b!r}): agent {end!r} is not a known agent")
        if a == b:
            raise ValueError(f"edge ({a!r}, {b!r}): self-loop")
        adj[a].add(b)
        adj[b].add(a)
    return adj


def speakers(agent_ids: Sequence[str], algo: str | None = None) -> dict[str, list[str]]:
    """Process name -> the agent ids it speaks for: ``agent-<id>`` for ``<id>``, or one
    ``agent-central`` for all of them when ``algo`` (built-in or plug-in) is centralised."""
    if algo is not None:
        try:
            centralised = learner_kind(algo).centralised
        except ValueError as err:
            raise ValueError(f"algo: {err}") from None
        if centralised:
            return {CENTRAL_PROCESS: list(agent_ids)}
    return {keys.agent_process(a): [a] for a in agent_ids}


def learner_spec(algo: str, seed: int, k: int, settings: Mapping[str, Any]) -> LearnerSpec:
    """The learner of the k-th process of ``speakers``: ``algo`` with ``settings`` (``--set``),
    seeded ``seed * 1000 + k`` (the one seed rule of the launcher and the in-process
    simulator)."""
    return LearnerSpec(algo=algo, seed=seed * 1000 + k, settings=dict(settings))
