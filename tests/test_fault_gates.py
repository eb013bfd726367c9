"""The DSO's rendezvous with the supervisor: an hour a process fault is due at is held until
the supervisor's log has the fault."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from bus_schema.fault_gates import FAULT_INJECTED, FAULT_MISSED, FaultGates, Gatekeeper
from bus_schema.jsonlog import append_event


def _gates(tmp_path: Path, timeout_s: float = 5.0) -> FaultGates:
    return FaultGates(
        supervisor_log=tmp_path / "supervisor.jsonl",
        due=[(3, 1, 2), (0, 2, 0)],
        timeout_s=timeout_s,
    )


def test_an_hour_before_every_fault_is_not_held(tmp_path: Path) -> None:
    tic = time.monotonic()
    assert Gatekeeper(_gates(tmp_path)).hold(1, 1) == []
    assert time.monotonic() - tic < 0.5


def test_the_fault_hour_is_held_until_the_supervisor_logs_it(tmp_path: Path) -> None:
    gate = Gatekeeper(_gates(tmp_path))
    log = tmp_path / "supervisor.jsonl"

    def fire() -> None:
        time.sleep(0.3)
        append_event(log, "supervisor", FAULT_INJECTED, plan_entry=3, kind="stop")

    tic = time.monotonic()
    threading.Thread(target=fire).start()
    assert gate.hold(1, 2) == []
    assert time.monotonic() - tic >= 0.3
    tic = time.monotonic()
    assert gate.hold(1, 3) == []  # fired once: later hours are not held for it
    assert time.monotonic() - tic < 0.5


def test_a_missed_fault_opens_the_hour_and_a_later_hour_waits_for_every_fault_due(
    tmp_path: Path,
) -> None:
    log = tmp_path / "supervisor.jsonl"
    append_event(log, "supervisor", FAULT_MISSED, plan_entry=0, kind="kill")
    append_event(log, "supervisor", FAULT_INJECTED, plan_entry=3, kind="stop")
    assert Gatekeeper(_gates(tmp_path)).hold(5, 0) == []  # a restarted DSO: both already fired


def test_a_silent_supervisor_costs_at_most_the_timeout_once(tmp_path: Path) -> None:
    gate = Gatekeeper(_gates(tmp_path, timeout_s=0.2))
    tic = time.monotonic()
    assert gate.hold(2, 5) == [0, 3]
    assert 0.2 <= time.monotonic() - tic < 1.0
    assert gate.hold(2, 6) == []
