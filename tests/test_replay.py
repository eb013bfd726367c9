"""``lcdm replay`` over a real router: order, bytes and timing of what a live subscriber gets,
``--max``, ``--keys``, ``--run`` with a router of its own, and the replay's ACL role."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus_schema import (
    ANY_RUN,
    Bid,
    bid_key,
    children,
    decode,
    encode,
    episode_key,
    everything,
    signal_key,
)
from bus_schema.session import declare_publisher, declare_subscriber, open_session
from deploy.recording.format import Recorded, RecordingMeta, RecordingWriter
from tests.bus_procs import Listener
from tests.runs import REPLAY_RUN, SharedRouter

pytestmark = pytest.mark.integration

RUN = REPLAY_RUN  # "rp-1": the shared router's replay role may publish under it only
AGENTS = ["12", "17"]


def _recording(path: Path, n: int = 30) -> list[Recorded]:
    """Bids, signals and a malformed payload with irregular gaps of 100-300 ms."""
    rng = np.random.default_rng(1)
    t = 1_800_000_000_000_000_000
    out = []
    for i in range(n):
        t += int(rng.uniform(0.1, 0.3) * 1e9)
        if i == 7:
            key, payload = episode_key(RUN), b"\xc1 not msgpack"
        elif i % 3:
            key = bid_key(RUN, AGENTS[i % 2])
            bid = Bid(run=RUN, episode=0, t=i % 24, demand_mw=rng.uniform(0, 1, 4))
            payload = encode(bid)
        else:
            key, payload = signal_key(RUN), rng.bytes(64)
        out.append(Recorded(key, "put", t, t, payload))
    with RecordingWriter(path, RecordingMeta(run=RUN, scenario="ieee33")) as w:
        for m in out:
            w.write(m)
    return out


def _replay(*args: str) -> subprocess.Popen:
    return children.spawn(
        [sys.executable, "-m", "deploy.cli", "replay", *args],
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture
def router(bus_router: SharedRouter) -> SharedRouter:
    """The session's router (conftest.py): its ACL has every run and a replay role for RUN
    only."""
    return bus_router


def test_replay_keeps_order_bytes_and_timing_and_max_keeps_order(
    tmp_path: Path, router: SharedRouter
) -> None:
    rec = tmp_path / "a.mcap"
    messages = _recording(rec)
    listener = Listener(router.zenoh / "recorder.json5", everything(ANY_RUN))
    try:
        p = _replay(str(rec), "--connect", router.endpoint, "--run-dir", str(router.run_dir))
        got = listener.wait(len(messages), 30)
        assert p.wait(timeout=30) == 0, p.stderr.read()
        assert [(k, b) for k, b, _ in got] == [(m.key, m.payload) for m in messages]
        # on schedule: each message within 100 ms of its recorded offset from the first (no
        # drift), the typical gap within 10% (a message scheduled late on a loaded machine
        # makes one gap long and the next short: the schedule, not the gaps, is absolute)
        recorded = (np.array([m.log_time_ns for m in messages]) - messages[0].log_time_ns) / 1e9
        arrived = np.array([t for _, _, t in got]) - got[0][2]
        off = float(np.max(np.abs(arrived - recorded)))
        gap = float(np.median(np.abs(np.diff(arrived) - np.diff(recorded)) / np.diff(recorded)))
        print(f"--rate 1: worst offset error {1000 * off:.0f} ms, median gap error {gap:.1%}")
        assert off <= 0.1 and gap <= 0.1

        listener.got.clear()
        started = time.monotonic()
        p = _replay(
            str(rec), "--connect", router.endpoint, "--run-dir", str(router.run_dir), "--max"
        )
        got = listener.wait(len(messages), 30)
        assert p.wait(timeout=30) == 0, p.stderr.read()
        assert [(k, b) for k, b, _ in got] == [(m.key, m.payload) for m in messages]
        span = got[-1][2] - got[0][2]
        assert span < 0.5 * (messages[-1].log_time_ns - messages[0].log_time_ns) / 1e9
        assert time.monotonic() - started < 20
    finally:
        listener.close()


def test_the_replay_role_may_publish_only_under_its_run(router: SharedRouter) -> None:
    listener = Listener(router.zenoh / "recorder.json5", everything(ANY_RUN))
    try:
        with open_session(router.zenoh / "replay.json5") as s:
            mine, other = (
                declare_publisher(s, signal_key(RUN)),
                declare_publisher(s, signal_key("x")),
            )
            time.sleep(1.0)
            other.put(b"denied")
            mine.put(b"allowed")
            got = listener.wait(1, 10)
        assert [(k, b) for k, b, _ in got] == [(signal_key(RUN), b"allowed")]
    finally:
        listener.close()


@pytest.mark.parametrize("transport", ["tcp", "tls"])
def test_replay_under_another_run_through_its_own_router(tmp_path: Path, transport: str) -> None:
    """--run NEW --keys 'agent/*/bid' with a router of its own (over tcp, or mutual TLS with
    a certificate per process): a subscriber that joins with the configs it writes gets only
    the bids, under NEW, each still a valid Bid of run NEW."""
    rec = tmp_path / "a.mcap"
    messages = _recording(rec)
    run_dir = tmp_path / "own"
    p = _replay(
        str(rec), "--run", "rp-new", "--keys", "agent/*/bid", "--max",
        "--run-dir", str(run_dir), "--wait", "30", "--transport", transport,
    )  # fmt: skip
    line = p.stderr.readline()  # the router is up once it says so
    assert f"router listening on {transport}/" in line, line
    config = run_dir / "zenoh" / "recorder.json5"
    with open_session(config) as s:
        sub = declare_subscriber(s, everything("rp-new"))
        bids = [m for m in messages if "/bid" in m.key]
        got = []
        while len(got) < len(bids):
            sample = sub.recv()
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
        assert p.wait(timeout=30) == 0, p.stderr.read()
    assert [k for k, _ in got] == [m.key.replace(RUN, "rp-new") for m in bids]
    for (key, payload), m in zip(got, bids, strict=True):
        old = decode(m.key, m.payload)
        assert decode(key, payload) == old.model_copy(update={"run": "rp-new"})
