"""``lcdm sites plan`` / ``lcdm sites check``: one folder per party, each with only its own
secrets, checked file by file; a bundle's findings name the file and the reason; and a TLS
bundle started party by party from its folders trains over loopback."""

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
from pathlib import Path

import pytest

from bus_schema import children
from bus_schema.jsonlog import read_log
from deploy.bus import tls
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from deploy.sites.check import check_sites
from deploy.sites.plan import PLAN_FILE, START, SitePlan, plan_sites, renew
from tests.runs import fast_scenario


def _plan(
    tmp: Path, router: str, episodes: int = 2, scenario: str = "ieee33", algo: str = "cmacpo"
) -> SitePlan:
    spec = RunSpec(scenario=scenario, algo=algo, episodes=episodes, n_envs=1, seed=3, run="rsite")
    return plan_sites(spec, router, tmp / "bundle", python=sys.executable)


def _files(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _secrets(bundle: Path, party: str) -> list[bytes]:
    """What only ``party`` may hold: its private key, its password, its private config's
    data (an agent's meter series and load parameters, the DSO's connection limits)."""
    folder = bundle / party
    out = [b"".join(key.read_bytes().splitlines()[1:-1])[:64] for key in folder.glob("tls/*.key")]
    for config in folder.glob("zenoh/*.json5"):
        auth = json.loads(config.read_text()).get("transport", {}).get("auth", {})
        if "usrpwd" in auth:
            out.append(auth["usrpwd"]["password"].encode())
    for private in folder.glob("private/*.json"):
        cfg = json.loads(private.read_text())
        for field in ("uc_mw", "loads", "connection_limit_mw"):
            if field in cfg:
                out.append(json.dumps(cfg[field])[:200].encode())
    return out


@pytest.mark.parametrize("transport", ["tls", "tcp"])
def test_each_party_folder_holds_its_own_secrets_only(tmp_path: Path, transport: str) -> None:
    plan = _plan(tmp_path, f"{transport}/127.0.0.1:7447")
    bundle = tmp_path / "bundle"
    names = [p.name for p in plan.parties]
    assert names[0] == "router" and {"dso", "recorder", "replay", "agent-12"} <= set(names)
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
    units = [tmp_path / "bundle" / p.name / f"lcdm-{p.name}.service" for p in plan.parties]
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_a_tls_bundle_started_from_its_folders_trains(tmp_path: Path) -> None:
    """Each party started by its own start.sh in its own folder (as on its own machine):
    the router is reachable for sites check, the DSO runs its episodes, the agent process
    trains and the recorder records, all over mutual TLS. A centralised learner (cpo: one
    agent process) keeps the start-up short; the privacy tests above plan cmacpo's five."""
    scenario = str(fast_scenario(tmp_path))
    plan = _plan(tmp_path, f"tls/127.0.0.1:{_free_port()}", 2, scenario, algo="cpo")
    bundle = tmp_path / "bundle"
    procs: dict[str, subprocess.Popen] = {}
    try:
        for party in plan.parties:
            if party.role == "replay":
                continue  # it plays a recording: after the training
            out = (bundle / party.name / "logs" / "start.stderr").open("w")
            procs[party.name] = children.spawn(
                [str(bundle / party.name / START)], stdout=out, stderr=subprocess.STDOUT
            )
            if party.role == "router":
                deadline = time.monotonic() + 30
                while not (bundle / "router" / "router.serving.json").exists():
                    assert time.monotonic() < deadline, "the router did not serve"
                    time.sleep(0.1)
                assert check_sites(bundle) == []  # online: the recorder's session opens
        dso_log = bundle / "dso" / "logs" / "dso.jsonl"
        deadline = time.monotonic() + 240
        while not (dso_log.exists() and any(e["event"] == "dso done" for e in read_log(dso_log))):
            assert procs["dso"].poll() in (None, 0), "the DSO failed"
            assert time.monotonic() < deadline, "the DSO did not finish"
            time.sleep(0.5)
        assert procs["dso"].wait(60) == 0  # done: it exits on its own
        with (bundle / "agent-central" / "metrics" / "agent-central.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert {r["episode"] for r in rows} == {"0", "1"}
        assert len(rows) == 2 * len(load_scenario("ieee33").agent_ids)  # a row per load
    finally:
        for p in reversed(procs.values()):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {n: p.wait(30) for n, p in procs.items()}
    assert set(codes.values()) == {0}, codes
    assert (bundle / "recorder" / "bus.mcap").stat().st_size > 0
