"""The static part of the page: the feeder's one-line diagram and who sits where.

Built from the scenario (its network's tree, laid out by ``deploy.view.layout``) and the
agents' daily allowances, which whoever runs the deployment holds in its scenario file; none of
it comes from the bus. A sites bundle's view holds no scenario, only the network's name and
the agents' ids: its page shows no allowance (each is its agent's private data).
"""

from __future__ import annotations

from pydantic import BaseModel

from deploy.scenario.model import Scenario
from deploy.view.layout import one_line_layout
from dso_service.feeder import Network
from dso_service.grid import load_grid


class Feeder(BaseModel):
    """Bus names and positions (depth, row), branches as bus-index pairs, and the agents: their
    ids (bus names), bus indices and daily allowances (t; None: not known to the view), in the
    scenario's order."""

    network: str
    bus_names: list[str]
    x: list[float]
    y: list[float]
    branches: list[tuple[int, int]]
    agent_ids: list[str]
    agent_bus: list[int]
    allowance_t: list[float] | None


def feeder_of(scenario: Scenario) -> Feeder:
    """The scenario's feeder with its agents' allowances."""
    return network_feeder(
        scenario.network, scenario.agent_ids, [a.allowance_t for a in scenario.agents]
    )


def network_feeder(
    network: Network, agent_ids: list[str], allowance_t: list[float] | None = None
) -> Feeder:
    """The feeder of ``network`` with the agents at the buses ``agent_ids`` name."""
    grid = load_grid(network)
    f, t = grid.from_bus.tolist(), grid.to_bus.tolist()
    pos = one_line_layout(grid.n_bus, f, t)
    return Feeder(
        network=grid.name,
        bus_names=list(grid.bus_names),
        x=pos[:, 0].tolist(),
        y=pos[:, 1].tolist(),
        branches=list(zip(f, t, strict=True)),
        agent_ids=agent_ids,
        agent_bus=[grid.bus_index(a) for a in agent_ids],
        allowance_t=allowance_t,
    )
