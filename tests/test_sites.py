"""``lcdm sites plan`` / ``lcdm sites check``: one folder per party, each with only its own
secrets, checked file by file; a bundle's findings name the file and the reason; and a TLS
bundle started party by party from its folders trains over loopback, its view following,
then evaluates from the folders' checkpoints."""

from __future__ import annotations

import csv
import json
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from bus_schema import children
from bus_schema.jsonlog import read_log
from deploy.bus import tls
from deploy.bus.acl import put_rights
from deploy.cli.main import main
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from deploy.sites.check import check_sites
from deploy.sites.evaluation import bundle_eval
from deploy.sites.plan import (
    EVAL,
    PLAN_FILE,
    START,
    START_EVAL,
    SitePlan,
    bundle_policy,
    plan_sites,
    renew,
    unit_name,
)
from dso_service.profiles import load_profiles
from tests.runs import fast_scenario


def _plan(
    tmp: Path, router: str, episodes: int = 2, scenario: str = "ieee33", algo: str = "cmacpo"
) -> SitePlan:
    spec = RunSpec(scenario=scenario, algo=algo, episodes=episodes, n_envs=1, seed=3, run="rsite")
    return plan_sites(spec, router, tmp / "bundle", python=sys.executable)


def _files(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _secrets(bundle: Path, party: str) -> list[bytes]:
    """What only ``party`` may hold: its private key, its password, its private configs' data
    of both phases (an agent's meter series, load parameters and allowance, the DSO's
    connection limits)."""
    folder = bundle / party
    out = [b"".join(key.read_bytes().splitlines()[1:-1])[:64] for key in folder.glob("tls/*.key")]
    for config in folder.glob("zenoh/*.json5"):
        auth = json.loads(config.read_text()).get("transport", {}).get("auth", {})
        if "usrpwd" in auth:
            out.append(auth["usrpwd"]["password"].encode())
    for private in [*folder.glob("private/*.json"), *folder.glob("eval/private/*.json")]:
        cfg = json.loads(private.read_text())
        for field in ("uc_mw", "loads", "connection_limit_mw"):
            if field in cfg:
                out.append(json.dumps(cfg[field])[:200].encode())
        out += [json.dumps(load["allowance_t"]).encode() for load in cfg.get("loads", [])]
    return out


@pytest.mark.parametrize("transport", ["tls", "tcp"])
def test_each_party_folder_holds_its_own_secrets_only(tmp_path: Path, transport: str) -> None:
    plan = _plan(tmp_path, f"{transport}/127.0.0.1:7447")
    bundle = tmp_path / "bundle"
    names = [p.name for p in plan.parties]
    assert names[0] == "router" and {"dso", "recorder", "replay", "view", "agent-12"} <= set(names)
    # the view's folder: its credentials and its commands, nothing else
    key = ["tls/ca.pem", "tls/view.key", "tls/view.pem"] if transport == "tls" else []
    assert sorted(str(p.relative_to(bundle / "view")) for p in _files(bundle / "view")) == sorted(
        [*key, "zenoh/view.json5", "start.sh", "start-eval.sh", "lcdm-view.service",
         "lcdm-view-eval.service"]
    )  # fmt: skip
    rights = put_rights(bundle_policy(plan))  # one router serves both phases
    assert rights["agent-12"] == sorted(
        f"lcdm/{r}/agent/12/{k}"
        for r in (plan.run, plan.eval_run)
        for k in ("bid", "critic", "ready")
    )
    assert rights["view"] == [] and rights["replay"] == [f"lcdm/{plan.replay_run}/**"]
    for n in names:  # both phases' private configs, each for its run
        for private, run in (("private", plan.run), ("eval/private", plan.eval_run)):
            if n == "dso" or n.startswith("agent-"):
                cfg = json.loads((bundle / n / private / f"{n}.json").read_text())
                assert cfg["run"] == run and cfg["zenoh_config"] == f"zenoh/{n}.json5"
    secrets = {n: _secrets(bundle, n) for n in names}
    for n in names:
        if n != "router":
            assert secrets[n], f"{n}: no secret found to look for"
        for path, data in _files(bundle / n).items():
            for other in names:
                if other == n:
                    continue
                for secret in secrets[other]:
                    # over tcp the router's dictionary holds every password: it checks them
                    allowed = transport == "tcp" and path.name == "credentials.txt"
                    assert allowed or secret not in data, f"{path} holds {other}'s secret"
        assert stat.S_IMODE((bundle / n).stat().st_mode) == 0o700
        for path in _files(bundle / n):
            public = path.name == tls.CA_CERT or path.suffix == ".service"
            assert public or stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, path
    if transport == "tls":  # the CA's key is the operator's, in no party's folder
        ca_key = (bundle / "ca" / tls.CA_KEY).read_bytes().splitlines()[1]
        assert not any(ca_key in d for n in names for d in _files(bundle / n).values())
    assert check_sites(bundle, offline=True) == []


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_every_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "tls/127.0.0.1:7447")
    units = [
        tmp_path / "bundle" / p.name / unit_name(p.name, phase)
        for p in plan.parties
        for phase in ("train", "eval")
        if phase == "train" or p.eval_argv is not None
    ]
    assert len(units) == 2 * len(plan.parties) - 2  # the router and the replay: training only
    done = subprocess.run(["systemd-analyze", "verify", *map(str, units)], capture_output=True)
    assert done.returncode == 0 and done.stderr == b"", done.stderr.decode()


def test_sites_check_names_the_file_and_the_reason(tmp_path: Path) -> None:
    _plan(tmp_path, "tls/127.0.0.1:7447")
    b = tmp_path / "bundle"
    other = tls.new_authority("another CA")
    key, cert = tls.issue(other, "agent-12")
    (b / "agent-12/tls/agent-12.pem").write_bytes(cert)
    (b / "agent-12/tls/agent-12.key").write_bytes(key)
    shutil.copy(b / "agent-19/tls/agent-19.key", b / "agent-17/tls/agent-17.key")
    (b / "dso/tls/dso.key").chmod(0o644)
    rcfg = json.loads((b / "router/router.json5").read_text())
    rcfg["access_control"]["rules"][0]["key_exprs"].append("lcdm/**")
    (b / "router/router.json5").write_text(json.dumps(rcfg))
    rec = json.loads((b / "recorder/zenoh/recorder.json5").read_text())
    rec["connect"]["endpoints"] = ["tls/127.0.0.1:9999"]
    (b / "recorder/zenoh/recorder.json5").write_text(json.dumps(rec))
    errors = check_sites(b, offline=True)
    expect = [
        ("agent-12/tls/agent-12.pem", "not signed by the CA"),
        ("agent-17/tls/agent-17.key", "not the key of"),
        ("dso/tls/dso.key", "readable by others"),
        ("router/router.json5", "access_control is not the one the scenario"),
        ("recorder/zenoh/recorder.json5", "connects to"),
    ]
    for file, why in expect:
        assert any(str(b / file) in e and why in e for e in errors), (file, why, errors)
    assert len(errors) == len(expect), errors
    assert check_sites(tmp_path, offline=True) == [
        f"{tmp_path / PLAN_FILE}: missing (not a bundle of lcdm sites plan)"
    ]


def test_renew_issues_a_fresh_identity_the_check_accepts(tmp_path: Path) -> None:
    _plan(tmp_path, "tls/127.0.0.1:7447")
    b = tmp_path / "bundle"
    before = {p: (b / p / "tls" / f"{p}.pem").read_bytes() for p in ("agent-12", "router")}
    for party in before:
        renew(b, party)
        assert (b / party / "tls" / f"{party}.pem").read_bytes() != before[party]
    assert check_sites(b, offline=True) == []
    with pytest.raises(ValueError, match="not in"):
        renew(b, "mallory")


def test_sites_eval_names_the_results_not_pooled(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "tcp/127.0.0.1:7447")
    b = tmp_path / "bundle"
    with pytest.raises(ValueError, match="missing") as err:
        bundle_eval(b)
    agents = [p.name for p in plan.parties if p.role == "agent"]
    assert str(err.value).count("agent_eval") == len(agents) and "dso_results.jsonl" in str(
        err.value
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _until(
    what: str, cond: Callable[[], Any], procs: dict[str, subprocess.Popen], timeout_s: float
) -> Any:
    """Wait for ``cond()`` to hold (its value); fail if a party exits non-zero first."""
    deadline = time.monotonic() + timeout_s
    while not (got := cond()):
        failed = {n: p.returncode for n, p in procs.items() if p.poll() not in (None, 0)}
        assert not failed, f"{what}: parties failed first: {failed}"
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        time.sleep(0.2)
    return got


def _done(log: Path) -> bool:
    return log.exists() and any(e["event"] == "dso done" for e in read_log(log))


def _view_state(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url + "state", timeout=10) as r:
        return json.loads(r.read())


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_a_tls_bundle_started_from_its_folders_trains_and_evaluates(tmp_path: Path) -> None:
    """Each party started by its own start.sh in its own folder (as on its own machine),
    all over mutual TLS: the router is reachable for sites check, the view follows the run,
    the DSO runs its episodes, the agent process trains and the recorder records; then, by
    start-eval.sh through the same router, the DSO, the agent (from its folder's checkpoint)
    and the recorder run the evaluation on every test day. A centralised learner (cpo: one
    agent process) keeps the start-up short; the privacy tests above plan cmacpo's five."""
    scenario = str(fast_scenario(tmp_path))
    plan = _plan(tmp_path, f"tls/127.0.0.1:{_free_port()}", 2, scenario, algo="cpo")
    bundle = tmp_path / "bundle"
    procs: dict[str, subprocess.Popen] = {}
    marks = [time.monotonic()]

    def start(party: str, script: str = START, *args: str, **kw: Any) -> subprocess.Popen:
        name = party if script == START else f"{party}-eval"
        if "stdout" not in kw:
            kw["stdout"] = (bundle / party / "logs" / f"{name}.stderr").open("w")
            kw["stderr"] = subprocess.STDOUT
        procs[name] = children.spawn([str(bundle / party / script), *args], **kw)
        return procs[name]

    try:
        start("router")
        _until("the router serves", (bundle / "router" / "router.serving.json").exists, procs, 30)
        assert check_sites(bundle) == []  # online: the recorder's session opens
        view = start(
            "view", START, "--port", "0", stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True,
        )  # fmt: skip
        assert view.stdout is not None
        url = view.stdout.readline().split()[-1]
        _until(
            "the view follows the run",
            lambda: _view_state(url).get("status") == f"following run {plan.run} (train)",
            procs,
            60,
        )
        marks.append(time.monotonic())  # the view follows
        for party in ("recorder", "agent-central", "dso"):
            start(party)
        _until("the DSO's training", lambda: _done(bundle / "dso/logs/dso.jsonl"), procs, 240)
        assert procs["dso"].wait(60) == 0  # done: it exits on its own
        with (bundle / "agent-central" / "metrics" / "agent-central.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert {r["episode"] for r in rows} == {"0", "1"}
        assert len(rows) == 2 * len(load_scenario("ieee33").agent_ids)  # a row per load
        seen = _until(  # every cleared hour, told by the DSO to the view's certificate
            "the view's hours",
            lambda: (d := _view_state(url))["state"]["hours_cleared"] == 2 * 24 and d,
            procs,
            30,
        )
        assert seen["state"]["run"] == plan.run and seen["feeder"]["allowance_t"] is None

        marks.append(time.monotonic())  # the view saw every hour
        for party in ("recorder", "agent-central", "dso"):
            start(party, START_EVAL)
        for party in ("agent-central", "recorder"):  # meanwhile the training's go (another run)
            procs[party].send_signal(signal.SIGTERM)
        dso_log = bundle / "dso" / EVAL.logs / "dso.jsonl"
        _until("the DSO's evaluation", lambda: _done(dso_log), procs, 240)
        assert procs["dso-eval"].wait(60) == 0
        marks.append(time.monotonic())
        agent_dir = bundle / "agent-central"
        assert main(["sites", "eval", str(bundle)]) == 0  # the parties' results, in place
        summary = json.loads((bundle / "eval.json").read_text())
        assert len(summary["days"]) == len(load_profiles().test_days) == plan.eval_n_envs
        assert summary["algo"] == "cpo" and set(summary["agents"]) == set(
            load_scenario("ieee33").agent_ids
        )
        loaded = [e for e in read_log(agent_dir / EVAL.logs / "agent-central.jsonl")
                  if e["event"] == "checkpoint loaded"]  # fmt: skip
        assert [e["episodes_done"] for e in loaded] == [2]
    finally:
        for p in reversed(procs.values()):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {n: p.wait(30) for n, p in procs.items()}
    assert set(codes.values()) == {0}, codes
    assert (bundle / "recorder" / "bus.mcap").stat().st_size > 0
    assert (bundle / "recorder" / EVAL.dir / "bus.mcap").stat().st_size > 0
    lap = [round(b - a, 1) for a, b in zip(marks, marks[1:], strict=False)]
    print(f"\nbundle: router and view up {lap[0]} s, training {lap[1]} s, evaluation {lap[2]} s")
