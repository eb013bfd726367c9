"""The static part of the page: the feeder's one-line diagram and who sits where.

Built from the scenario (its network's tree, laid out by ``deploy.view.layout``) and the
agents' daily allowances, which whoever runs the deployment holds in its scenario file; none of
it comes from the bus.
"""

from __future__ import annotations

from pydantic import BaseModel

from deploy.scenario.model import Scenario
from deploy.view.layout import one_line_layout
from dso_service.grid import load_grid


class Feeder(BaseModel):
    """Bus names and positions (depth, row), branches as bus-index pairs, and the agents: their
    ids (bus names), bus indices and daily allowances (t), in the scenario's order."""

    network: str
    bus_names: list[str]
    x: list[float]
    y: list[float]
    branches: list[tuple[int, int]]
    agent_ids: list[str]
    agent_bus: list[int]
    allowance_t: list[float]


def feeder_of(scenario: Scenario) -> Feeder:
    grid = load_grid(scenario.network)
    f, t = grid.from_bus.tolist(), grid.to_bus.tolist()
    pos = one_line_layout(grid.n_bus, f, t)
    return Feeder(
        network=grid.name,
        bus_names=list(grid.bus_names),
        x=pos[:, 0].tolist(),
        y=pos[:, 1].tolist(),
        branches=list(zip(f, t, strict=True)),
        agent_ids=scenario.agent_ids,
        agent_bus=[grid.bus_index(a) for a in scenario.agent_ids],
        allowance_t=[a.allowance_t for a in scenario.agents],
    )
