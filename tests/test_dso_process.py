"""The DSO process over a real router, with scripted agent clients (real OS processes).

One short episode (horizon 2, E = 2): agent 12 bids properly, agent 17 sends garbage then
leaves, agent 19 leaves before bidding, 22 and 25 never come. The DSO must reject the garbage
with a log line naming the field, impute every missing bid (flagged in the next Signal), stop
waiting for an agent as soon as its liveliness token disappears, and checkpoint its state.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus_schema import Bid, Ready, Signal, children, decode, encode, keys
from bus_schema.jsonlog import read_log
from bus_schema.timing import Timing
from deploy.scenario.model import load_scenario
from dso_service.config import DSOConfig
from tests.bus_procs import Client
from tests.runs import SharedRouter

pytestmark = pytest.mark.integration  # OS processes over a real router

RUN = "tdso"
SCN = load_scenario("ieee33")
BID_DEADLINE_S = 6.0


def _signal(client: Client, t: int, timeout_s: float = 60.0) -> tuple[Signal, float]:
    """Wait for Signal(t) at ``client``; returns it and when it arrived (monotonic)."""
    key = keys.signal_key(RUN)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for sample in client.samples(key=key):
            msg = decode(key, bytes.fromhex(sample["payload"]))
            assert isinstance(msg, Signal)
            if msg.t == t:
                return msg, time.monotonic()
        time.sleep(0.02)
    raise TimeoutError(f"no Signal({t})")


def test_dso_rejects_imputes_and_stops_waiting_for_the_departed(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    zdir = bus_router.zenoh
    agents = {a: Client(zdir / f"agent-{a}.json5") for a in ("12", "17", "19")}
    for a, c in agents.items():
        assert c.opened()
        c.call("sub", key=keys.signal_key(RUN), raw=True)
        c.call("token", key=keys.alive_agent_key(RUN, a))
    cfg = DSOConfig(
        run=RUN,
        network="ieee33",
        zenoh_config=zdir / "dso.json5",
        agent_ids=SCN.agent_ids,
        episodes=1,
        n_envs=2,
        horizon=2,
        timing=Timing(
            start_deadline_s=5.0,
            bid_deadline_s=BID_DEADLINE_S,
            ready_deadline_s=30.0,
            void_imputed_share=1.0,  # 8 of the 10 agent-hours are imputed: still counted
        ),
        state_dir=tmp_path / "dso_state",
        results_file=tmp_path / "results.jsonl",
        log_file=tmp_path / "dso.jsonl",
    )
    (tmp_path / "dso.json").write_text(cfg.model_dump_json())
    dso = children.spawn(
        [sys.executable, "-m", "dso_service", "--config", str(tmp_path / "dso.json")],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        s0, _ = _signal(agents["12"], 0)
        assert s0.cleared is None and s0.forecast is not None
        agents["19"].close()  # leaves before bidding
        bid = Bid(run=RUN, episode=0, t=0, demand_mw=np.array([0.3, 0.4]))
        agents["12"].call("pub", key=keys.bid_key(RUN, "12"), hex=encode(bid).hex(), wait=5.0)
        agents["17"].call("pub", key=keys.bid_key(RUN, "17"), payload="not msgpack", wait=5.0)

        s1, _ = _signal(agents["12"], 1)
        cleared = s1.cleared
        assert cleared is not None
        cols = {a: s1.agent_ids.index(a) for a in SCN.agent_ids}
        assert not cleared.imputed[:, cols["12"]].any()
        np.testing.assert_allclose(cleared.demand_mw[:, cols["12"]], [0.3, 0.4])
        for a in ("17", "19", "22", "25"):
            assert cleared.imputed[:, cols[a]].all(), f"agent {a}'s missing bid not flagged"
            np.testing.assert_array_equal(cleared.demand_mw[:, cols[a]], 0.0)
        assert (cleared.dlmp_usd_per_mwh > 0).all()
        assert (cleared.ci_t_per_mwh > 0).all()

        # hour 1: 12 bids, 17 leaves; the DSO must not sit out the bid deadline for 17
        bid1 = Bid(run=RUN, episode=0, t=1, demand_mw=np.array([0.5, 0.5]))
        agents["12"].call("pub", key=keys.bid_key(RUN, "12"), hex=encode(bid1).hex())
        left = time.monotonic()
        agents["17"].close()
        s2, arrived = _signal(agents["12"], 2)
        assert arrived - left < BID_DEADLINE_S / 2, "the DSO waited for a departed agent"
        assert s2.forecast is None and s2.cleared is not None
        np.testing.assert_allclose(s2.cleared.demand_mw[:, cols["12"]], [0.5, 0.5])

        ready = Ready(run=RUN, episode=0)
        agents["12"].call("pub", key=keys.ready_key(RUN, "12"), hex=encode(ready).hex())
        assert dso.wait(30) == 0, dso.stderr.read()[-3000:] if dso.stderr else ""
    finally:
        if dso.poll() is None:
            dso.kill()
        for c in agents.values():
            c.close()

    log = read_log(tmp_path / "dso.jsonl")
    rejected = [e for e in log if e["event"] == "rejected message"]
    assert rejected and rejected[0]["key"] == keys.bid_key(RUN, "17")
    assert rejected[0]["field"] == "payload"
    state = json.loads((tmp_path / "dso_state" / "dso_state.json").read_text())
    assert state["episode"] == 1
    hours = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [h["t"] for h in hours] == [0, 1]
    assert all(h["status"] == ["optimal"] for h in hours)
    assert max(h["gap"] for h in hours) < 1e-5
