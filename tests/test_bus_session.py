"""bus_schema.session over a real router: large and bursty traffic arrives, SIGTERM closes.

Separate OS processes (``tests/bus_procs.py``); the router runs the ieee33 roles' ACL.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bus_schema import children, keys
from tests.bus_procs import Client, digest
from tests.runs import SharedRouter

pytestmark = pytest.mark.integration  # OS processes over a real router

RUN = "s1"


@pytest.fixture(scope="module")
def zdir(bus_router: SharedRouter) -> Path:
    """The clients' configs of the session's router (conftest.py)."""
    return bus_router.zenoh


def test_large_critic_and_a_burst_of_large_bids_arrive_complete_and_in_order(zdir: Path) -> None:
    a12, a17, dso = (Client(zdir / f"{p}.json5") for p in ("agent-12", "agent-17", "dso"))
    try:
        assert a12.opened() and a17.opened() and dso.opened()
        a17.call("sub", key=keys.critic_key(RUN, "12"), ring=4)
        dso.call("sub", key=keys.bid_key(RUN, "12"))
        chunk = "0123456789abcdef"
        big = 4 * 2**20 // len(chunk)  # a 4 MiB critic, fragmented by zenoh
        ack = a12.call("pub", key=keys.critic_key(RUN, "12"), payload=chunk, repeat=big, wait=10)
        assert ack["matched"]
        assert a17.wait_for(lambda e: e.get("payload") == digest(chunk.encode() * big), 30)
        n = 100  # 100 bids of 1 MiB back to back: DROP loses about a third, BLOCK none
        ack = a12.call(
            "pub", key=keys.bid_key(RUN, "12"), payload=chunk, repeat=2**16, count=n, wait=10
        )
        assert ack["matched"]
        expected = [digest(chunk.encode() * 2**16 + f"#{i}".encode()) for i in range(n)]
        assert dso.wait_for(lambda e: e.get("payload") == expected[-1], 30)
        assert [e["payload"] for e in dso.samples(sub=keys.bid_key(RUN, "12"))] == expected
    finally:
        assert [c.close() for c in (a12, a17, dso)] == [0, 0, 0]


@pytest.mark.parametrize("ring", [None, 4], ids=["fifo", "ring"])
def test_sigterm_while_blocked_in_recv_runs_finally_and_exits_0(
    zdir: Path, ring: int | None
) -> None:
    code = textwrap.dedent(f"""
        from bus_schema import session as bus
        with bus.Bus({str(zdir / "agent-12.json5")!r}) as b:
            sub = bus.declare_subscriber(b.session, {keys.signal_key(RUN)!r}, {ring})
            print("blocked", flush=True)
            try:
                sub.recv()
            finally:
                print("finally", flush=True)
    """)
    p = children.spawn([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "blocked"
        time.sleep(0.2)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
        assert time.monotonic() - t0 < 5.0
        assert p.stdout.read().strip() == "finally"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
