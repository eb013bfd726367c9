"""``lcdm up --hosts netns``: each process in its own network namespace, a link cut past the lease.

A short training where agent-17's link is taken down for longer than the Zenoh lease (10 s):
the DSO sees it depart, it comes back when the link does, and it trains again; every process
ran on its own address and no namespace is left behind. Needs root and ``ip netns``.
"""

from __future__ import annotations

import csv
import ipaddress
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus_schema.jsonlog import read_log
from deploy.bus.netns import SUBNET, Hosts, leftover, unavailable
from tests.runs import fast_scenario, trained_after, up_until

pytestmark = [
    pytest.mark.integration,
    pytest.mark.timeout(900),
    pytest.mark.skipif(unavailable() is not None, reason=str(unavailable())),
    pytest.mark.xdist_group("netns"),  # one netns run at a time (conftest.py)
]

CUT_S = 14.0  # longer than the 10 s lease: the cut is a departure, not a delay
CUT_EPISODE = 2
EPISODES = 40  # at most: the run is stopped once agent-17 has trained again after the cut


def test_a_partitioned_agent_departs_and_rejoins_across_namespaces(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    plan = tmp_path / "plan.toml"
    plan.write_text(
        f'[[fault]]\nkind = "partition"\ntarget = "agent-17"\nat_episode = {CUT_EPISODE}\n'
        f"duration_s = {CUT_S}\n"
    )
    argv = [
        sys.executable, "-m", "deploy.cli", "up", "--scenario", str(fast_scenario(tmp_path)),
        "--episodes", str(EPISODES), "--envs", "1", "--run-dir", str(run_dir), "--no-eval",
        "--hosts", "netns", "--faults", str(plan),
    ]  # fmt: skip
    # stopped (SIGTERM, every process exiting 0) once agent-17 has trained again after the cut
    up_until(argv, run_dir, trained_after("agent-17", CUT_EPISODE, 1))
    run = json.loads((run_dir / "run.json").read_text())["run"]
    assert leftover(run) == [], "namespaces left behind"

    info = json.loads((run_dir / "deployment.json").read_text())
    hosts = [info["router"], *info["processes"]]
    addresses = [h["address"] for h in hosts]
    assert len(set(addresses)) == len(hosts) == 7  # router, DSO, five agents
    assert all(ipaddress.ip_address(a) in ipaddress.ip_network(f"{SUBNET}.0/24") for a in addresses)
    assert len({h["namespace"] for h in hosts}) == 7
    assert info["router"]["endpoint"] == f"tcp/{info['router']['address']}:7447"

    sup = read_log(run_dir / "logs" / "supervisor.jsonl")
    cut = next(e for e in sup if e["event"] == "fault injected")
    healed = next(e for e in sup if e["event"] == "fault ended")
    assert healed["time"] - cut["time"] >= CUT_S
    live = [
        e
        for e in read_log(run_dir / "logs" / "dso.jsonl")
        if e["event"] == "agent liveliness" and e["agent"] == "17" and e["time"] > cut["time"]
    ]
    assert live and not live[0]["alive"], "the DSO never saw agent 17 depart"
    departed = live[0]["time"] - cut["time"]
    back = next(e for e in live if e["alive"])
    assert back["time"] > healed["time"]
    with (run_dir / "metrics" / "agent-17.csv").open() as f:
        episodes = [int(r["episode"]) for r in csv.DictReader(f)]
    again = [e for e in episodes if e > CUT_EPISODE]
    assert again, episodes  # it trained again after the link came back
    with (run_dir / "metrics" / "agent-12.csv").open() as f:
        ran = max(int(r["episode"]) for r in csv.DictReader(f)) + 1  # episodes the others ran
    print(
        f"\nnetns partition of agent-17 for {CUT_S:g} s: departed after {departed:.1f} s, "
        f"back {back['time'] - healed['time']:.1f} s after the link; missed "
        f"{ran - len(episodes)} of {ran} episodes, trained again in episode {again[0]}"
    )


def test_namespaces_a_killed_run_left_are_cleared_unless_a_process_lives_in_one() -> None:
    """A SIGKILLed ``lcdm up`` leaves its namespaces; the next deployment of the run (its
    resumption) removes them and makes its own, but not while a process still lives in one."""
    run = "rleft01"
    names = ["dso", "agent-12"]
    killed = Hosts(run, names)
    killed.create()  # and never removed, as under SIGKILL
    assert len(leftover(run)) == 3
    with Hosts(run, names) as resumed:
        assert len(leftover(run)) == 3
        inside = subprocess.Popen(resumed.wrap("dso", ["sleep", "30"]))
        try:
            time.sleep(0.5)
            with pytest.raises(RuntimeError, match=f"lcdm-{run}-dso of run {run} still holds"):
                Hosts(run, names).create()
        finally:
            inside.kill()
            inside.wait()
    assert leftover(run) == []
