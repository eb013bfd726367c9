"""Fault plans and the receiving-side message faults.

The plan model's errors name the entry and field; ``lcdm faults check`` validates against a
scenario; the split gives each process only its own rules and its own seed. The injector is
checked on its own (what each kind does to a payload) and inside an Inbox over a real router,
where corrupted bytes reach the real codec.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus_schema import Bid, SchemaError, children, decode, encode, keys
from bus_schema.faults import Hold, Injector, MessageFaults, MessageRule
from bus_schema.inbox import Inbox, Received
from bus_schema.jsonlog import read_log, setup_logging
from bus_schema.session import Bus
from deploy.faults.evidence import fault_counts
from deploy.faults.plan import check_plan, load_plan, message_faults, parse_plan
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from tests.bus_procs import Client
from tests.runs import SharedRouter

SCN = load_scenario("ieee33")
PROCESSES = ["dso", *(f"agent-{a}" for a in SCN.agent_ids)]
SPEAKERS = speakers(SCN.agent_ids)
RUN = "tfault"
EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "faults" / "combined.toml"


def _error(text: str) -> str:
    with pytest.raises(ValueError) as err:
        check_plan(parse_plan(text, "p.toml"), PROCESSES, SCN.agent_ids, 24, "p.toml")
    return str(err.value)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('[[fault]]\nkind = "explode"\ntarget = "dso"\nat_episode = 1', "fault[0] kind: unknown"),
        (
            '[[fault]]\nkind = "kill"\ntarget = "agent-99"\nat_episode = 1',
            "fault[0] (kill) target: 'agent-99' is not a process",
        ),
        (
            '[[fault]]\nkind = "drop"\nkeys = ["agent/*/critic"]\nprobability = 1.5',
            "fault[0] (drop) probability: Input should be less than or equal to 1 (got 1.5)",
        ),
        (
            '[[fault]]\nkind = "drop"\nkeys = ["dso/signal"]\nprobability = 0.1\nepisodes = [4, 2]',
            "fault[0] (drop) episodes: window [4, 2] ends before it starts",
        ),
        (
            'seed = 1\n[[fault]]\nkind = "kill"\ntarget = "dso"\nat_episode = 0\n'
            '[[fault]]\nkind = "stop"\ntarget = "agent-12"\nat_episode = 1',
            "fault[1] (stop) duration_s: a stop needs a positive duration_s",
        ),
        (
            '[[fault]]\nkind = "drop"\nkeys = ["agent/*/critc"]\nprobability = 0.1',
            "fault[0] (drop) keys: 'agent/*/critc' matches no message key",
        ),
        (
            '[[fault]]\nkind = "kill"\ntarget = "dso"\nat_episode = 1\nat_hour = 24',
            "fault[0] (kill) at_hour: 24 is outside the horizon 0..23",
        ),
        ('[[fault]]\nkind = "kill"\ntarget = "router"\nat_episode = 1', "use restart-router"),
    ],
)
def test_a_bad_plan_is_refused_naming_the_entry_and_field(text: str, expected: str) -> None:
    assert expected in _error(text)


@pytest.mark.integration  # three CLI processes
def test_faults_check_accepts_the_example_and_refuses_a_bad_target(tmp_path: Path) -> None:
    def check(plan: Path, *extra: str) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", "deploy.cli", "faults", "check", str(plan), *extra]
        return children.run(argv, capture_output=True, text=True, timeout=60)

    ok = check(EXAMPLE, "--scenario", "ieee33")
    assert ok.returncode == 0, ok.stderr
    assert "fault[0]: kill agent-17 at episode 2 hour 10" in ok.stdout
    # a centralised learner has no agent-17 process
    central = check(EXAMPLE, "--scenario", "ieee33", "--algo", "cpo")
    assert central.returncode == 2
    assert "fault[0] (kill) target: 'agent-17' is not a process" in central.stderr


def test_each_process_gets_its_own_rules_and_seed() -> None:
    plan = parse_plan(
        'seed = 7\n[[fault]]\nkind = "drop"\nkeys = ["agent/*/critic"]\nprobability = 0.2\n'
        '[[fault]]\nkind = "corrupt"\nkeys = ["agent/*/bid"]\nprobability = 0.1\ntarget = "dso"\n'
        '[[fault]]\nkind = "partition"\ntarget = "agent-17"\nat_episode = 1\nduration_s = 12'
    )
    dso = message_faults(plan, "dso", RUN, 3, SPEAKERS)
    a17 = message_faults(plan, "agent-17", RUN, 3, SPEAKERS)
    a12 = message_faults(plan, "agent-12", RUN, 3, SPEAKERS)
    assert dso is not None and a17 is not None and a12 is not None
    assert [r.kind for r in dso.rules] == ["drop", "corrupt", "cut"]
    assert [r.kind for r in a12.rules] == ["drop", "cut"]
    # the partitioned process hears nothing; the others do not hear it
    assert a17.rules[1].keys == [keys.everything(RUN)]
    assert a12.rules[1].keys == [keys.agent_messages(RUN, "17")]
    assert dso.rules[0].keys == [keys.critic_key(RUN, keys.ANY_AGENT)]
    assert len({dso.seed, a17.seed, a12.seed}) == 3
    assert message_faults(plan, "dso", RUN, 3, SPEAKERS) == dso  # same plan and run: same seed
    assert message_faults(plan, "dso", RUN, 4, SPEAKERS).seed != dso.seed
    assert message_faults(load_plan(EXAMPLE), "dso", RUN, 0, SPEAKERS) is not None


def _bid(t: int) -> bytes:
    return encode(Bid(run=RUN, episode=0, t=t, demand_mw=np.array([0.1, 0.2])))


def _injector(tmp_path: Path, *rules: MessageRule, seed: int = 1) -> Injector:
    logger = setup_logging("test", tmp_path / "test.jsonl")
    return Injector(MessageFaults(seed=seed, rules=list(rules)), logger)


def test_corrupted_payloads_never_decode(tmp_path: Path) -> None:
    key = keys.bid_key(RUN, "12")
    inj = _injector(tmp_path, MessageRule(kind="corrupt", keys=[key], probability=1.0))
    hold = Hold()
    for t in range(200):
        [(_, _, damaged)] = inj.admit(("msg", key, _bid(t % 24)), hold)
        with pytest.raises(SchemaError) as err:
            decode(key, damaged)
        assert err.value.field == "payload" and not err.value.reason.endswith("()")
    with pytest.raises(SchemaError, match=r"FormatError\)$"):
        decode(key, b"\xc1")  # msgpack's own message for this byte is empty


def test_duplicate_reorder_and_delay(tmp_path: Path) -> None:
    k12, k17, k19 = (keys.bid_key(RUN, a) for a in ("12", "17", "19"))
    inj = _injector(
        tmp_path,
        MessageRule(kind="duplicate", keys=[k12]),
        MessageRule(kind="reorder", keys=[k17]),
        MessageRule(kind="delay", keys=[k19], delay_ms=200.0),
    )
    hold = Hold()
    a, b, c = (("msg", k, _bid(0)) for k in (k12, k17, k19))
    assert inj.admit(a, hold) == [a, a]
    assert inj.admit(b, hold) == []  # held back ...
    assert inj.admit(a, hold) == [a, a, b]  # ... and delivered after the next payload
    sent = time.monotonic()
    assert inj.admit(c, hold) == []
    while not (out := hold.release()):
        time.sleep(0.01)
    assert out == [c] and time.monotonic() - sent >= 0.2
    # a reordered payload with nothing after it still arrives, late
    assert inj.admit(b, hold) == [] and hold.next_due() <= time.monotonic() + 1.0
    events = [e for e in read_log(tmp_path / "test.jsonl") if e["event"] == "fault injected"]
    assert [e["kind"] for e in events] == ["duplicate", "reorder", "duplicate", "delay", "reorder"]
    counts = fault_counts(tmp_path)["by_target"]
    assert counts == {"test": {"delay": 1, "duplicate": 2, "reorder": 2}}


def test_episode_window_and_cut(tmp_path: Path) -> None:
    key = keys.bid_key(RUN, "12")
    item = ("msg", key, _bid(0))
    inj = _injector(
        tmp_path,
        MessageRule(kind="drop", keys=[key], episodes=(2, 3)),
        MessageRule(
            kind="cut", keys=[keys.everything(RUN)], at_episode=5, at_hour=3, duration_s=0.3
        ),
    )
    hold = Hold()
    delivered = []
    for episode in range(7):
        inj.observe(episode, 0)
        if episode == 5:
            assert inj.admit(item, hold) == [item]  # hour 0 of episode 5: the cut is at hour 3
            inj.observe(5, 3)
        delivered.append(bool(inj.admit(item, hold)))
        if episode == 5:
            time.sleep(0.35)
            assert inj.admit(item, hold) == [item]  # the cut is over
    assert delivered == [True, True, False, False, True, False, True]


@pytest.mark.integration
def test_inbox_over_the_router_applies_faults_before_the_codec(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    """The DSO's role receives 40 bids from each of three agents: 12's corrupted (every one
    rejected by the codec and counted), 17's duplicated, 19's half dropped."""
    n = 40
    k12, k17, k19 = (keys.bid_key(RUN, a) for a in ("12", "17", "19"))
    faults = MessageFaults(
        seed=5,
        rules=[
            MessageRule(kind="corrupt", keys=[k12]),
            MessageRule(kind="duplicate", keys=[k17]),
            MessageRule(kind="drop", keys=[k19], probability=0.5),
        ],
    )
    logger = setup_logging("dso", tmp_path / "dso.jsonl", logging.INFO)
    agents = {a: Client(bus_router.zenoh / f"agent-{a}.json5") for a in ("12", "17", "19")}
    got: dict[str, list[int]] = {a: [] for a in agents}
    with Bus(bus_router.zenoh / "dso.json5") as bus:
        inbox = Inbox(bus.session, logger, faults=Injector(faults, logger))
        inbox.subscribe(keys.bid_key(RUN, keys.ANY_AGENT))
        for a, c in agents.items():
            assert c.opened()
            for t in range(n):
                c.call("pub", key=keys.bid_key(RUN, a), hex=_bid(t % 24).hex(), wait=5.0)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and sum(map(len, got.values())) < 2 * n + 5:
            item = inbox.next(0.5)
            if isinstance(item, Received):
                got[keys.agent_of(item.key) or "?"].append(item.message.t)
        while (item := inbox.next(1.0)) is not None:  # nothing more is on its way
            assert isinstance(item, Received)
            got[keys.agent_of(item.key) or "?"].append(item.message.t)
        inbox.close()
    for c in agents.values():
        c.close()
    assert got["12"] == [] and inbox.rejected[k12] == n
    assert got["17"] == [t % 24 for t in range(n) for _ in (0, 1)]
    assert 8 <= len(got["19"]) <= 32, len(got["19"])
    counts = fault_counts(tmp_path)["by_target"]["dso"]
    assert counts == {"corrupt": n, "duplicate": n, "drop": n - len(got["19"])}
    rejected = [e for e in read_log(tmp_path / "dso.jsonl") if e["event"] == "rejected message"]
    assert len(rejected) == n and all(e["reason"] for e in rejected)
