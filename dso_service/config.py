"""The DSO process's private configuration file (written by ``deploy``, read by the DSO only).

It holds what the DSO may know: the network (a built-in name, or a feeder with its network
source and its assets inline), the agents' bus names (not their loads), the
bus timing and where to write its state. Nothing about an agent's utility, allowance or meter
data is here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bus_schema.fault_gates import FaultGates
from bus_schema.faults import MessageFaults
from bus_schema.timing import Timing
from dso_service.feeder import Network
from dso_service.grid_changes import GridChanges
from dso_service.opf_paths import DEFAULT_THREADS, OPFPath


class DSOConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run: str = Field(description="run id (the key prefix lcdm/<run>)")
    network: Network = Field(description="a built-in name or a feeder, paths absolute")
    zenoh_config: Path = Field(description="this process's Zenoh client config (json5)")
    agent_ids: list[str] = Field(min_length=1, description="agent ids = their bus names")
    episodes: int = Field(ge=0, description="episodes to run in this phase")
    n_envs: int = Field(ge=1, le=365, description="E parallel days per episode")
    split: Literal["train", "eval"] = "train"
    seed: int = Field(ge=0, default=0)
    horizon: int = Field(ge=1, le=24, default=24)
    agent_power_factor: float = Field(
        gt=0.0, le=1.0, default=0.95, description="power factor of agent demand (Q = P tan phi)"
    )
    timing: Timing = Timing()
    clear_groups: int = Field(
        1,
        ge=1,
        le=365,
        description="groups of days cleared apart within each hour, so the "
        "OPF of one group overlaps the agents' bids for the next (at most E)",
    )
    opf: OPFPath = Field(
        "fast", description="OPF path: fast (one problem per day) or reference (cvxpy block)"
    )
    opf_threads: int = Field(
        DEFAULT_THREADS, ge=1, le=64, description="worker threads of the fast OPF path"
    )
    connection_limit_mw: dict[str, float] = Field(
        default_factory=dict,
        description="each agent's connection limit, MW: a bid above it is cut to it "
        "(MAX_DEMAND_MW for an agent not listed)",
    )
    state_dir: Path = Field(description="checkpoints of the DSO's own state")
    results_file: Path = Field(description="JSON-lines file of network results per hour")
    log_file: Path | None = None
    tensorboard_dir: Path | None = Field(
        None, description="where to write TensorBoard scalars per episode (None: nowhere)"
    )
    grid_changes: GridChanges | None = Field(
        None, description="what-if changes to the network's assets (lcdm replay --into dso)"
    )
    faults: MessageFaults | None = Field(
        None, description="message faults of a fault plan this process applies to what it receives"
    )
    fault_gates: FaultGates | None = Field(
        None, description="process faults of a fault plan: hours to hold until they have fired"
    )

    @model_validator(mode="after")
    def _unique_agents(self) -> DSOConfig:
        if len(set(self.agent_ids)) != len(self.agent_ids):
            raise ValueError(f"agent_ids: duplicates in {self.agent_ids}")
        return self
