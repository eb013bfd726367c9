"""Message faults on liveliness (issue 16).

The injector is checked on liveliness changes on its own and inside an Inbox over a real
router (real tokens); the plan check on alive keys.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bus_schema import keys
from bus_schema.faults import Hold, Injector, MessageFaults, MessageRule
from bus_schema.inbox import Inbox, Liveliness
from bus_schema.jsonlog import read_log, setup_logging
from bus_schema.session import Bus
from deploy.acl import speakers
from deploy.faults.plan import check_plan, parse_plan
from deploy.router import start_router_process
from deploy.scenario import load_scenario
from tests.bus_procs import Client

SCN = load_scenario("ieee33")
PROCESSES = ["dso", *(f"agent-{a}" for a in SCN.agent_ids)]
RUN = "tmatrix"


def _injector(tmp_path: Path, *rules: MessageRule) -> Injector:
    logger = setup_logging("test", tmp_path / "test.jsonl")
    return Injector(MessageFaults(seed=3, rules=list(rules)), logger)


def _injected(tmp_path: Path) -> list[str]:
    return [e["kind"] for e in read_log(tmp_path / "test.jsonl") if e["event"] == "fault injected"]


def test_liveliness_changes_are_dropped_duplicated_reordered_and_delayed(tmp_path: Path) -> None:
    k12, k17, k19 = (keys.alive_agent_key(RUN, a) for a in ("12", "17", "19"))
    dso = keys.alive_dso_key(RUN)
    inj = _injector(
        tmp_path,
        MessageRule(kind="drop", keys=[k12]),
        MessageRule(kind="duplicate", keys=[k17]),
        MessageRule(kind="reorder", keys=[k19]),
        MessageRule(kind="delay", keys=[dso], delay_ms=200.0),
    )
    hold = Hold()
    gone12, up17, up19 = ("live", k12, False), ("live", k17, True), ("live", k19, True)
    gone_dso = ("live", dso, False)
    assert inj.admit(gone12, hold) == []  # the change is lost
    assert inj.admit(up17, hold) == [up17, up17]
    assert inj.admit(up19, hold) == []  # held back ...
    assert inj.admit(up17, hold) == [up17, up17, up19]  # ... and seen after the next change
    sent = time.monotonic()
    assert inj.admit(gone_dso, hold) == []
    while not (out := hold.release()):
        time.sleep(0.01)
    assert out == [gone_dso] and time.monotonic() - sent >= 0.2
    assert _injected(tmp_path) == ["drop", "duplicate", "reorder", "duplicate", "delay"]


def test_corrupt_and_cut_leave_liveliness_alone(tmp_path: Path) -> None:
    """A corrupt rule has no bytes to damage in a liveliness change, and a cut (a loopback
    partition, where the tokens stay up) acts on payloads only."""
    alive = keys.everything_alive(RUN)
    inj = _injector(
        tmp_path,
        MessageRule(kind="corrupt", keys=[alive]),
        MessageRule(kind="cut", keys=[keys.everything(RUN)], duration_s=60.0),
    )
    hold = Hold()
    inj.observe(0, 0)  # the cut begins at episode 0, hour 0
    change = ("live", keys.alive_agent_key(RUN, "12"), True)
    assert inj.admit(change, hold) == [change]
    assert inj.admit(("msg", keys.bid_key(RUN, "12"), b"\x90"), hold) == []  # the cut is on
    assert _injected(tmp_path) == ["cut"]


def _check(text: str) -> None:
    check_plan(parse_plan(text, "p.toml"), PROCESSES, SCN.agent_ids, 24, "p.toml")


@pytest.mark.parametrize("kind", ["drop", "delay", "duplicate", "reorder"])
@pytest.mark.parametrize("key", ["alive/**", "alive/dso", "alive/agent/12", "alive/agent/*"])
def test_the_plan_check_accepts_alive_keys(kind: str, key: str) -> None:
    delay = "\ndelay_ms = 50" if kind == "delay" else ""
    _check(f'[[fault]]\nkind = "{kind}"\nkeys = ["{key}"]\nprobability = 0.3{delay}')


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        (
            "alive/**",
            "fault[0] (corrupt) keys: 'alive/**' matches liveliness keys (alive/...): corrupt "
            "does not apply to a liveliness change (only drop, delay, duplicate, reorder do)",
        ),
        ("**", "'**' matches liveliness keys"),
        ("alive/agent/99", "'alive/agent/99' matches no message key of the contract"),
    ],
)
def test_the_plan_check_refuses_corrupt_liveliness(key: str, expected: str) -> None:
    with pytest.raises(ValueError, match=re.escape(expected)):
        _check(f'[[fault]]\nkind = "corrupt"\nkeys = ["{key}"]\nprobability = 0.3')


@pytest.fixture
def router(tmp_path: Path) -> Iterator[Path]:
    proc, _ = start_router_process(
        SCN.agent_ids, SCN.edges, tmp_path, speakers=speakers(SCN.agent_ids), run=RUN
    )
    yield tmp_path / "zenoh"
    proc.terminate()
    proc.wait(10)


@pytest.mark.integration
def test_inbox_over_the_router_applies_faults_to_liveliness(router: Path) -> None:
    """The DSO watches three agents' real tokens: 12's changes dropped, 17's duplicated; 19's
    pass. It sees 17 appear twice, 19 once, 12 never, then 17 and 19 go (17 twice)."""
    faults = MessageFaults(
        seed=5,
        rules=[
            MessageRule(kind="drop", keys=[keys.alive_agent_key(RUN, "12")]),
            MessageRule(kind="duplicate", keys=[keys.alive_agent_key(RUN, "17")]),
        ],
    )
    logger = setup_logging("dso", router / "dso.jsonl", logging.INFO)
    agents = {a: Client(router / f"agent-{a}.json5") for a in ("12", "17", "19")}
    seen: list[tuple[str | None, bool]] = []

    def drain(until: int) -> None:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and len(seen) < until:
            if isinstance(item := inbox.next(0.5), Liveliness):
                seen.append((keys.alive_agent_of(item.key), item.alive))
        while isinstance(item := inbox.next(1.0), Liveliness):  # nothing more on its way
            seen.append((keys.alive_agent_of(item.key), item.alive))

    with Bus(router / "dso.json5") as bus:
        inbox = Inbox(bus.session, logger, faults=Injector(faults, logger))
        inbox.watch_liveliness(keys.alive_agent_key(RUN, keys.ANY_AGENT))
        for a, c in agents.items():
            assert c.opened()
            c.call("token", key=keys.alive_agent_key(RUN, a))
        drain(3)
        for c in agents.values():
            c.close()
        drain(6)
        inbox.close()
    assert sorted(seen[:3]) == [("17", True), ("17", True), ("19", True)]
    assert sorted(seen[3:]) == [("17", False), ("17", False), ("19", False)]
    injected = [e for e in read_log(router / "dso.jsonl") if e["event"] == "fault injected"]
    assert sorted(e["kind"] for e in injected) == ["drop", "drop", "duplicate", "duplicate"]
