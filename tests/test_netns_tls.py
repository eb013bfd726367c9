"""``lcdm up --hosts netns --transport tls``: each process in its own namespace, every link
mutual TLS to the router's bridge address, and a capture on the bridge that shows no bid or
critic payload crossing in clear, while the same training over ``--transport tcp`` shows them
in clear (so the check can fail). One deployment per transport (E = 1, 2 episodes, same
seed, recorded, 30% of bids and signals duplicated) serves the module; both train the same to
the bit. The TLS recording is then replayed over TLS: through a TLS router (``lcdm replay
--connect tls/...``) to a live subscriber, and into a fresh DSO (``--into dso --transport
tls``). Needs root and ``ip netns``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus_schema import ANY_RUN, children, everything
from deploy.bus.netns import PORT, leftover, unavailable
from deploy.bus.router import start_router_process
from deploy.experiments.replay_dso import ReplayDiff
from deploy.recording.format import Recorded, read_recording
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers
from tests import capture
from tests.bus_procs import Listener
from tests.runs import lcdm, up_argv

pytestmark = [
    pytest.mark.integration,
    pytest.mark.timeout(900),
    pytest.mark.skipif(unavailable() is not None, reason=str(unavailable())),
    pytest.mark.xdist_group("netns"),  # one netns run at a time (conftest.py)
]

EPISODES = 2
DUPLICATES = """seed = 2
[[fault]]
kind = "duplicate"
keys = ["agent/*/bid", "dso/signal"]
probability = 0.3
"""
"""A fault plan that cannot change what is learned: fault plans work over TLS as over tcp."""
AGENTS = ["12", "17", "19", "22", "25"]  # ieee33's
CAPTURE = Path(capture.__file__)


@dataclass
class Captured:
    run_dir: Path
    recording: Path
    wire: bytes  # every TCP payload to or from the router's port, joined by a separator
    segments: int

    def samples(self, family: str) -> list[Recorded]:
        return [s for s in read_recording(self.recording)[1] if s.key.endswith(f"/{family}")]


def _train_captured(tmp: Path, transport: str) -> Captured:
    """``lcdm up`` across namespaces over ``transport``, recorded, with a capture on the
    router's bridge from the moment it exists to the end of the run."""
    recording = tmp / "bus.mcap"
    argv = up_argv(
        tmp, "run", EPISODES, DUPLICATES,
        extra=["--hosts", "netns", "--transport", transport, "--record", str(recording)],
    )  # fmt: skip
    run_dir = tmp / "run"
    up = children.spawn(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wire_file = tmp / "bridge.frames"
    sniffer, last = None, ""
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "run.json").exists():
            assert up.poll() is None and time.monotonic() < deadline, "lcdm up did not start"
            time.sleep(0.02)
        run = json.loads((run_dir / "run.json").read_text())["run"]
        hub = Path("/var/run/netns") / f"lcdm-{run}-router"
        while not hub.exists():
            assert up.poll() is None and time.monotonic() < deadline, "no router namespace"
            time.sleep(0.01)
        sniffer = children.spawn(
            ["ip", "netns", "exec", hub.name, sys.executable, str(CAPTURE), "br0", str(wire_file)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert sniffer.stdout is not None and sniffer.stdout.readline() == "capturing\n"
        _, err = up.communicate(timeout=600)
        assert up.returncode == 0, err[-4000:]
    finally:
        if up.poll() is None:
            up.kill()
        if sniffer is not None:
            sniffer.terminate()
            sniffer.wait(10)  # its few lines fit the pipes; read through the buffered readline's
            last, why = sniffer.stdout.read(), sniffer.stderr.read()  # type: ignore[union-attr]
    assert last == "dropped 0\n", f"the capture missed frames: {last!r} {why[-2000:]!r}"
    assert leftover(run) == [], "namespaces left behind"
    payloads = capture.tcp_payloads(wire_file, PORT)
    return Captured(run_dir, recording, b"\0|\0".join(payloads), len(payloads))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Captured]]:
    """Both deployments, built once for the module (one fixture: its tests share one xdist
    group, conftest.py, so neither is built twice)."""
    yield {t: _train_captured(tmp_path_factory.mktemp(f"netns-{t}"), t) for t in ("tls", "tcp")}


def _in_clear(c: Captured, payload: bytes, window: int = 48) -> bool:
    """Whether some ``window`` bytes of ``payload`` (every 1 KiB) cross the wire as they are."""
    starts = range(0, max(1, len(payload) - window + 1), 1024)
    return any(payload[i : i + window] in c.wire for i in starts)


def _seen(c: Captured) -> tuple[int, int, int, int]:
    bids, critics = c.samples("bid"), c.samples("critic")
    assert len(bids) >= EPISODES * 24 * len(AGENTS) and len(critics) >= EPISODES * len(AGENTS)
    return (
        sum(_in_clear(c, s.payload) for s in bids),
        len(bids),
        sum(_in_clear(c, s.payload) for s in critics),
        len(critics),
    )


def test_over_tls_no_bid_or_critic_crosses_the_bridge_in_clear(runs: dict[str, Captured]) -> None:
    over_tls = runs["tls"]
    info = json.loads((over_tls.run_dir / "deployment.json").read_text())
    assert info["router"]["endpoint"] == f"tls/{info['router']['address']}:{PORT}"
    recorded = sum(len(s.payload) for s in read_recording(over_tls.recording)[1])
    assert len(over_tls.wire) > recorded, "the capture did not see the run's traffic"
    bids_clear, n_bids, critics_clear, n_critics = _seen(over_tls)
    assert (bids_clear, critics_clear) == (0, 0), (bids_clear, n_bids, critics_clear, n_critics)
    assert b"/bid" not in over_tls.wire and b"/critic" not in over_tls.wire  # nor their keys
    print(
        f"\nnetns over TLS: {over_tls.segments} segments, {len(over_tls.wire)} B on the bridge; "
        f"in clear 0 of {n_bids} bids, 0 of {n_critics} critics"
    )


def test_over_tcp_the_same_capture_finds_them_in_clear(runs: dict[str, Captured]) -> None:
    over_tcp = runs["tcp"]
    bids_clear, n_bids, critics_clear, n_critics = _seen(over_tcp)
    assert bids_clear >= 0.9 * n_bids and critics_clear == n_critics, (
        bids_clear, n_bids, critics_clear, n_critics,
    )  # fmt: skip
    print(
        f"\nnetns over tcp: {over_tcp.segments} segments on the bridge; in clear "
        f"{bids_clear} of {n_bids} bids, {critics_clear} of {n_critics} critics"
    )


def test_tls_trains_the_same_under_a_fault_plan_and_its_recording_verifies_and_audits(
    runs: dict[str, Captured],
) -> None:
    over_tls, over_tcp = runs["tls"], runs["tcp"]
    for c in (over_tls, over_tcp):
        injected = json.loads((c.run_dir / "faults.json").read_text())["by_kind"]
        assert injected.get("duplicate", 0) > 0, injected
    for process in (f"agent-{a}" for a in AGENTS):
        rows = [
            (c.run_dir / "metrics" / f"{process}.csv").read_text().splitlines()
            for c in (over_tls, over_tcp)
        ]
        assert len(rows[0]) == EPISODES + 1
        # episode .. loss_c: the learning itself (as test_deployment's reproducibility test)
        assert [r.split(",")[:12] for r in rows[0]] == [r.split(",")[:12] for r in rows[1]]
    scenario = over_tls.run_dir.parent / "ieee33.toml"
    verified = lcdm("verify", str(over_tls.recording), "--scenario", str(scenario))
    assert verified.returncode == 0, verified.stdout + verified.stderr
    audited = lcdm("audit", str(over_tls.recording), "--run-dir", str(over_tls.run_dir))
    assert audited.returncode == 0, audited.stdout + audited.stderr


def test_a_tls_recording_replays_through_a_tls_router(
    runs: dict[str, Captured], tmp_path: Path
) -> None:
    """``lcdm replay --connect tls/...`` with the replay's certificate: a subscriber holding
    the recorder's certificate gets every recorded put, in order, under the new run id and
    otherwise byte for byte (the new id has the old one's length, so the payload's run field
    is all that changes)."""
    meta, recorded = read_recording(runs["tls"].recording)
    new = f"x{meta.run[1:]}"
    scn = load_scenario("ieee33")
    router, endpoint = start_router_process(
        scn.agent_ids, scn.edges, tmp_path, speakers=speakers(scn.agent_ids), run=ANY_RUN,
        replay_run=new, transport="tls",
    )  # fmt: skip
    try:
        assert endpoint.startswith("tls/127.0.0.1:")
        listener = Listener(tmp_path / "zenoh" / "recorder.json5", everything(new))
        try:
            argv = [str(runs["tls"].recording), "--run", new, "--max", "--connect", endpoint,
                    "--run-dir", str(tmp_path)]  # fmt: skip
            wrong = lcdm("replay", *argv[:-4], "--connect", f"tcp/{endpoint[4:]}", *argv[-2:])
            assert wrong.returncode == 2 and "is a tls client config" in wrong.stderr
            puts = [m for m in recorded if m.kind == "put"]
            done = lcdm("replay", *argv, timeout=120)
            assert done.returncode == 0, done.stderr[-3000:]
            got = listener.wait(len(puts), 30)
        finally:
            listener.close()
    finally:
        router.terminate()
        assert router.wait(15) == 0
    old = f"lcdm/{meta.run}/"
    assert [k for k, _, _ in got] == [m.key.replace(old, f"lcdm/{new}/") for m in puts]
    run_bytes = (meta.run.encode(), new.encode())
    assert [b for _, b, _ in got] == [m.payload.replace(*run_bytes) for m in puts]
    size = sum(len(m.payload) for m in puts)
    print(f"\nreplayed through a TLS router: {len(puts)} puts, {size} B, in order, exact")


def test_a_tls_recording_replays_into_a_fresh_dso_over_tls(
    runs: dict[str, Captured], tmp_path: Path
) -> None:
    """``lcdm replay --into dso --transport tls``: the replay and the fresh DSO each with a
    certificate of the replay's own CA, the ACL by common names; every recorded hour clears
    again exactly as recorded."""
    rp = tmp_path / "rp"
    out = lcdm("replay", str(runs["tls"].recording), "--into", "dso", "--transport", "tls",
               "--max", "--run-dir", str(rp), timeout=240)  # fmt: skip
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    diff = ReplayDiff.model_validate_json((rp / "replay_diff.json").read_text())
    assert diff.zero and diff.dso_exit == 0 and len(diff.hours) == EPISODES * 24
    router = json.loads((rp / "zenoh" / "router.json5").read_text())
    assert router["transport"]["link"]["protocols"] == ["tls"]
    assert {"id": "replay", "cert_common_names": ["replay"]} in router["access_control"]["subjects"]
    print(f"\nreplayed over TLS into a fresh DSO: {len(diff.hours)} hours, {diff.wall_s} s")
