"""An agent process's private configuration file (written by ``deploy``, read by that agent only).

It holds what this agent may know: its own loads, utility, allowance and meter data, its
learner settings, its neighbours in the communication graph, and the public agent order of
the DSO's Signal. Nothing about the network, the generators or other agents' loads is here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bus_schema.faults import MessageFaults
from bus_schema.timing import Timing
from load_agent.learner_kind import LearnerSpec
from load_agent.loads import LoadParams


class AgentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run: str = Field(description="run id (the key prefix lcdm/<run>)")
    process: str = Field(description="process name, agent-<id> (agent-central for one learner)")
    zenoh_config: Path = Field(description="this process's Zenoh client config (json5)")
    agent_ids: list[str] = Field(min_length=1, description="public: agent order of the Signal")
    loads: list[LoadParams] = Field(min_length=1, description="the loads this process holds")
    uc_mw: list[list[list[float]]] = Field(
        description="own meter data: [n_loads][365 days][24 h] uncontrollable load, MW"
    )
    n_res: int = Field(ge=0, description="renewable units in the public forecast")
    learner: LearnerSpec = Field(description="which learner, its seed and its settings")
    neighbours: list[str] = Field(default_factory=list, description="graph neighbours' ids")
    weights: dict[str, float] = Field(
        default_factory=dict, description="consensus weights (53): own id and each neighbour"
    )
    timing: Timing = Timing()
    checkpoint_dir: Path
    metrics_file: Path
    eval_file: Path
    log_file: Path | None = None
    tensorboard_dir: Path | None = Field(
        None, description="where to write TensorBoard scalars per episode (None: nowhere)"
    )
    faults: MessageFaults | None = Field(
        None, description="message faults of a fault plan this process applies to what it receives"
    )

    @model_validator(mode="after")
    def _consistent(self) -> AgentConfig:
        ids = [p.agent_id for p in self.loads]
        if unknown := sorted(set(ids) - set(self.agent_ids)):
            raise ValueError(f"loads: agent ids {unknown} are not in agent_ids")
        shape = np.shape(self.uc_mw)
        if len(shape) != 3 or shape[0] != len(ids) or shape[2] != 24:
            raise ValueError(f"uc_mw: shape {list(shape)} but must be [{len(ids)}, days, 24]")
        if unknown := sorted(set(self.neighbours) - set(self.agent_ids)):
            raise ValueError(f"neighbours: {unknown} are not agents")
        return self

    @property
    def own_ids(self) -> list[str]:
        return [p.agent_id for p in self.loads]
