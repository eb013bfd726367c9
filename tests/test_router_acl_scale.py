"""At 50 agents (ieee123-50) the router's access control still holds: every agent hears the
critics of its graph neighbours and of no one else.

A real router with the scenario's policy and one real client session per agent process;
each agent subscribes to every other agent's critic (each key exactly, and the wildcard) and
publishes its own. The
neighbours' critics arriving are the positive control for the absence of everyone else's.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bus_schema import keys
from deploy.bus import router
from deploy.scenario import processes
from deploy.scenario.model import load_scenario
from tests.bus_procs import Client

RUN = "s50"
START_S = 180.0  # 50 client processes starting at once on a loaded 2-core machine
DELIVER_S = 30.0
GRACE_S = 1.0


@pytest.mark.integration
def test_fifty_agents_hear_only_their_neighbours_critics(tmp_path: Path) -> None:
    scn = load_scenario("ieee123-50")
    neighbours = processes.neighbours(scn.agent_ids, scn.edges)
    proc, _ = router.start_router_process(scn.agent_ids, scn.edges, tmp_path, run=RUN)
    zdir = tmp_path / "zenoh"
    agents: dict[str, Client] = {}
    try:
        agents = {a: Client(zdir / f"{keys.agent_process(a)}.json5") for a in scn.agent_ids}
        assert all(c.opened(START_S) for c in agents.values())
        for a, c in agents.items():  # every other agent's critic, exactly, and the wildcard
            for other in scn.agent_ids:
                if other != a:
                    c.call("sub", key=keys.critic_key(RUN, other), ring=4, timeout_s=DELIVER_S)
            c.call("sub", key=keys.critic_key(RUN, keys.ANY_AGENT), timeout_s=DELIVER_S)

        def missing() -> set[tuple[str, str]]:
            """(sender, neighbour) pairs whose critic has not arrived yet."""
            return {
                (a, b)
                for a in scn.agent_ids
                for b in neighbours[a]
                if not agents[b].samples(payload=f"critic {a}")
            }

        # a subscription may reach the router after a put: re-put what has not arrived yet
        deadline = time.monotonic() + START_S
        while (todo := missing()) and time.monotonic() < deadline:
            for a in sorted({a for a, _ in todo}):
                agents[a].call("pub", key=keys.critic_key(RUN, a), payload=f"critic {a}", wait=0.0)
            time.sleep(GRACE_S)
        assert not missing(), f"neighbours never heard: {sorted(missing())}"
        time.sleep(GRACE_S)
        for b, c in agents.items():
            heard = {keys.agent_of(e["key"]) for e in c.samples()} - {b}  # own: local delivery
            assert heard == neighbours[b], f"agent {b} heard critics of {sorted(heard)}"
    finally:
        codes = [c.close() for c in agents.values()]
        proc.terminate()
        assert proc.wait(20) == 0, "router did not exit cleanly on SIGTERM"
        assert codes == [0] * len(codes), "a client did not exit cleanly"
