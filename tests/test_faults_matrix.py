"""Message faults on liveliness and ``lcdm faults matrix`` (issue 16).

The injector is checked on liveliness changes on its own and inside an Inbox over a real
router (real tokens); the plan check on alive keys; the matrix's grid (which cells its plan
check skips); and ``lcdm faults matrix`` itself on one cell and the clean run, its table
against the runs' own logs and metrics.
"""

from __future__ import annotations

import csv
import json
import logging
import re
import statistics
import sys
import time
from pathlib import Path

import pytest

from bus_schema import children, keys
from bus_schema.faults import Hold, Injector, MessageFaults, MessageRule
from bus_schema.inbox import Inbox, Liveliness
from bus_schema.jsonlog import read_log, setup_logging
from bus_schema.session import Bus
from deploy.experiments.fault_matrix import FAMILIES, Cell, Options, skip_reason, spot
from deploy.faults.plan import MESSAGE_KINDS, check_plan, parse_plan
from deploy.scenario.model import load_scenario
from tests.bus_procs import Client
from tests.runs import SharedRouter, fast_scenario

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


def test_the_matrix_skips_only_corrupt_liveliness() -> None:
    opts = Options(scenario="ieee33", episodes=5, envs=2, seed=0, delay_ms=500, timeout_s=300)
    skipped = {
        (kind, family): skip_reason(spot(kind, family, 0.3, opts), opts)
        for kind in MESSAGE_KINDS
        for family in FAMILIES
    }
    refused = {cell: why for cell, why in skipped.items() if why is not None}
    assert list(refused) == [("corrupt", "liveliness")]
    assert "corrupt does not apply to a liveliness change" in refused[("corrupt", "liveliness")]


@pytest.mark.integration
def test_inbox_over_the_router_applies_faults_to_liveliness(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    """The DSO watches three agents' real tokens: 12's changes dropped, 17's duplicated; 19's
    pass. It sees 17 appear twice, 19 once, 12 never, then 17 and 19 go (17 twice)."""
    faults = MessageFaults(
        seed=5,
        rules=[
            MessageRule(kind="drop", keys=[keys.alive_agent_key(RUN, "12")]),
            MessageRule(kind="duplicate", keys=[keys.alive_agent_key(RUN, "17")]),
        ],
    )
    logger = setup_logging("dso", tmp_path / "dso.jsonl", logging.INFO)
    agents = {a: Client(bus_router.zenoh / f"agent-{a}.json5") for a in ("12", "17", "19")}
    seen: list[tuple[str | None, bool]] = []

    def drain(until: int) -> None:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and len(seen) < until:
            if isinstance(item := inbox.next(0.5), Liveliness):
                seen.append((keys.alive_agent_of(item.key), item.alive))
        while isinstance(item := inbox.next(1.0), Liveliness):  # nothing more on its way
            seen.append((keys.alive_agent_of(item.key), item.alive))

    with Bus(bus_router.zenoh / "dso.json5") as bus:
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
    injected = [e for e in read_log(tmp_path / "dso.jsonl") if e["event"] == "fault injected"]
    assert sorted(e["kind"] for e in injected) == ["drop", "drop", "duplicate", "duplicate"]


@pytest.mark.integration
def test_a_liveliness_refresh_delivers_every_alive_token_again(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    """What the DSO's start wait relies on when a token's appearance was lost: after
    ``refresh_liveliness`` each alive token appears once more, none seems to go, and later
    changes still arrive (once)."""
    logger = setup_logging("dso", tmp_path / "dso.jsonl", logging.INFO)
    agents = {a: Client(bus_router.zenoh / f"agent-{a}.json5") for a in ("12", "17")}

    def drain(n: int) -> list[tuple[str | None, bool]]:
        got: list[tuple[str | None, bool]] = []
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and len(got) < n:
            if isinstance(item := inbox.next(0.5), Liveliness):
                got.append((keys.alive_agent_of(item.key), item.alive))
        while isinstance(item := inbox.next(1.0), Liveliness):  # nothing more on its way
            got.append((keys.alive_agent_of(item.key), item.alive))
        return sorted(got, key=str)

    with Bus(bus_router.zenoh / "dso.json5") as bus, Inbox(bus.session, logger) as inbox:
        inbox.watch_liveliness(keys.alive_agent_key(RUN, keys.ANY_AGENT))
        for a, c in agents.items():
            assert c.opened()
            c.call("token", key=keys.alive_agent_key(RUN, a))
        assert drain(2) == [("12", True), ("17", True)]
        for _ in range(3):
            inbox.refresh_liveliness()
            assert drain(2) == [("12", True), ("17", True)]
        agents["17"].close()
        assert drain(1) == [("17", False)]
        agents["12"].close()


def _matrix(out: Path, scenario: Path, *extra: str) -> list[str]:
    """``lcdm faults matrix`` on duplicated bids at 30% (and the clean run), 2 episodes of 1
    day, seed 3."""
    return [
        sys.executable, "-m", "deploy.cli", "faults", "matrix", "--kinds", "duplicate",
        "--families", "bids", "--rates", "0.3", "--episodes", "2", "--envs", "1",
        "--seed", "3", "--scenario", str(scenario), "--out", str(out), *extra,
    ]  # fmt: skip


def _metrics(run_dir: Path) -> dict[str, list[dict[str, str]]]:
    rows: dict[str, list[dict[str, str]]] = {}
    for path in sorted((run_dir / "metrics").glob("*.csv")):
        with path.open() as f:
            for row in csv.DictReader(f):
                rows.setdefault(row["agent"], []).append(row)
    return rows


@pytest.mark.integration  # two short trainings (router, DSO, five agents each)
@pytest.mark.timeout(400)
def test_faults_matrix_table_agrees_with_the_runs_logs(tmp_path: Path) -> None:
    out = tmp_path / "matrix"
    argv = _matrix(out, fast_scenario(tmp_path, {"bid_deadline_s": 1.0}))
    first = children.run(argv, capture_output=True, text=True, timeout=360)
    assert first.returncode == 0, first.stderr[-4000:]
    assert "[2/2 duplicate-bids-30] exit 0 in" in first.stderr
    assert "estimate left" in first.stderr
    with (out / "matrix.csv").open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == list(Cell.model_fields)
    assert [r["cell"] for r in table] == ["clean", "duplicate-bids-30"]
    cells = {c["cell"]: c for c in json.loads((out / "matrix.json").read_text())["cells"]}
    medians = {}
    for name, cell in cells.items():
        run_dir = out / name
        wall = json.loads((run_dir / "wall.json").read_text())
        assert cell["exit_code"] == wall["rc"] and cell["wall_s"] == round(wall["wall_s"], 1)
        assert cell["status"] == ("ok" if wall["rc"] == 0 else "failed")
        dso = read_log(run_dir / "logs" / "dso.jsonl")
        done = [e for e in dso if e["event"] == "episode done"]
        void = [e for e in dso if e["event"].startswith("episode void")]
        medians[name] = statistics.median(e["wall_s"] for e in done) if done else None
        assert cell["episodes_counted"] == len(done)
        assert cell["median_episode_s"] == medians[name]
        assert cell["imputed_hours"] == sum(e["imputed_hours"] for e in done)
        assert cell["void"] == len(void)
        assert cell["imputed_hours_void"] == sum(e["imputed_hours"] for e in void)
        metrics = _metrics(run_dir)
        assert cell["rows"] == {a: len(metrics.get(a, [])) for a in SCN.agent_ids}
        counted = {e["episode"] for e in done}
        assert cell["trained_through"] == (
            all(counted <= {int(r["episode"]) for r in metrics.get(a, [])} for a in SCN.agent_ids)
            if counted
            else None
        )
    dup = cells["duplicate-bids-30"]
    injected = json.loads((out / "duplicate-bids-30" / "faults.json").read_text())
    assert dup["injected"] == injected["by_kind"]["duplicate"] == injected["total"] > 0
    assert cells["clean"]["injected"] == 0 and cells["clean"]["metrics_equal"] is None
    if medians["clean"] and medians["duplicate-bids-30"]:
        assert dup["ratio"] == round(medians["duplicate-bids-30"] / medians["clean"], 3)
    assert dup["metrics_equal"] == (_metrics(out / "clean") == _metrics(out / "duplicate-bids-30"))
    md = (out / "matrix.md").read_text()
    assert "| clean |" in md and "| duplicate bids 30% |" in md and first.stdout == md
    # a re-run keeps both cells and writes the same table
    again = children.run(argv, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-4000:]
    assert again.stderr.count("finished earlier, kept") == 2
    assert (out / "matrix.md").read_text() == md


@pytest.mark.integration  # two deployments started and stopped
@pytest.mark.timeout(300)
def test_a_cell_past_its_timeout_is_stopped_and_recorded(tmp_path: Path) -> None:
    """A 1-s timeout stops both trainings during start-up; the matrix goes on and says so. (At
    3 s a cell on an idle 2-core machine had finished its first episode.)"""
    out = tmp_path / "matrix"
    argv = _matrix(out, fast_scenario(tmp_path, {"bid_deadline_s": 1.0}), "--timeout", "1")
    run = children.run(argv, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-4000:]
    assert run.stderr.count("timed out in") == 2
    cells = json.loads((out / "matrix.json").read_text())["cells"]
    assert [(c["status"], c["episodes_counted"]) for c in cells] == [("timeout", 0)] * 2
    assert run.stdout.count("| timeout (1 s) |") == 2
