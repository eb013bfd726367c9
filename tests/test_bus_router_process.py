"""The router as its own OS process: ``lcdm router`` binds a port of its own and names it in
every client config, a restart binds the same port, a taken port fails the start (instead of
trusting whoever answers on it), a client connects, a clean stop on SIGTERM."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus_schema import children
from deploy.bus import router
from tests.bus_procs import Client

pytestmark = pytest.mark.integration  # OS processes over a real router

AGENTS = ["12", "17", "19", "22", "25"]
EDGES = [("12", "17")]


def _serving(zdir: Path, p: subprocess.Popen, timeout_s: float = 20.0) -> router.Serving:
    """What router process ``p`` wrote once it listened."""
    path = zdir / router.SERVING_FILE
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert p.poll() is None, "router exited early"
        if path.exists():
            serving = router.Serving.model_validate_json(path.read_text())
            if serving.pid == p.pid:
                return serving
        time.sleep(0.05)
    raise TimeoutError(f"no {path} from pid {p.pid} after {timeout_s} s")


def _endpoints(config: Path) -> list[str]:
    cfg = json.loads(config.read_text())
    return cfg["listen"]["endpoints"] + cfg["connect"]["endpoints"]


def test_lcdm_router_binds_a_port_of_its_own_names_it_everywhere_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    argv = ["router", "--scenario", "ieee33", "--run-dir", str(tmp_path)]
    p = children.spawn(
        [sys.executable, "-m", "deploy.cli", *argv], stderr=subprocess.PIPE, text=True
    )
    try:
        zdir = tmp_path / "zenoh"
        serving = _serving(zdir, p)
        assert not serving.listen.endswith(":0")
        expected = {"dso", "recorder", "view", *(f"agent-{a}" for a in AGENTS)}
        configs = {f.name.removesuffix(".json5"): f for f in zdir.glob("*.json5")}
        assert set(configs) == expected | {"router"}
        assert {name: _endpoints(f) for name, f in configs.items()} == {
            name: [serving.listen] for name in configs
        }
        c = Client(zdir / "agent-19.json5")
        assert c.opened()
        assert c.close() == 0
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
        assert p.stderr is not None and f"router listening on {serving.listen}" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_a_restarted_router_binds_the_port_it_had(tmp_path: Path) -> None:
    """What the supervisor relies on: the clients' configs stay right across a restart."""
    first, endpoint = router.start_router_process(AGENTS, EDGES, tmp_path)
    first.kill()
    first.wait()
    zdir = tmp_path / "zenoh"
    again = children.spawn(router.router_argv(zdir / "router.json5"))
    try:
        assert _serving(zdir, again).listen == endpoint
        c = Client(tmp_path / "zenoh" / "dso.json5")
        assert c.opened()
        assert c.close() == 0
    finally:
        again.terminate()
        again.wait(10)


def test_a_taken_port_fails_the_start_and_a_free_given_port_is_served(tmp_path: Path) -> None:
    with socket.socket() as squatter:  # listening: a connection probe would be answered
        squatter.bind((router.LOCALHOST, 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        with pytest.raises(RuntimeError, match="before listening"):
            router.start_router_process(AGENTS, EDGES, tmp_path / "taken", port=port)
    proc, endpoint = router.start_router_process(AGENTS, EDGES, tmp_path / "free", port=port)
    try:
        assert endpoint == f"tcp/{router.LOCALHOST}:{port}"
        c = Client(tmp_path / "free" / "zenoh" / "agent-12.json5")
        assert c.opened()
        assert c.close() == 0
    finally:
        proc.terminate()
        proc.wait(10)
