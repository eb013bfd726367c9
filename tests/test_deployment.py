"""The whole deployment over a real router: real OS processes, real OPF, real training.

One module-scoped training run (ieee33, cmacpo, 5 agent processes, E = 2, 3 episodes, with
the recorder) followed by an evaluation serves the end-to-end, privacy, recording, verify,
audit, replay and simulate checks. An agent killed and resumed from its checkpoint is
test_fault_behaviours' (a kill plan); what SIGTERM to lcdm up does is asserted on every run
the tests stop so (``tests.runs.up_until``: the stop and netns tests); the reproducibility
test reruns the session's baseline run (conftest.py).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bus_schema import (
    Bid,
    BusResults,
    Critic,
    EpisodeStart,
    SchemaError,
    Signal,
    alive_dso_key,
    bid_key,
    buses_key,
    children,
    critic_key,
    decode,
    dso_messages,
    parse_key,
    run_prefix,
    signal_key,
)
from bus_schema.jsonlog import read_log
from deploy.bus.netns import leftover
from deploy.bus.netns import unavailable as netns_unavailable
from deploy.experiments.simulate import simulate
from deploy.run.metrics import episode_totals
from deploy.scenario.model import load_scenario
from dso_service.config import DSOConfig
from load_agent.config import AgentConfig
from load_agent.loads import LoadParams
from tests.runs import ended, up
from tests.runs import lcdm as _lcdm

pytestmark = pytest.mark.integration  # OS processes over a real router

SCENARIO = load_scenario("ieee33")
AGENTS = [f"agent-{a}" for a in SCENARIO.agent_ids]
EPISODES, ENVS = 3, 2


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("e2e") / "run"
    up = _lcdm(
        "up", "--episodes", str(EPISODES), "--envs", str(ENVS), "--seed", "3",
        "--run-dir", str(run_dir), "--record", str(run_dir / "bus.mcap"), "--no-eval",
    )  # fmt: skip
    assert up.returncode == 0, up.stderr[-4000:]
    ev = _lcdm("eval", "--run-dir", str(run_dir))
    assert ev.returncode == 0, ev.stderr[-4000:]
    assert "total" in ev.stdout
    return run_dir


def test_every_process_exits_zero(trained: Path) -> None:
    result = json.loads((trained / "train_result.json").read_text())
    assert set(result["exit_codes"]) == {"router", "dso", "recorder", *AGENTS}
    for name, codes in result["exit_codes"].items():
        assert codes == [0], f"{name} exited with {codes}"
    assert all(n == 0 for n in result["restarts"].values())


def test_deployment_json_names_every_process(trained: Path) -> None:
    info = json.loads((trained / "deployment.json").read_text())
    run = json.loads((trained / "run.json").read_text())["run"]
    assert info["run"] == run and info["key_prefix"] == run_prefix(run)
    assert info["router"]["endpoint"].startswith("tcp/127.0.0.1:")
    assert {p["name"] for p in info["processes"]} == {"dso", "recorder", *AGENTS}
    by_name = {p["name"]: p for p in info["processes"]}
    assert by_name["dso"]["publishes"] == [dso_messages(run)]
    assert by_name["dso"]["tokens"] == [alive_dso_key(run)]
    assert by_name["recorder"]["publishes"] == [] and by_name["recorder"]["tokens"] == []
    for process, agent_id in zip(AGENTS, SCENARIO.agent_ids, strict=True):
        assert {parse_key(k).agent_id for k in by_name[process]["publishes"]} == {agent_id}
    assert all(isinstance(p["pid"], int) for p in info["processes"])
    # rewritten when the DSO has ended: every process's peak PSS over the phase, in KiB
    for p in [info["router"], *info["processes"]]:
        assert p["pss_peak_kib"] > 10 * 1024 and p["cpu_s"] > 0, p
    assert info["pss_total_peak_kib"] == sum(
        p["pss_peak_kib"] for p in [info["router"], *info["processes"]]
    )
    assert sorted(map(sorted, info["comm_edges"])) == sorted(map(sorted, SCENARIO.edges))
    for process in ("dso", "recorder", *AGENTS):
        path = trained / "zenoh" / f"{process}.json5"
        assert path.stat().st_mode & 0o777 == 0o600


def test_metrics_are_complete(trained: Path) -> None:
    for process, agent_id in zip(AGENTS, SCENARIO.agent_ids, strict=True):
        with (trained / "metrics" / f"{process}.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert [int(r["episode"]) for r in rows] == list(range(EPISODES))
        for r in rows:
            assert r["agent"] == agent_id
            for col in ("return", "cost", "allowance", "kl", "lam", "nu", "consensus_distance"):
                assert r[col] != "" and r[col] != "nan" or col in ("lam", "nu"), (col, r)
            assert float(r["cost"]) > 0
            assert int(r["neighbours_heard"]) == 2  # the ring: every agent has two neighbours
    assert (trained / "logs" / "dso.jsonl").exists()
    for process in AGENTS:
        assert (trained / "logs" / f"{process}.jsonl").exists()


def test_eval_is_consistent_with_what_agents_settled(trained: Path) -> None:
    summary = json.loads((trained / "eval.json").read_text())
    assert len(summary["days"]) == 52
    agents = summary["agents"]
    assert set(agents) == set(SCENARIO.agent_ids)
    total = sum(a["profit_usd_per_day"] for a in agents.values())
    assert summary["total"]["profit_usd_per_day"] == pytest.approx(total, rel=1e-12)
    # the agents' own logs (an independent channel) report the settled rewards per episode
    for process, agent_id in zip(AGENTS, SCENARIO.agent_ids, strict=True):
        done = [
            e
            for e in read_log(trained / "eval" / "logs" / f"{process}.jsonl")
            if e["event"] == "episode done" and e["split"] == "eval"
        ]
        assert len(done) == 1
        assert agents[agent_id]["profit_usd_per_day"] == pytest.approx(done[0]["mean_return"])
        assert agents[agent_id]["emission_t_per_day"] == pytest.approx(done[0]["mean_cost_t"])
        assert agents[agent_id]["violation_rate"] >= 0
    net = summary["network"]
    assert 0.9 < net["v_pu_min"] <= net["v_pu_max"] < 1.1
    assert net["shed_mwh"] >= 0


def test_dso_and_agents_get_only_their_own_private_files(trained: Path) -> None:
    private = trained / "private"
    dso = json.loads((private / "dso.json").read_text())
    DSOConfig.model_validate(dso)
    load_fields = set(LoadParams.model_fields) - {"agent_id"}
    text = json.dumps(dso)
    for field in (*load_fields, "uc_mw", "learner"):
        assert f'"{field}"' not in text, f"the DSO's file holds agent field {field}"
    # the protocol's deadlines and the fault plan are the same public settings for everyone
    shared = {
        "run", "zenoh_config", "agent_ids", "log_file", "tensorboard_dir", "seed", "timing",
        "faults",
    }  # fmt: skip
    dso_only = set(DSOConfig.model_fields) - shared
    dso_only |= {"gen", "res", "voll_usd_per_mwh", "p_grid_max_mw", "line_max_i_ka"}  # assets
    for process, agent_id in zip(AGENTS, SCENARIO.agent_ids, strict=True):
        cfg = AgentConfig.model_validate_json((private / f"{process}.json").read_text())
        assert [p.agent_id for p in cfg.loads] == [agent_id]
        raw_keys = _keys(json.loads((private / f"{process}.json").read_text()))
        assert not raw_keys & dso_only, f"{process}'s file holds DSO fields {raw_keys & dso_only}"
        assert (private / f"{process}.json").stat().st_mode & 0o777 == 0o600
    # each process was started with its own file and nothing else
    for entry in read_log(trained / "logs" / "dso.jsonl"):
        assert "util_a" not in json.dumps(entry)


def _keys(obj: object) -> set[str]:
    """Every mapping key anywhere in a JSON document."""
    if isinstance(obj, dict):
        return set(obj) | set().union(*(_keys(v) for v in obj.values()))
    if isinstance(obj, list):
        return set().union(*(_keys(v) for v in obj)) if obj else set()
    return set()


def test_recording_opens_with_mcap_and_holds_every_signal_and_bid(trained: Path) -> None:
    """Every message of the run, each decodable; every Signal, Bid and EpisodeStart at least
    once. Repeats may come on top, even without faults (a bid slower than twice the usual
    latency on a loaded machine): a repeated Signal names whom it waits for, a re-sent bid is
    the same bytes."""
    seen: dict[str, int] = {}
    critics: set[tuple[str, int]] = set()
    firsts: dict[str, set[tuple[int, int]]] = {}  # Signals and bids by (episode, t)
    starts: set[tuple[int, int]] = set()
    bids: dict[tuple[str, int, int, int], set[bytes]] = {}
    with (trained / "bus.mcap").open("rb") as f:
        reader = make_reader(f)
        (meta,) = [m.metadata for m in reader.iter_metadata() if m.name == "lcdm"]
        assert meta["scenario"] == "ieee33" and meta["algo"] == "cmacpo"
        for _, channel, message in reader.iter_messages():
            parsed = parse_key(channel.topic)
            if parsed is not None and parsed.is_liveliness:
                assert channel.message_encoding == "json"
                continue
            assert channel.message_encoding == "msgpack"
            try:
                msg = decode(channel.topic, message.data)
            except SchemaError as err:  # pragma: no cover - the assertion message is the point
                pytest.fail(f"recorded payload outside the schema: {err}")
            seen[type(msg).__name__] = seen.get(type(msg).__name__, 0) + 1
            if isinstance(msg, Critic):
                critics.add((channel.topic, msg.episode))
            if isinstance(msg, EpisodeStart):
                starts.add((msg.episode, msg.attempt))
            if isinstance(msg, Signal) and not msg.waiting_for:
                firsts.setdefault(channel.topic, set()).add((msg.episode, msg.t))
            if isinstance(msg, Bid | BusResults):
                firsts.setdefault(channel.topic, set()).add((msg.episode, msg.t))
            if isinstance(msg, Bid):
                at = (channel.topic, msg.episode, msg.t, msg.start)
                bids.setdefault(at, set()).add(bytes(message.data))
    run = meta["run"]
    assert set(seen) == {"EpisodeStart", "Signal", "BusResults", "Bid", "Ready", "Critic"}
    assert starts == {(e, 0) for e in range(EPISODES)}  # one attempt each
    assert firsts[signal_key(run)] == {(e, t) for e in range(EPISODES) for t in range(25)}
    # every bus's results of every cleared hour, once each
    assert seen["BusResults"] == EPISODES * 24
    assert firsts[buses_key(run)] == {(e, t) for e in range(EPISODES) for t in range(24)}
    assert len(bids) == EPISODES * 24 * len(AGENTS)
    assert all(len(payloads) == 1 for payloads in bids.values())
    for a in SCENARIO.agent_ids:
        assert firsts[bid_key(run, a)] == {(e, t) for e in range(EPISODES) for t in range(24)}
    # every agent's critic of every episode (re-sent while neighbours may still wait)
    assert critics == {(critic_key(run, a), e) for a in SCENARIO.agent_ids for e in range(EPISODES)}
    print(f"\nrecorded {seen['Signal'] - EPISODES * 25} repeated Signals in a fault-free run")


def _tampered(src: Path, dst: Path, change, extra: list | None = None) -> Path:  # noqa: ANN001
    """A copy of recording ``src`` with the first sample ``change`` rewrites (it returns the new
    sample, or None to keep the old one) and ``extra`` samples at the end."""
    from deploy.recording.format import RecordingReader, RecordingWriter

    reader = RecordingReader(src)
    changed = False
    with RecordingWriter(dst, reader.read_meta()) as w:
        for sample in reader:
            new = None if changed else change(sample)
            changed = changed or new is not None
            w.write(new or sample)
        for sample in extra or []:
            w.write(sample)
    assert changed or extra
    return dst


def _msgpack_edit(sample, edit):  # noqa: ANN001, ANN202
    import dataclasses

    import msgpack

    doc = msgpack.unpackb(sample.payload, raw=False)
    edit(doc)
    return dataclasses.replace(sample, payload=msgpack.packb(doc, use_bin_type=True))


def test_verify_passes_on_the_recording_and_fails_on_one_changed_dlmp(
    trained: Path, tmp_path: Path
) -> None:
    import numpy as np

    ok = _lcdm("verify", str(trained / "bus.mcap"), "--scenario", "ieee33")
    assert ok.returncode == 0, ok.stdout[-2000:] + ok.stderr[-2000:]
    assert f"{EPISODES * 24} hours re-cleared (0 without" in ok.stdout and ": ok" in ok.stdout

    def bump(doc: dict) -> None:
        dlmp = doc["cleared"]["dlmp_usd_per_mwh"]
        arr = np.frombuffer(dlmp["data"], "<f8").copy()
        arr[1] *= 1 + 1e-5  # one DLMP of one agent bus, one day, one hour
        dlmp["data"] = arr.tobytes()

    def change(sample):  # noqa: ANN001, ANN202
        parsed = parse_key(sample.key)
        if parsed is not None and parsed.kind == "signal":
            msg = decode(sample.key, sample.payload)
            if (msg.episode, msg.t) == (0, 5):
                return _msgpack_edit(sample, bump)
        return None

    bad = _tampered(trained / "bus.mcap", tmp_path / "bad.mcap", change)
    failed = _lcdm("verify", str(bad), "--scenario", "ieee33")
    assert failed.returncode == 1, failed.stdout[-2000:]
    assert "FAILED" in failed.stdout
    rows = [line.split() for line in failed.stdout.splitlines() if line[:7].strip().isdigit()]
    bad_rows = [r for r in rows if float(r[2]) > 1e-6]
    assert [(r[0], r[1]) for r in bad_rows] == [("0", "4")]  # Signal(t=5) carries hour 4


def test_audit_passes_on_the_run_and_fails_on_a_leaked_utility_or_a_non_agent_critic(
    trained: Path, tmp_path: Path
) -> None:
    import numpy as np

    from bus_schema import Critic, encode, run_prefix
    from deploy.recording.format import Recorded

    rec = trained / "bus.mcap"
    ok = _lcdm("audit", str(rec), "--run-dir", str(trained))
    assert ok.returncode == 0, ok.stdout[-3000:]
    assert "audit: ok" in ok.stdout and "agent-12" in ok.stdout and "Critic" in ok.stdout
    own = AgentConfig.model_validate_json((trained / "private" / "agent-12.json").read_text())
    util_a, util_b = own.loads[0].util_a, own.loads[0].util_b

    def is_bid_of_12(sample) -> bool:  # noqa: ANN001
        return sample.key.endswith("/agent/12/bid")

    def extra_field(doc: dict) -> None:  # a msgpack float64 under an innocent name
        doc["note"] = util_a

    def in_array(doc: dict) -> None:  # numpy little-endian bytes inside the demand array
        arr = np.frombuffer(doc["demand_mw"]["data"], "<f8").copy()
        arr[0] = util_b
        doc["demand_mw"]["data"] = arr.tobytes()

    for name, edit in (("field", extra_field), ("array", in_array)):
        bad = _tampered(
            rec,
            tmp_path / f"{name}.mcap",
            lambda s, e=edit: _msgpack_edit(s, e) if is_bid_of_12(s) else None,
        )
        out = _lcdm("audit", str(bad), "--run-dir", str(trained))
        assert out.returncode == 1, out.stdout[-3000:]
        assert "carries a private value of agent-12 util_" in out.stdout, out.stdout[-3000:]

    run = own.run
    critic = Critic(run=run, episode=0, round=0, params=np.full(4, 0.125, dtype=np.float32))
    t = time.time_ns()
    wrong_key = f"{run_prefix(run)}/dso/critic"
    bad = _tampered(
        rec,
        tmp_path / "critic.mcap",
        lambda s: None,
        [Recorded(wrong_key, "put", t, t, encode(critic))],
    )
    out = _lcdm("audit", str(bad), "--run-dir", str(trained))
    assert out.returncode == 1, out.stdout[-3000:]
    assert (
        f"VIOLATION {wrong_key} (message 1 of its channel): a critic published by dso" in out.stdout
    )

    # a bid of an agent the run does not have: a key no role may publish under
    stranger = bid_key(run, "99")
    bid = Bid(run=run, episode=0, t=0, demand_mw=np.full(ENVS, 0.5))
    bad = _tampered(
        rec,
        tmp_path / "stranger.mcap",
        lambda s: None,
        [Recorded(stranger, "put", t, t, encode(bid))],
    )
    out = _lcdm("audit", str(bad), "--run-dir", str(trained))
    assert out.returncode == 1, out.stdout[-3000:]
    assert f"{stranger} (message 1 of its channel): no process of this run may" in out.stdout


def test_simulate_gives_the_bus_runs_results(trained: Path) -> None:
    """``lcdm simulate`` with the run's seed trains and evaluates exactly as the deployment did:
    the same days, episode seeds, meter data, learner seeds and code path, only without the bus."""
    out = simulate("ieee33", "cmacpo", EPISODES, ENVS, 3, {})
    totals = episode_totals(trained / "metrics")
    assert [t["return"] for t in totals] == pytest.approx(
        [r["team_return"] for r in out["history"]], rel=1e-9
    )
    assert [t["emission_t"] for t in totals] == pytest.approx(
        [r["team_emission"] for r in out["history"]], rel=1e-9
    )
    total = json.loads((trained / "eval.json").read_text())["total"]
    assert total["profit_usd_per_day"] == pytest.approx(out["result"]["eval_return"], rel=1e-9)
    assert total["emission_t_per_day"] == pytest.approx(out["result"]["eval_emission"], rel=1e-9)
    assert total["violation_rate"] == pytest.approx(out["result"]["eval_violation_rate"], abs=1e-12)
    assert total["mean_daily_excess"] == pytest.approx(
        out["result"]["eval_mean_daily_excess"], rel=1e-9, abs=1e-12
    )


def _start_up(run_dir: Path, *extra: str) -> tuple[subprocess.Popen, dict[str, int]]:
    """A long ``lcdm up`` (1000 episodes, no eval) and, once its agents are live
    (deployment.json), the pid of every process it started, by name."""
    up = children.spawn(
        [
            sys.executable, "-m", "deploy.cli", "up", "--episodes", "1000", "--envs", "1",
            "--run-dir", str(run_dir), "--no-eval", *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not (run_dir / "deployment.json").exists() and time.monotonic() < deadline:
        assert up.poll() is None, up.communicate()[1][-4000:]
        time.sleep(0.1)
    info = json.loads((run_dir / "deployment.json").read_text())
    return up, {"router": info["router"]["pid"]} | {p["name"]: p["pid"] for p in info["processes"]}


def test_a_dso_stopped_from_outside_is_not_a_finished_run(tmp_path: Path) -> None:
    """SIGTERM to the DSO alone (not through ``lcdm up``): it exits 0 as every orderly stop
    does, is not restarted, and ``lcdm up`` says training did not finish (exit 1)."""
    up, started = _start_up(tmp_path / "run")
    try:
        os.kill(started["dso"], signal.SIGTERM)
        _, err = up.communicate(timeout=120)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 1, err[-4000:]
    assert "training did not finish (the DSO was stopped before its episodes were done)" in err
    result = json.loads((tmp_path / "run" / "train_result.json").read_text())
    assert result["exit_codes"]["dso"] == [0] and result["restarts"]["dso"] == 0


@pytest.mark.parametrize(
    "hosts",
    [
        "local",
        pytest.param(
            "netns",
            marks=[
                pytest.mark.skipif(netns_unavailable() is not None, reason="no netns"),
                pytest.mark.xdist_group("netns"),
            ],
        ),
    ],
)
def test_sigkill_to_lcdm_up_leaves_no_process_it_started(tmp_path: Path, hosts: str) -> None:
    """No chance to clean up: each child (router, DSO, agents, recorder; through ``ip netns
    exec`` too) is killed by the kernel with its parent (``bus_schema.children``)."""
    run_dir = tmp_path / "run"
    up, started = _start_up(run_dir, "--record", str(tmp_path / "bus.mcap"), "--hosts", hosts)
    pids = list(started.values())
    try:
        assert {"router", "dso", "recorder", *AGENTS} == set(started)
        up.kill()
        up.wait(10)
        deadline = time.monotonic() + 5
        while not all(ended(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [pid for pid in pids if not ended(pid)] == []
    finally:
        if up.poll() is None:
            up.kill()
        if hosts == "netns":  # the namespaces stay until the run is resumed (or removed here)
            run = json.loads((run_dir / "run.json").read_text())["run"]
            for ns in leftover(run):
                children.run(["ip", "netns", "del", ns], check=True)


def test_a_centralised_learner_runs_as_one_process_holding_every_load(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    up = _lcdm("up", "--algo", "cpo", "--episodes", "1", "--envs", "1", "--run-dir", str(run_dir))
    assert up.returncode == 0, up.stderr[-4000:]
    result = json.loads((run_dir / "train_result.json").read_text())
    assert set(result["exit_codes"]) == {"router", "dso", "agent-central"}
    with (run_dir / "metrics" / "agent-central.csv").open() as f:
        assert sorted(r["agent"] for r in csv.DictReader(f)) == sorted(SCENARIO.agent_ids)
    private = AgentConfig.model_validate_json(
        (run_dir / "private" / "agent-central.json").read_text()
    )
    assert private.neighbours == [] and private.weights == {}  # nothing to share
    summary = json.loads((run_dir / "eval.json").read_text())
    assert set(summary["agents"]) == set(SCENARIO.agent_ids)


@pytest.mark.parametrize("groups", [1, 2])
def test_a_run_is_reproducible_from_its_seed(
    tmp_path: Path, groups: int, request: pytest.FixtureRequest
) -> None:
    """Same seed, same metrics to the last bit: nothing depends on process or message timing,
    also when the DSO clears the days in groups (overlapping the agents' bids). E = groups,
    3 episodes, seed 5; with one group the first of the two runs is the session's baseline."""
    if groups == 1:
        first = request.getfixturevalue("baseline_run")
    else:
        first = up(tmp_path, "first", 3, None, groups=groups)
    second = up(tmp_path, "second", 3, None, groups=groups)
    for process in AGENTS:
        rows = [
            (d / "metrics" / f"{process}.csv").read_text().splitlines() for d in (first, second)
        ]
        assert len(rows[0]) == 4
        # episode .. loss_c: the learning itself; the consensus columns after them depend on
        # which neighbours were heard in time, which the end-to-end test checks on its own
        assert [r.split(",")[:12] for r in rows[0]] == [r.split(",")[:12] for r in rows[1]]
