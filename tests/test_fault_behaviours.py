"""What the deployment does under each fault of a plan, over the real router (issue 9).

Every test runs ``lcdm up --faults PLAN`` (real OS processes, real OPF, real training) on
ieee33 cmacpo with E = 1, a few episodes and short deadlines (``FAST``), then reads the
processes' own logs and metrics. The recovery each one measured is printed (``-s``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bus_schema import Bid, Ready, Signal, children, decode, encode, keys
from bus_schema.jsonlog import read_log
from bus_schema.process_main import EXIT_GAVE_UP
from deploy.scenario.model import load_scenario
from dso_service.config import DSOConfig
from dso_service.process import MAX_EMPTY_ATTEMPTS
from tests.bus_procs import Client
from tests.runs import (
    FAST,
    SharedRouter,
    events,
    fast_scenario,
    log,
    metrics,
    trained_after,
    up,
    up_argv,
    up_until,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]  # whole runs, under load

SCN = load_scenario("ieee33")
AGENTS = [f"agent-{a}" for a in SCN.agent_ids]
COMPARED = 12  # metrics columns episode .. loss_c: the learning itself (test_deployment)
# the stop test ends when the stopped agent has trained this many episodes after the one it
# was stopped in (at most N_STOP episodes: the DSO does not wait for it, so the run must
# outlast the 12 s stop and the rejoin however fast it goes, 0.5 s an episode under load)
AFTER_REJOIN, N_STOP = 3, 80
# the helpers' old names here (other modules import them from this one)
_scenario, _up, _log, _events, _metrics = fast_scenario, up, log, events, metrics


def _result(run_dir: Path) -> dict:
    return json.loads((run_dir / "train_result.json").read_text())


def _injected(run_dir: Path) -> list[dict]:
    return _events(run_dir, "supervisor", "fault injected")


def test_an_agent_killed_mid_episode_is_left_out_then_resumes(tmp_path: Path) -> None:
    """Runs until agent-17, restarted by the supervisor, has trained one episode again (its
    restart takes 5-20 s on a loaded machine: the DSO runs episodes without it meanwhile)."""
    plan = '[[fault]]\nkind = "kill"\ntarget = "agent-17"\nat_episode = 1\nat_hour = 6\n'
    run = tmp_path / "kill"
    up_until(up_argv(tmp_path, "kill", N_STOP, plan), run, trained_after("agent-17", 1, 1))
    [kill] = _injected(run)
    gone = next(
        e
        for e in _events(run, "dso", "agent liveliness")
        if e["agent"] == "17" and not e["alive"] and e["time"] > kill["time"]
    )
    waited = gone["time"] - kill["time"]
    print(f"\nkill agent-17: the DSO stopped waiting after {waited:.3f} s")
    assert waited < 1.0
    assert _result(run)["restarts"]["agent-17"] == 1
    done = {e["episode"]: e for e in _events(run, "dso", "episode done")}
    assert sorted(done) == list(range(len(done)))
    episodes = [int(r["episode"]) for r in _metrics(run, "agent-17")]
    back = episodes[1]  # the first episode it trained after its restart
    assert "17" not in done[1]["ready"] and "17" in done[back]["ready"]
    assert not _events(run, "dso", "bid deadline passed")  # its token said it was gone
    # its neighbours mixed over the survivors; it resumed from its checkpoint and rejoined
    for neighbour in ("agent-12", "agent-19"):
        heard = {int(r["episode"]): int(r["neighbours_heard"]) for r in _metrics(run, neighbour)}
        assert heard[0] == 2 and heard[1] == 1 and heard[back] == 2, (neighbour, heard)
    log = _log(run, "agent-17")
    loaded = next(e for e in log if e["event"] == "checkpoint loaded")
    saved = [e for e in log if e["event"] == "checkpoint saved" and e["time"] < loaded["time"]]
    # the last checkpoint it saved, with its episode count (was test_deployment's resume test)
    assert loaded["digest"] == saved[-1]["digest"]
    assert loaded["episodes_done"] == saved[-1]["episodes_done"]
    assert episodes[:1] == [0] and 1 not in episodes, episodes
    print(f"  agent-17 rejoined at episode {back}")


def test_the_dso_killed_mid_episode_reruns_it_and_changes_nothing(
    tmp_path: Path, baseline_run: Path
) -> None:
    run = _up(
        tmp_path, "dso", 3, '[[fault]]\nkind = "kill"\ntarget = "dso"\nat_episode = 1\n'
        "at_hour = 12\n",
    )  # fmt: skip
    [kill] = _injected(run)
    assert _result(run)["restarts"]["dso"] == 1
    back = [e for e in _events(run, "dso", "dso starting") if e["time"] > kill["time"]]
    assert back and back[0]["resume_episode"] == 1
    done = [e["episode"] for e in _events(run, "dso", "episode done")]
    assert done == [0, 1, 2]
    for process in AGENTS:
        # the restarted DSO ran episode 1 again as attempt 1, which replaced attempt 0
        dropped = [e for e in _log(run, process) if e["event"].startswith("episode dropped")]
        assert [(e["episode"], e["attempt"]) for e in dropped] == [(1, 0)], (process, dropped)
        # no half episode learnt from, and the re-run drew what a fault-free run draws (to
        # the last bits of the restarted DSO's fresh solver: ~1e-13 relative, measured)
        ours = [list(r.values())[:COMPARED] for r in _metrics(run, process)]
        theirs = [list(r.values())[:COMPARED] for r in _metrics(baseline_run, process)]
        assert [r[0] for r in ours] == ["0", "1", "2"]
        for mine, base in zip(ours, theirs, strict=True):
            assert mine[:2] == base[:2] and mine[6] == base[6], (process, mine, base)
            numbers = [2, 3, 4, 5, 7, 8, 9, 10, 11]
            np.testing.assert_allclose(
                [float(mine[i]) for i in numbers], [float(base[i]) for i in numbers], rtol=1e-9
            )
    started = _events(run, "dso", "dso starting")[-1]["time"]
    print(f"\nkill dso: down {started - kill['time']:.1f} s, 1 episode re-run, metrics unchanged")


def test_the_router_killed_is_restarted_and_every_process_reconnects(tmp_path: Path) -> None:
    run = _up(
        tmp_path, "router", 3, '[[fault]]\nkind = "restart-router"\nat_episode = 1\n'
        "at_hour = 4\n",
    )  # fmt: skip
    result = _result(run)
    assert result["restarts"]["router"] == 1
    assert all(n == 0 for p, n in result["restarts"].items() if p != "router"), result
    done = _events(run, "dso", "episode done")
    assert [e["episode"] for e in done] == [0, 1, 2]
    assert all(e["ready"] for e in done)  # no episode without its agents counts
    for process in AGENTS:
        assert [int(r["episode"]) for r in _metrics(run, process)][-1] == 2
    void = [e for e in _log(run, "dso") if e["event"].startswith("episode void")]
    [kill] = _injected(run)
    back = [
        next(e for e in _events(run, p, "dso back") if e["time"] > kill["time"]) for p in AGENTS
    ]
    reconnected = max(e["time"] for e in back) - kill["time"]
    print(f"\nrestart-router: every agent saw the DSO again {reconnected:.1f} s after the kill; "
          f"{len(void)} void episode(s) re-run")  # fmt: skip


def test_a_dso_without_agents_runs_no_episode_and_fails(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    """No false success: attempts in which no agent took part are not counted; after
    MAX_EMPTY_ATTEMPTS in a row the DSO exits EXIT_GAVE_UP (so lcdm up fails, and its
    supervisor does not restart it) instead of reporting them
    done, saying why."""
    run = "tvoid"
    cfg = DSOConfig(
        run=run,
        network="ieee33",
        zenoh_config=bus_router.zenoh / "dso.json5",
        agent_ids=SCN.agent_ids,
        episodes=5,
        n_envs=1,
        horizon=2,
        timing={**FAST, "start_deadline_s": 2.0, "rejoin_deadline_s": 1.0},
        state_dir=tmp_path / "state",
        results_file=tmp_path / "results.jsonl",
        log_file=tmp_path / "dso.jsonl",
    )
    (tmp_path / "dso.json").write_text(cfg.model_dump_json())
    argv = [sys.executable, "-m", "dso_service", "--config", str(tmp_path / "dso.json")]
    assert children.run(argv, capture_output=True, timeout=120).returncode == EXIT_GAVE_UP
    log = read_log(tmp_path / "dso.jsonl")
    assert not [e for e in log if e["event"] == "episode done"]
    assert len([e for e in log if e["event"].startswith("episode void")]) == MAX_EMPTY_ATTEMPTS
    assert [e for e in log if e["event"].startswith("giving up: ")]
    state = json.loads((tmp_path / "state" / "dso_state.json").read_text())
    assert state["episode"] == 0  # nothing was counted


@pytest.mark.parametrize("groups", [1, 2])
def test_an_agent_stopped_past_the_lease_costs_one_bid_deadline(
    tmp_path: Path, groups: int
) -> None:
    """Also with the days cleared in two groups: late for one slot, not waited for again."""
    plan = '[[fault]]\nkind = "stop"\ntarget = "agent-17"\nat_episode = 1\nat_hour = 2\n'
    plan += "duration_s = 12\n"
    argv = up_argv(tmp_path, "stop", N_STOP, plan, groups=groups)
    run = tmp_path / "stop"
    up_until(argv, run, trained_after("agent-17", 1, AFTER_REJOIN))
    [stop] = _injected(run)
    deadlines = [e for e in _events(run, "dso", "bid deadline passed") if "17" in e["missing"]]
    liveliness = [e for e in _events(run, "dso", "agent liveliness") if e["agent"] == "17"]
    gone = next(e for e in liveliness if not e["alive"] and e["time"] > stop["time"])
    back = next(e for e in liveliness if e["alive"] and e["time"] > gone["time"])
    # one deadline while stopped; at most one more right after its token is back, before it
    # can bid again (docs/design.md#faults: the known cost of rejoining on the token)
    assert deadlines[0]["episode"] == 1 and len(deadlines) <= 2, deadlines
    assert all(d["time"] > back["time"] for d in deadlines[1:]), deadlines
    assert gone["time"] - stop["time"] < 12.0  # departed while stopped (the lease ran out)
    walls = {e["episode"]: e["wall_s"] for e in _events(run, "dso", "episode done")}
    assert sorted(walls) == list(range(len(walls))), walls  # none skipped until the stop
    # the episode it was stopped in cost one deadline; later ones none (their learning
    # steps are what varies on a loaded machine, so they are not summed here)
    lost = walls[1] - float(np.median(list(walls.values())))
    print(f"\nstop agent-17 for 12 s: episode 1 took {lost:.1f} s longer than the median "
          f"of {len(walls)} (bid deadline {FAST['bid_deadline_s']} s)")  # fmt: skip
    assert lost < FAST["bid_deadline_s"] + 2.0
    waits = [
        e for e in _events(run, "dso", "agents live") if "17" in e["missing"]
    ]  # an episode start without 17: it is not waited for (it already cost a deadline)
    done_at = {e["episode"]: e["time"] for e in _events(run, "dso", "episode done")}
    for w in waits:
        assert min(abs(w["time"] - t) for t in done_at.values()) < 1.0, w
    # the stop landed on its hour (the DSO held the hour's signals until it had), and nothing
    # it sent for a past hour was used: that hour and every later one of the episode imputed
    # (with two groups, hour 2 opens once the first has cleared hour 1: the second group's
    # hour 1 may miss its bid too)
    assert (stop["episode"], stop["hour"]) == (1, 2), stop
    hours = [json.loads(line) for line in (run / "dso_results.jsonl").read_text().splitlines()]
    imputed = [h["t"] for h in hours if h["episode"] == 1 and "17" in h["imputed"]]
    assert imputed[-22:] == list(range(2, 24)) and imputed[:-22] in ([], [1][: groups - 1])
    # it rejoined: it trained AFTER_REJOIN episodes in a row after the one it was stopped in,
    # every one an episode the DSO ran
    episodes = [int(r["episode"]) for r in _metrics(run, "agent-17")]
    rejoined = [e for e in episodes if e > 1]
    assert 1 not in episodes and len(rejoined) >= AFTER_REJOIN, episodes
    assert rejoined == list(range(rejoined[0], rejoined[0] + len(rejoined))), episodes
    print(f"  agent-17 rejoined at episode {rejoined[0]}")
    dropped = [e for e in _log(run, "agent-17") if e["event"].startswith("episode dropped")]
    # (not the episode the SIGTERM cut short: every agent drops that one) the one it was
    # stopped in first, then any it read from its backlog without taking part, all before it
    # rejoined
    left = [e["episode"] for e in dropped if e["episode"] in walls]
    assert left[:1] == [1] and left == sorted(set(left)) and max(left) < rejoined[0], left


def test_duplicated_reordered_late_and_corrupted_messages(tmp_path: Path) -> None:
    plan = """seed = 3
[[fault]]
kind = "duplicate"
keys = ["dso/episode", "dso/signal"]
probability = 0.5
[[fault]]
kind = "reorder"
keys = ["dso/signal"]
probability = 0.05
[[fault]]
kind = "duplicate"
keys = ["agent/17/bid", "agent/25/bid"]
probability = 0.5
target = "dso"
[[fault]]
kind = "corrupt"
keys = ["agent/*/critic"]
probability = 0.1
[[fault]]
kind = "corrupt"
keys = ["agent/12/bid"]
probability = 0.03
target = "dso"
[[fault]]
kind = "drop"
keys = ["agent/19/bid"]
probability = 0.2
target = "dso"
[[fault]]
kind = "delay"
keys = ["agent/22/bid"]
probability = 1.0
delay_ms = 3500
target = "dso"
episodes = [1, 1]
"""
    run = _up(tmp_path, "messages", 3, plan)
    result = _result(run)
    assert all(codes == [0] for codes in result["exit_codes"].values()), result
    assert [e["episode"] for e in _events(run, "dso", "episode done")] == [0, 1, 2]
    for process in ("dso", *AGENTS):
        injected = _events(run, process, "fault injected")
        corrupt = [e for e in injected if e["kind"] == "corrupt"]
        assert len(_events(run, process, "rejected message")) == len(corrupt), process
        starts = [e for e in injected if e["kind"] == "duplicate" and e["key"].endswith("episode")]
        if process != "dso":  # also the DSO's own repeats of an EpisodeStart are ignored
            ignored = _events(run, process, "episode start ignored (already seen)")
            assert len(ignored) >= len(starts), process
    dso = _events(run, "dso", "fault injected")
    # a duplicated bid: the second copy is ignored (in its hour as a duplicate, else as late)
    dup_bids = [e for e in dso if e["kind"] == "duplicate"]
    late = _events(run, "dso", "bid ignored (late: its hour has closed)")
    ignored = _events(run, "dso", "bid ignored (duplicate)")
    # (at least: a repeated Signal also brings a copy from an agent slower than the repeat)
    assert dup_bids and len(ignored) + sum(e["agent"] in ("17", "25") for e in late) >= len(
        dup_bids
    )
    # a dropped bid costs a repeat of the Signal, which 19 answers with the same bid: nothing
    # of 19's is imputed (the deadline is 3 s, a repeat comes within 1 s, about 8 fit). At 20%
    # some of its 72 bids are dropped (at 5% none were, in one suite run of seven: 0.95^72 =
    # 2.5%); an hour's bid and its 8 re-sends all dropped: 0.2^9 = 5e-7.
    dropped = len([e for e in dso if e["kind"] == "drop"])
    hours = [json.loads(line) for line in (run / "dso_results.jsonl").read_text().splitlines()]
    assert dropped > 0 and not any("19" in h["imputed"] for h in hours)
    assert sum(int(r["imputed_hours"]) for r in _metrics(run, "agent-19")) == 0
    retries = sum(e["retries"] for e in _events(run, "dso", "episode done"))
    assert retries >= dropped
    # 22's bids of episode 1 came after their hour: imputed, ignored as late, one deadline
    # (those that arrive before the run ends: the hours close fast once 22 is late, and it
    # stays late into episode 2 until one of its bids comes in time). On a loaded machine an
    # hour may stay open 3.5 s for another agent: 22's bid is then taken, 22 is expected again
    # and may cost one more deadline for each such hour (at most two seen)
    late_22 = [e for e in late if e["agent"] == "22"]
    assert late_22 and all(e["bid_episode"] >= 1 for e in late_22)
    taken = 24 - sum("22" in h["imputed"] for h in hours if h["episode"] == 1)
    missed = [e["missing"] for e in _events(run, "dso", "bid deadline passed")]
    assert taken <= 2 and 1 <= sum("22" in m for m in missed) <= 1 + taken, (taken, missed)
    print(f"\nmessages: {len(dup_bids)} duplicate bids ignored, {dropped} dropped bids "
          f"imputed, {len(late_22)} late bids ignored, {len(missed)} bid deadlines")  # fmt: skip


def test_an_oversized_bid_is_cut_and_an_uncleared_hour_is_flagged(
    tmp_path: Path, bus_router: SharedRouter
) -> None:
    """Agent 12 bids 40 MW with a 0.5 MW connection limit (cut to it: the others' prices are
    physics), agent 17 bids 40 MW with none (the OPF cannot clear it: flagged, not values)."""
    run = "tbid"
    zdir = bus_router.zenoh
    agents = {a: Client(zdir / f"agent-{a}.json5") for a in ("12", "17")}
    dso = None
    try:
        for a, c in agents.items():
            assert c.opened()
            c.call("sub", key=keys.signal_key(run), raw=True)
            c.call("token", key=keys.alive_agent_key(run, a))
        cfg = DSOConfig(
            run=run,
            network="ieee33",
            zenoh_config=zdir / "dso.json5",
            agent_ids=SCN.agent_ids,
            episodes=1,
            n_envs=2,
            horizon=2,
            # 3 of 5 agents absent: 60% of the agent-hours imputed, still counted here
            timing={
                **FAST,
                "start_deadline_s": 3.0,
                "rejoin_deadline_s": 1.0,
                "void_imputed_share": 1.0,
            },
            connection_limit_mw={"12": 0.5},
            state_dir=tmp_path / "state",
            results_file=tmp_path / "results.jsonl",
            log_file=tmp_path / "dso.jsonl",
        )
        (tmp_path / "dso.json").write_text(cfg.model_dump_json())
        dso = children.spawn(
            [sys.executable, "-m", "dso_service", "--config", str(tmp_path / "dso.json")]
        )

        def bid(agent: str, t: int, mw: float) -> None:
            msg = Bid(run=run, episode=0, t=t, demand_mw=np.array([mw, mw]))
            agents[agent].call("pub", key=keys.bid_key(run, agent), hex=encode(msg).hex(), wait=5)

        def signal(t: int) -> Signal:
            key = keys.signal_key(run)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                for s in agents["12"].samples(key=key):
                    msg = decode(key, bytes.fromhex(s["payload"]))
                    assert isinstance(msg, Signal)
                    if msg.t == t:
                        return msg
                time.sleep(0.02)
            raise TimeoutError(f"no Signal({t})")

        signal(0)
        bid("12", 0, 40.0)
        bid("17", 0, 0.05)
        s1 = signal(1)
        bid("12", 1, 0.05)
        bid("17", 1, 40.0)
        s2 = signal(2)
        for a, c in agents.items():
            ready = encode(Ready(run=run, episode=0)).hex()
            c.call("pub", key=keys.ready_key(run, a), hex=ready, wait=5)
        assert dso.wait(60) == 0
    finally:
        if dso is not None and dso.poll() is None:
            dso.kill()
        for c in agents.values():
            c.close()
    col = {a: s1.agent_ids.index(a) for a in SCN.agent_ids}
    assert s1.cleared is not None and s2.cleared is not None
    np.testing.assert_allclose(s1.cleared.demand_mw[:, col["12"]], 0.5)
    assert not s1.cleared.not_cleared.any()
    assert (s1.cleared.dlmp_usd_per_mwh > 0).all() and (s1.cleared.v_pu_min > 0.9).all()
    assert s2.cleared.not_cleared.all()  # 40 MW at bus 17: published as not cleared
    cut = [e for e in read_log(tmp_path / "dso.jsonl") if e["event"].startswith("bid over")]
    assert [(e["agent"], e["bid_mw"], e["limit_mw"]) for e in cut] == [("12", 40.0, 0.5)]


@pytest.fixture
def combined(tmp_path: Path) -> Iterator[Path]:
    plan = Path(__file__).resolve().parents[1] / "deploy" / "faults" / "combined.toml"
    yield _up(tmp_path, "combined", 7, plan.read_text(), seed=0)


def test_the_combined_plan_finishes_and_is_counted(combined: Path) -> None:
    """The example plan: agent-17 killed in episode 2, the DSO in episode 4, 20% of the
    critics lost; 7 episodes then lcdm eval."""
    run = combined
    counts = json.loads((run / "faults.json").read_text())
    assert counts["by_kind"]["kill"] == 2
    assert counts["by_target"]["agent-17"]["kill"] == 1 and counts["by_target"]["dso"]["kill"] == 1
    drops = counts["by_kind"]["drop"]
    assert drops == sum(len(_events(run, p, "fault injected")) for p in ("dso", *AGENTS))
    assert [e["episode"] for e in _events(run, "dso", "episode done")] == list(range(7))
    partial = sum(len(_events(run, p, "consensus partial")) for p in AGENTS)
    rounds = sum(len(_metrics(run, p)) for p in AGENTS)
    for p in AGENTS:  # every agent trained to the end; agent-17 missed the episode it died in
        episodes = [int(r["episode"]) for r in _metrics(run, p)]
        assert episodes[-1] == 6 and len(episodes) == len(set(episodes)), (p, episodes)
    assert 2 not in [int(r["episode"]) for r in _metrics(run, "agent-17")]
    report = children.run(
        [sys.executable, "-m", "deploy.cli", "report", "--run-dir", str(run), "--no-figures"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert report.returncode == 0 and "faults injected: drop" in report.stdout
    ev = children.run(
        [sys.executable, "-m", "deploy.cli", "eval", "--run-dir", str(run)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr[-3000:]
    print(f"\ncombined: {drops} critics dropped, {partial} of {rounds} consensus rounds with "
          f"fewer neighbours; restarts {_result(run)['restarts']}")  # fmt: skip


def test_a_void_attempt_leaves_every_agent_as_it_was(void_run: Path, baseline_run: Path) -> None:
    """agent-17 killed at hour 12 of episode 1 with a void share of 5% (the session's
    ``void_run``): its 12 imputed hours void attempt 0, which every other agent drops entirely
    (no update, metrics row or checkpoint; learner digest as at its last checkpoint); attempt 1
    runs the episode again with 17 back, and every agent's metrics equal the fault-free run's."""
    run = void_run
    dso = _log(run, "dso")
    void = [e for e in dso if e["event"].startswith("episode void")]
    assert [(e["episode"], e["attempt"]) for e in void] == [(1, 0)], void
    done = [(e["episode"], e["attempt"]) for e in _events(run, "dso", "episode done")]
    assert done == [(0, 0), (1, 1), (2, 0)]
    for process in AGENTS:
        log = _log(run, process)
        if process != "agent-17":
            [dropped] = [e for e in log if e["event"] == "episode void: nothing learnt"]
            saved = [e for e in log if e["event"] == "checkpoint saved"]
            before = [e for e in saved if e["time"] < dropped["time"]]
            assert dropped["digest"] == before[-1]["digest"] and before[-1]["episodes_done"] == 1
        ours = [list(r.values())[:COMPARED] for r in _metrics(run, process)]
        theirs = [list(r.values())[:COMPARED] for r in _metrics(baseline_run, process)]
        assert [r[0] for r in ours] == ["0", "1", "2"], process  # each episode once
        assert ours == theirs, process


def test_bids_and_signals_lost_at_30_percent_cost_retries_not_episodes(tmp_path: Path) -> None:
    """30% of the bids dropped at the DSO and 30% of the signals corrupted at every agent
    (half of all round trips lost): the run finishes, no attempt is void, every agent learns
    every episode once, and few hours are imputed (a lost bid or signal costs a repeat, not
    the deadline; with the 3 s deadline of these tests about 8 repeats fit, so an agent-slot
    misses it with a chance of about 0.5^8)."""
    plan = """seed = 9
[[fault]]
kind = "drop"
keys = ["agent/*/bid"]
probability = 0.3
target = "dso"
[[fault]]
kind = "corrupt"
keys = ["dso/signal"]
probability = 0.3
"""
    run = _up(tmp_path, "lossy", 3, plan)
    assert not [e for e in _log(run, "dso") if e["event"].startswith("episode void")]
    done = _events(run, "dso", "episode done")
    assert [e["episode"] for e in done] == [0, 1, 2]
    imputed = sum(e["imputed_hours"] for e in done)
    assert imputed <= 0.1 * 3 * 24 * len(AGENTS), imputed
    for process in AGENTS:
        assert [int(r["episode"]) for r in _metrics(run, process)] == [0, 1, 2], process
    print(
        f"\n30% bids dropped, 30% signals corrupted: {imputed} agent-hours imputed, "
        f"{sum(e['retries'] for e in done)} repeats, walls {[e['wall_s'] for e in done]}"
    )


def test_duplicated_reordered_and_delayed_bids_and_signals_change_nothing(
    tmp_path: Path, baseline_run: Path
) -> None:
    """Each at 30%, on bids (at the DSO) and signals (at every agent), and 30% of liveliness
    changes dropped everywhere: nothing is lost, so every agent's metrics equal the fault-free
    run's, and a lost token appearance holds neither the start (the DSO asks for the tokens
    again) nor consensus (a neighbour that bid in the last hour is waited for)."""
    plan = """seed = 4
[[fault]]
kind = "drop"
keys = ["alive/**"]
probability = 0.3
[[fault]]
kind = "duplicate"
keys = ["agent/*/bid", "dso/signal"]
probability = 0.3
[[fault]]
kind = "reorder"
keys = ["agent/*/bid", "dso/signal"]
probability = 0.3
[[fault]]
kind = "delay"
keys = ["agent/*/bid", "dso/signal"]
probability = 0.3
delay_ms = 200
jitter_ms = 100
"""
    run = _up(tmp_path, "noloss", 2, plan)  # (each reordered signal waits up to 1 s: no
    for process in AGENTS:  # later payload passes it before its hour clears)
        ours = [list(r.values())[:COMPARED] for r in _metrics(run, process)]
        theirs = [list(r.values())[:COMPARED] for r in _metrics(baseline_run, process)]
        assert len(ours) == 2 and ours == theirs[:2], process
    lost = [  # token changes lost before the first episode, at the DSO or an agent
        e
        for p in ["dso", *AGENTS]
        for e in _events(run, p, "fault injected")
        if e["kind"] == "drop" and "/alive/" in e["key"] and e["episode"] == -1
    ]
    assert [e for e in lost if e["process"] == "dso"], lost  # the plan's seed hits the start
    started = _events(run, "dso", "dso starting")[0]["time"]
    live = _events(run, "dso", "agents live")[0]
    assert live["missing"] == [] and live["time"] - started < 10.0, live
    assert not [e for p in AGENTS for e in _log(run, p) if e["event"] == "consensus partial"]
