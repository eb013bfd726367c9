"""Who the DSO waits for: each agent's status in the current attempt of an episode.

The transitions are the rows of the fault table in docs/design.md#faults; the DSO process
(``dso_service.process``) calls them as liveliness changes and messages arrive. Pure state, no
bus: tested on its own.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum


class Status(StrEnum):
    """An agent's part in the current attempt."""

    IN = "in"
    """Expected: its bids and its Ready are waited for."""
    LATE = "late"
    """Let a bid deadline pass in this attempt: its bids are still taken, it is not waited for
    until it bids in time again."""
    WITHDRAWN = "withdrawn"
    """Said it cannot follow this attempt (``Ready.withdrawn``): not waited for in it."""
    GONE = "gone"
    """Its liveliness token is down."""
    RETURNED = "returned"
    """Its token came back during this attempt before it had bid in it: waited for once it
    bids in the attempt, and from the next attempt on (a restarted or just-continued process
    cannot follow an attempt it has not seen begin)."""


class Attendance:
    """Each agent's :class:`Status`, the agents that bid in the current attempt, and the
    absent agents that already cost a rejoin wait (not waited for again until they are back)."""

    def __init__(self, agent_ids: Iterable[str]) -> None:
        self.status: dict[str, Status] = dict.fromkeys(agent_ids, Status.GONE)
        self.took_part: set[str] = set()
        self.waited: set[str] = set()
        self.in_attempt = False
        self.hour = -1  # the latest hour of the attempt opened
        self.went_at: dict[str, int] = {}  # the hour open when its token went, in this attempt

    # --- views --------------------------------------------------------------------------
    def live(self) -> set[str]:
        return {a for a, s in self.status.items() if s is not Status.GONE}

    def expected(self) -> set[str]:
        """The agents waited for now."""
        return {a for a, s in self.status.items() if s is Status.IN}

    def late(self) -> set[str]:
        return {a for a, s in self.status.items() if s is Status.LATE}

    def gone(self, agent_ids: Iterable[str]) -> set[str]:
        return {a for a in agent_ids if self.status[a] is Status.GONE}

    def to_rejoin(self) -> set[str]:
        """Absent agents worth a rejoin wait: gone, and not yet waited for in this absence."""
        return {a for a, s in self.status.items() if s is Status.GONE} - self.waited

    # --- transitions --------------------------------------------------------------------
    def token(self, agent_id: str, alive: bool) -> None:
        """Its liveliness token appeared or disappeared."""
        if not alive:
            self.status[agent_id] = Status.GONE
            self.went_at[agent_id] = self.hour
        elif self.status[agent_id] is Status.GONE:
            returned = self.in_attempt and agent_id not in self.took_part
            self.status[agent_id] = Status.RETURNED if returned else Status.IN
            self.waited.discard(agent_id)

    def rejoin_waited(self, agent_ids: Iterable[str]) -> None:
        """These absent agents cost a rejoin wait: not waited for again until they are back."""
        self.waited |= set(agent_ids)

    def begin_attempt(self) -> None:
        """A new attempt: every live agent is expected again, except a late one (it is not
        waited for until it bids in time or its token comes back, so a stopped agent costs
        one deadline, not one per attempt), unless no other agent is left to wait for."""
        self.in_attempt = True
        self.took_part.clear()
        self.hour = -1
        self.went_at.clear()
        for a, s in self.status.items():
            if s in (Status.WITHDRAWN, Status.RETURNED):
                self.status[a] = Status.IN
        if not self.expected():
            for a, s in self.status.items():
                if s is Status.LATE:
                    self.status[a] = Status.IN

    def end_attempt(self) -> None:
        self.in_attempt = False

    def open_hour(self, t: int) -> None:
        """Hour ``t`` of the attempt opens (its first Signal goes out)."""
        self.hour = t

    def bid(self, agent_id: str, in_time: bool, t: int) -> None:
        """It bid for hour ``t`` of the current attempt (``in_time``: for a slot still open). A
        bid is proof of life too, so an agent whose token change was lost is expected again;
        but not a bid for an hour no later than the one open when its token went: that bid
        was sent before the agent went (its token's end can overtake its last bid, which
        travels another path) and the agent is not waited for again."""
        self.took_part.add(agent_id)
        if self.status[agent_id] is Status.GONE and t <= self.went_at.get(agent_id, -1):
            return
        if self.status[agent_id] in (Status.RETURNED, Status.GONE) or (
            in_time and self.status[agent_id] is Status.LATE
        ):
            self.status[agent_id] = Status.IN
            self.waited.discard(agent_id)

    def missed(self, agent_ids: Iterable[str]) -> None:
        """They let a bid deadline pass: that was their full wait for this absence (if they
        go, the next attempt's start does not wait for them again)."""
        for a in agent_ids:
            if self.status[a] is Status.IN:
                self.status[a] = Status.LATE
            self.waited.add(a)

    def withdrew(self, agent_id: str) -> None:
        """It said it cannot follow the current attempt."""
        if self.status[agent_id] is not Status.GONE:
            self.status[agent_id] = Status.WITHDRAWN
