"""The episode protocol's deadlines (docs/design.md#deadlines): one model for every process.

The scenario's ``[timing]`` table fills it; the launcher hands the same values to the DSO and
to every agent, so who waits how long for whom is defined here once.
"""

from __future__ import annotations

import time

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
    void_imputed_share: float = Field(
        0.5,
        ge=0,
        le=1,
        description="DSO voids an attempt (runs it again, nobody learns from it) when more "
        "than this share of its agent-hours was imputed",
    )


class Deadline:
    """A deadline ``seconds`` from now that does not run while this process is stopped.

    Between two calls of :meth:`left`, time beyond the wait the caller announced with
    :meth:`waiting` plus ``stall_s`` is taken as a stall (SIGSTOP, a frozen VM) and moves the
    deadline by it: a process that wakes after a stop does not find every peer late at once.
    """

    def __init__(self, seconds: float, stall_s: float = 1.0) -> None:
        self._mark = time.monotonic()
        self.at = self._mark + seconds
        self.stall_s = stall_s
        self.last_stall_s = 0.0
        self._asked = 0.0

    def left(self) -> float:
        """Seconds left (<= 0: passed); sets ``last_stall_s`` to the stall found, if any."""
        now = time.monotonic()
        gap = now - self._mark - self._asked
        self.last_stall_s = gap if gap > self.stall_s else 0.0
        self.at += self.last_stall_s
        self._mark, self._asked = now, 0.0
        return self.at - now

    def waiting(self, timeout_s: float) -> float:
        """Announce a wait of ``timeout_s`` before the next :meth:`left`; returns it."""
        self._asked = max(0.0, timeout_s)
        return self._asked
