"""Scenarios: one TOML file per deployment, validated, then split into private process files.

A scenario names the network (a built-in one or a feeder of one's own, ``dso_service.feeder``;
its paths relative to the scenario file), every agent's private load parameters (with the column of
deploy's meter data its uncontrollable load comes from), the communication graph and the bus timing.
``deploy`` is the only reader of a whole scenario; each process receives only its own part.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bus_schema.timing import Timing
from deploy.scenario.meters import N_AGENT_SERIES, load_meters
from dso_service.feeder import Network
from dso_service.grid import load_grid
from load_agent.loads import LoadParams

CONNECTION_MARGIN = 1.5
"""Default connection limit over the most a load can draw (a bid above it is cut to it)."""


class AgentSpec(LoadParams):
    """An agent's private load parameters plus where its meter data comes from."""

    profile: int = Field(
        ge=0,
        lt=N_AGENT_SERIES,
        description="column of deploy/scenario/data/meters.npz's agent_load",
    )
    connection_mw: float | None = Field(
        None,
        gt=0,
        description="the connection limit the DSO holds for this customer, MW; default "
        "CONNECTION_MARGIN x the most the load can draw (p_uc_mw + p_a_max_mw + p_tr_mw)",
    )

    @property
    def connection_limit_mw(self) -> float:
        peak = self.p_uc_mw + self.p_a_max_mw + self.p_tr_mw  # the meter data peak at 1.0 p.u.
        return self.connection_mw if self.connection_mw is not None else CONNECTION_MARGIN * peak

    def meter_mw(self) -> np.ndarray:
        """This agent's own meter data, [365 days, 24 h] MW (its column x ``p_uc_mw``)."""
        return load_meters().days_mw(self.profile, self.p_uc_mw)


class Scenario(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    network: Network = Field(
        description="a built-in network name, or a [network] table: a feeder of one's own"
    )
    horizon: int = Field(24, ge=1, le=24)
    allowance_total_t: float = Field(gt=0, description="sum of the agents' daily allowances")
    agent_power_factor: float = Field(0.95, gt=0, le=1)
    agents: list[AgentSpec] = Field(min_length=1)
    edges: list[tuple[str, str]] = Field(description="communication graph, agent-id pairs")
    timing: Timing = Timing()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        ids = self.agent_ids
        if len(set(ids)) != len(ids):
            raise ValueError(f"agents: duplicate agent_id in {ids}")
        for a, b in self.edges:
            if a not in ids or b not in ids or a == b:
                raise ValueError(f"edges: ({a}, {b}) must join two different known agents")
        if not _connected(ids, self.edges):
            raise ValueError("edges: the communication graph must be connected")
        total = sum(a.allowance_t for a in self.agents)
        if abs(total - self.allowance_total_t) > 1e-6:
            raise ValueError(
                f"allowance_total_t: {self.allowance_total_t} but the agents' sum is {total:g}"
            )
        return self

    @property
    def agent_ids(self) -> list[str]:
        return [a.agent_id for a in self.agents]


def _connected(nodes: list[str], edges: list[tuple[str, str]]) -> bool:
    seen, frontier = {nodes[0]}, [nodes[0]]
    while frontier:
        n = frontier.pop()
        for a, b in edges:
            for x, y in ((a, b), (b, a)):
                if x == n and y not in seen:
                    seen.add(y)
                    frontier.append(y)
    return seen == set(nodes)


def builtin_scenarios() -> list[str]:
    return sorted(
        p.name.removesuffix(".toml")
        for p in resources.files("deploy.scenario.builtin").iterdir()
        if p.name.endswith(".toml")
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (``ieee33``) or a TOML file by path, its agents checked to be
    at buses of its network (which builds the network on first use); errors name the field."""
    path = Path(name_or_path)
    base = resources.files("deploy.scenario.builtin") if path.suffix != ".toml" else path.parent
    if path.suffix != ".toml":
        if str(name_or_path) not in builtin_scenarios():
            raise ValueError(
                f"scenario {name_or_path!r}: not a .toml file and not one of {builtin_scenarios()}"
            )
        text = (
            resources.files("deploy.scenario.builtin").joinpath(f"{name_or_path}.toml").read_text()
        )
    else:
        text = path.read_text()
    try:
        scn = Scenario.model_validate(tomllib.loads(text), context={"base_dir": str(base)})
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"scenario {name_or_path}: invalid TOML: {err}") from None
    load_grid(scn.network).check_buses(scn.agent_ids, f"scenario {name_or_path}: agents")
    return scn
