"""The episode protocol's deadlines (docs/design.md#deadlines): one model for every process.

The scenario's ``[timing]`` table fills it; the launcher hands the same values to the DSO and
to every agent, so who waits how long for whom is defined here once.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Timing(BaseModel):
    """How long each side of the episode protocol waits, seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    start_deadline_s: float = Field(120.0, gt=0, description="DSO waits this long for agents")
    rejoin_deadline_s: float = Field(
        15.0, gt=0, description="DSO waits this long for a missing agent at each episode start"
    )
    bid_deadline_s: float = Field(10.0, gt=0, description="DSO waits this long for an hour's bids")
    ready_deadline_s: float = Field(300.0, gt=0, description="DSO waits this long for Ready")
    consensus_deadline_s: float = Field(20.0, gt=0, description="agents wait for neighbours")
    dso_grace_s: float = Field(
        60.0, gt=0, description="an agent exits when the DSO is gone this long"
    )
