"""Process faults on the DSO's clock: the DSO waits for the supervisor at a fault's hour.

The supervisor (``deploy.faults.supervisor``) fires a process fault (kill, stop, router
restart, partition) when the DSO's log says the fault's hour has opened. An hour can last
10 ms, and a loaded machine can take longer than that to read the log and send the signal, so
without a rendezvous the fault lands hours late. With :class:`FaultGates` in its config, the
DSO logs ``hour open`` and then holds that hour's signals until the supervisor's log has the
fault (fired, or found its target not running), at most ``timeout_s``.
"""

from __future__ import annotations

import time
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from bus_schema.jsonlog import LogTail

FAULT_INJECTED = "fault injected"
FAULT_MISSED = "fault missed: process not running"
"""The supervisor's events for a process fault it fired, or whose target was not running."""


class FaultGates(BaseModel):
    """The plan's process faults as the DSO needs them: where the supervisor logs and when
    each fault is due."""

    model_config = ConfigDict(extra="forbid")

    supervisor_log: Path = Field(description="the supervisor's JSON-lines log")
    due: list[tuple[int, int, int]] = Field(
        min_length=1, description="(plan entry, episode, hour) of each process fault"
    )
    timeout_s: float = Field(10.0, gt=0.0, description="wait at most this long for one fault")


class Gatekeeper:
    """Holds an hour until every process fault due by then has been fired."""

    def __init__(self, gates: FaultGates) -> None:
        self.gates = gates
        self.fired: set[int] = set()
        self._tail = LogTail(gates.supervisor_log)

    def _read(self) -> None:
        for e in self._tail.new():
            if e.get("event") in (FAULT_INJECTED, FAULT_MISSED) and "plan_entry" in e:
                self.fired.add(int(e["plan_entry"]))

    def hold(self, episode: int, hour: int, poll_s: float = 0.002) -> list[int]:
        """Wait until the faults due at or before (``episode``, ``hour``) have fired; the plan
        entries given up on after ``timeout_s`` (the supervisor did not answer)."""
        waiting = {i for i, e, h in self.gates.due if (e, h) <= (episode, hour)} - self.fired
        deadline = time.monotonic() + self.gates.timeout_s
        while waiting:
            self._read()
            waiting -= self.fired
            if not waiting or time.monotonic() >= deadline:
                break
            time.sleep(poll_s)
        self.fired |= waiting  # given up on: not waited for again
        return sorted(waiting)
