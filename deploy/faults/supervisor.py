"""The supervisor's side of a fault plan: process and link faults, fired on the DSO's clock.

``kill`` is SIGKILL (the supervisor then restarts the process as after any crash); ``stop`` is
SIGSTOP, then SIGCONT after ``duration_s``; ``restart-router`` kills the router and starts it
again on the same endpoint, with the same credentials, after ``duration_s``; ``partition``
takes the target's network link down for ``duration_s`` with ``--hosts netns`` (without it,
the processes cut the traffic themselves, see ``deploy.faults.plan.message_faults``). A fault
fires once, when the DSO opens hour ``at_hour`` of episode ``at_episode`` or anything later;
the DSO holds that hour's signals until the fault is in this log (``bus_schema.fault_gates``), so
it lands on its hour however loaded the machine.
Every fault is a ``fault injected`` line in ``logs/supervisor.jsonl`` (kind, target, episode,
hour), and its end a ``fault ended`` line.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path
from typing import Protocol

from bus_schema.fault_gates import FAULT_INJECTED, FAULT_MISSED
from bus_schema.jsonlog import LogTail, append_event
from deploy.faults.plan import ROUTER, FaultPlan, ProcessFault

SUPERVISOR = "supervisor"


class Target(Protocol):
    """What the supervisor can do to a supervised process."""

    def send(self, signum: int) -> bool: ...

    def kill(self, restart_in_s: float | None = None) -> bool: ...


class Links(Protocol):
    """Network links of the processes (``deploy.bus.netns.Hosts``)."""

    def link(self, name: str, up: bool) -> None: ...


class FaultSchedule:
    """The plan's process and link faults still to fire, and the undo steps still due."""

    def __init__(self, plan: FaultPlan, log_file: Path, links: Links | None = None) -> None:
        self.pending = plan.process_faults
        self.log_file = log_file
        self.links = links
        self._undo: list[tuple[float, str, str, Callable[[], object]]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def watch(self, dso_log: Path, procs: Mapping[str, Target], every_s: float = 0.02) -> None:
        """Follow the DSO's clock (its ``hour open`` lines) in a thread of its own and fire
        each fault as its hour opens (an hour of E = 1 lasts about 0.1 s)."""

        def follow() -> None:
            tail, clock = LogTail(dso_log), None
            while not self._stop.wait(every_s):
                for e in tail.new():
                    if e.get("event") == "hour open":
                        clock = (int(e["episode"]), int(e["t"]))
                self.tick(clock, procs)

        self._thread = threading.Thread(target=follow, name="faults", daemon=True)
        self._thread.start()

    def _log(self, event: str, **fields: object) -> None:
        append_event(self.log_file, SUPERVISOR, event, "warning", **fields)

    def tick(self, clock: tuple[int, int] | None, procs: Mapping[str, Target]) -> None:
        """Fire every fault due at the DSO's (episode, hour) ``clock``; undo what is over."""
        now = time.monotonic()
        while clock is not None and self.pending:
            index, fault = self.pending[0]
            if clock < (fault.at_episode, fault.at_hour):
                break
            self.pending.pop(0)
            for target in fault.targets:
                self._fire(index, fault, target, procs, clock)
        for due, kind, target, undo in [u for u in self._undo if u[0] <= now]:
            self._undo.remove((due, kind, target, undo))
            undo()
            self._log("fault ended", kind=kind, target=target)

    def finish(self) -> None:
        """Stop following the clock; undo at once what is still in force (continue stopped
        processes, links up)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for _, kind, target, undo in self._undo:
            undo()
            self._log("fault ended", kind=kind, target=target, early=True)
        self._undo.clear()

    def _fire(
        self,
        index: int,
        fault: ProcessFault,
        target: str,
        procs: Mapping[str, Target],
        clock: tuple[int, int],
    ) -> None:
        proc = procs[target]
        done = True
        undo: Callable[[], object] | None = None
        if fault.kind == "kill":
            done = proc.kill()
        elif fault.kind == "restart-router":
            done = procs[ROUTER].kill(restart_in_s=fault.duration_s)
        elif fault.kind == "stop":
            done = proc.send(signal.SIGSTOP)
            undo = partial(proc.send, signal.SIGCONT)
        elif fault.kind == "partition" and self.links is not None:
            self.links.link(target, up=False)
            undo = partial(self.links.link, target, up=True)
        self._log(
            FAULT_INJECTED if done else FAULT_MISSED,
            kind=fault.kind,
            target=target,
            episode=clock[0],
            hour=clock[1],
            plan_entry=index,
            duration_s=fault.duration_s,
        )
        if undo is not None:  # timed from its logged start: in force at least duration_s
            self._undo.append((time.monotonic() + fault.duration_s, fault.kind, target, undo))
