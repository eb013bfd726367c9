"""``lcdm router`` as its own OS process: client configs for every process, the given port,
a client that connects, a clean stop on SIGTERM."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus_schema import children
from deploy import router
from tests.bus_procs import Client

pytestmark = pytest.mark.integration  # OS processes over a real router

AGENTS = ["12", "17", "19", "22", "25"]


def _wait_listening(port: int, p: subprocess.Popen, timeout_s: float = 20.0) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        assert p.poll() is None, "router exited early"
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return time.monotonic() - t0
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listening on {port}")


def test_lcdm_router_writes_configs_serves_the_given_port_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    port = router.free_port()
    argv = ["router", "--scenario", "ieee33", "--port", str(port), "--run-dir", str(tmp_path)]
    p = children.spawn(
        [sys.executable, "-m", "deploy.cli", *argv], stderr=subprocess.PIPE, text=True
    )
    try:
        _wait_listening(port, p)
        zdir = tmp_path / "zenoh"
        expected = {"dso", "recorder", *(f"agent-{a}" for a in AGENTS)}
        assert {f.name.removesuffix(".json5") for f in zdir.glob("*.json5")} == expected | {
            "router"
        }
        c = Client(zdir / "agent-19.json5")
        assert c.opened()
        assert c.close() == 0
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
        assert p.stderr is not None and f"tcp/127.0.0.1:{port}" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
