"""``--transport tls``: mutual TLS on every link, each process known by its certificate.

One router over TLS (the ieee33 roles; its CA held by the test so it can issue the
certificates an attacker would hold) and real client processes (``tests/bus_procs.py``) serve
the module. Every refusal is paired with a positive control: the certificate it differs from
in one thing (issuer, validity, common name) is accepted through the same router.
"""

from __future__ import annotations

import datetime as dt
import json
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus_schema import children, keys
from deploy.bus import acl, router, tls
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from tests.bus_procs import Client

pytestmark = pytest.mark.integration  # OS processes over a real router

RUN = "tls1"
DELIVER_S = 10.0


@dataclass
class TlsRouter:
    zdir: Path
    endpoint: str
    ca: tls.Authority
    stderr: Path

    def refused_because(self, reason: str, timeout_s: float = 10.0) -> bool:
        """The router logged a refused handshake for ``reason`` (waits for the line)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if reason in self.stderr.read_text():
                return True
            time.sleep(0.05)
        return False


@pytest.fixture(scope="module")
def tls_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsRouter]:
    scn = load_scenario("ieee33")
    run_dir = tmp_path_factory.mktemp("tls")
    ca = tls.new_authority()
    files = router.write_router_files(
        run_dir, speakers(scn.agent_ids), scn.edges, RUN, transport="tls", authority=ca
    )
    stderr = run_dir / "router.stderr"
    with stderr.open("w") as err:
        proc = children.spawn(router.router_argv(files.router_config), stderr=err)
    try:
        endpoint = router.wait_until_serving(proc, files, 20.0)
        yield TlsRouter(files.router_config.parent, endpoint, ca, stderr)
    finally:
        proc.terminate()
        assert proc.wait(15) == 0, "the TLS router did not exit cleanly on SIGTERM"


def _client_with(r: TlsRouter, tmp: Path, name: str, key_pem: bytes, cert_pem: bytes) -> Path:
    """A client config like agent-12's, holding another key and certificate."""
    key, cert = tmp / f"{name}.key", tmp / f"{name}.pem"
    key.write_bytes(key_pem)
    cert.write_bytes(cert_pem)
    identity = tls.Identity(key, cert, r.zdir / "tls" / tls.CA_CERT)
    config = tmp / f"{name}.json5"
    config.write_text(json.dumps(router.client_config(name, None, r.endpoint, identity)))
    return config


def _opens(config: Path) -> bool:
    c = Client(config)
    try:
        return c.opened()
    finally:
        c.close()


def test_every_process_holds_its_own_certificate_and_no_password(tls_router: TlsRouter) -> None:
    zdir = tls_router.zdir
    assert tls_router.endpoint.startswith("tls/127.0.0.1:")
    cfg = json.loads((zdir / "router.json5").read_text())
    assert cfg["transport"]["link"]["protocols"] == ["tls"]
    assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
    assert "auth" not in cfg["transport"] and not (zdir / "credentials.txt").exists()
    assert cfg["transport"]["shared_memory"] == {"enabled": False}  # every payload over TLS
    subjects = cfg["access_control"]["subjects"]
    names = ["dso", "recorder", "view", *(f"agent-{a}" for a in load_scenario("ieee33").agent_ids)]
    assert sorted(subjects, key=lambda s: s["id"]) == sorted(
        ({"id": n, "cert_common_names": [n]} for n in names), key=lambda s: s["id"]
    )
    assert stat.S_IMODE((zdir / "tls").stat().st_mode) == 0o700
    for n in names:
        client = json.loads((zdir / f"{n}.json5").read_text())["transport"]
        assert client["shared_memory"] == {"enabled": False}
        link = client["link"]["tls"]
        assert link["enable_mtls"] is True
        identity = tls.Identity(
            Path(link["connect_private_key"]),
            Path(link["connect_certificate"]),
            Path(link["root_ca_certificate"]),
        )
        assert identity.key.name == f"{n}.key"
        assert stat.S_IMODE(identity.key.stat().st_mode) == 0o600
        assert tls.check_identity(identity, n) == []
        assert tls.check_identity(identity, "dso" if n != "dso" else "recorder") != []
    server = tls.Identity(zdir / "tls" / "router.key", zdir / "tls" / "router.pem", identity.root)
    assert tls.check_identity(server, acl.DSO) != []
    assert tls.check_identity(server, router.ROUTER, host="127.0.0.1") == []


def test_a_certificate_from_another_ca_is_refused(tls_router: TlsRouter, tmp_path: Path) -> None:
    good = _client_with(tls_router, tmp_path, "good", *tls.issue(tls_router.ca, "agent-12"))
    assert _opens(good)
    other = tls.new_authority("another CA")
    foreign = _client_with(tls_router, tmp_path, "foreign", *tls.issue(other, "agent-12"))
    assert not _opens(foreign)
    assert tls_router.refused_because("UnknownIssuer")


def test_an_expired_certificate_is_refused(tls_router: TlsRouter, tmp_path: Path) -> None:
    now = dt.datetime.now(dt.UTC)
    month = dt.timedelta(days=30)
    old = tls.issue(tls_router.ca, "agent-12", not_before=now - month, not_after=now - month / 30)
    assert not _opens(_client_with(tls_router, tmp_path, "expired", *old))
    assert tls_router.refused_because("certificate expired")
    fresh = tls.issue(tls_router.ca, "agent-12", not_before=now - month)
    assert _opens(_client_with(tls_router, tmp_path, "fresh", *fresh))


def test_a_client_without_a_certificate_is_refused(tls_router: TlsRouter, tmp_path: Path) -> None:
    root = json.loads((tls_router.zdir / "dso.json5").read_text())
    root["transport"]["link"]["tls"] = {"root_ca_certificate": str(tls_router.zdir / "tls/ca.pem")}
    bare = tmp_path / "bare.json5"
    bare.write_text(json.dumps(root))
    assert not _opens(bare)
    assert tls_router.refused_because("peer sent no certificates")
    assert _opens(tls_router.zdir / "dso.json5")


def test_a_name_the_acl_does_not_know_nor_another_process_speaks_for_an_agent(
    tls_router: TlsRouter, tmp_path: Path
) -> None:
    """A certificate of the right CA for ``mallory`` connects (TLS cannot tell) but may do
    nothing; agent-17's may not put agent-12's bid; agent-12's bid, put after both, arrives."""
    bid = keys.bid_key(RUN, "12")
    mallory_cfg = _client_with(
        tls_router, tmp_path, "mallory", *tls.issue(tls_router.ca, "mallory")
    )
    dso = Client(tls_router.zdir / "dso.json5")
    clients = [dso]
    try:
        assert dso.opened()
        dso.call("sub", key=keys.bid_key(RUN, keys.ANY_AGENT))
        for name, config in [
            ("mallory", mallory_cfg),
            ("agent-17", tls_router.zdir / "agent-17.json5"),
        ]:
            c = Client(config)
            clients.append(c)
            assert c.opened(), name
            sent = c.call("pub", key=bid, payload=f"forged by {name}", wait=1.0)
            # agent-17 is told of the DSO's agent/*/bid (it puts its own bids there), mallory
            # of nothing; either way the router drops the put (ingress denied)
            assert sent["matched"] == (name == "agent-17"), name
            c.call("sub", key=keys.dso_messages(RUN))
            assert c.close() == 0
        honest = Client(tls_router.zdir / "agent-12.json5")
        clients.append(honest)
        assert honest.opened()
        assert honest.call("pub", key=bid, payload="agent-12's bid", wait=DELIVER_S)["matched"]
        arrived = dso.wait_for(lambda e: e.get("event") == "sample", DELIVER_S)
        assert arrived is not None and arrived["payload"] == "agent-12's bid", arrived
        assert [e["payload"] for e in dso.samples()] == ["agent-12's bid"]
    finally:
        for c in clients:
            c.close()


def test_lcdm_router_serves_tls(tmp_path: Path) -> None:
    argv = ["router", "--scenario", "ieee33", "--run-dir", str(tmp_path), "--transport", "tls"]
    p = children.spawn([sys.executable, "-m", "deploy.cli", *argv], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60  # the CLI imports the learners: slow under load
        while not (tmp_path / "zenoh" / router.SERVING_FILE).exists():
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        serving = router.Serving.model_validate_json(
            (tmp_path / "zenoh" / router.SERVING_FILE).read_text()
        )
        assert serving.listen.startswith("tls/127.0.0.1:")
        assert _opens(tmp_path / "zenoh" / "recorder.json5")
    finally:
        p.terminate()
        assert p.wait(15) == 0
