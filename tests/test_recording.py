"""The MCAP recording (round trip, metadata, cut files, recover, JSON export) and the recorder
process over a real router (everything recorded, SIGTERM, SIGKILL loses about a second)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from bus_schema import (
    SCHEMA_VERSION,
    Bid,
    bid_key,
    children,
    decode,
    encode,
    episode_key,
    everything,
    signal_key,
)
from bus_schema.keys import alive_agent_key
from deploy.recording.format import (
    Recorded,
    RecordingMeta,
    RecordingReader,
    RecordingWriter,
    export_json,
    is_indexed,
    read_recording,
    recover,
)
from tests.runs import SharedRouter

RUN = "rec-1"


def sample_messages(n: int = 300) -> list[Recorded]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        key = bid_key(RUN, str(12 + i % 5)) if i % 7 else signal_key(RUN)
        payload = rng.bytes(int(rng.integers(0, 400)))
        out.append(Recorded(key, "put", 1_700_000_000_000_000_000 + i, 1_699_999_999 + i, payload))
    out.append(
        Recorded(alive_agent_key(RUN, "12"), "liveliness", 1_800_000_000_000_000_000, 5, alive=True)
    )
    out.append(Recorded(episode_key(RUN), "delete", 1_800_000_000_000_000_001, 6))
    return out


def write_all(path: Path, messages: list[Recorded], flush_every: int = 40) -> None:
    with RecordingWriter(path, RecordingMeta(run=RUN, scenario="ieee33", algo="cmacpo")) as w:
        for i, m in enumerate(messages):
            w.write(m)
            if i % flush_every == flush_every - 1:
                w.flush()


def _strip_seq(ms: list[Recorded]) -> list[tuple]:
    return [(m.key, m.kind, m.log_time_ns, m.publish_time_ns, m.payload, m.alive) for m in ms]


def test_round_trip_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = sample_messages()
    write_all(path, messages)
    meta, got = read_recording(path)
    assert _strip_seq(got) == _strip_seq(messages)
    assert (meta.run, meta.scenario, meta.algo, meta.bus_schema_version) == (
        RUN, "ieee33", "cmacpo", str(SCHEMA_VERSION)
    )  # fmt: skip
    assert meta.lcdm_version and abs(int(meta.created_ns) - time.time_ns()) < 60e9
    # per-channel sequence numbers count from 1
    first = {m.key: m.sequence for m in reversed(got)}
    assert set(first.values()) == {1}
    assert is_indexed(path)


def test_the_mcap_library_reads_it_with_one_channel_per_key(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = sample_messages()
    write_all(path, messages)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(messages)
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {m.key for m in messages}
        assert topics[signal_key(RUN)].message_encoding == "msgpack"
        assert topics[alive_agent_key(RUN, "12")].message_encoding == "json"
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert len(summary.chunk_indexes) > 3  # one per flush
        payloads = [m.data for _, _, m in reader.iter_messages(log_time_order=False)]
        assert payloads[: len(messages) - 2] == [m.payload for m in messages[:-2]]
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "lcdm" and meta.metadata["run"] == RUN


def test_a_cut_file_returns_every_complete_chunk_and_recovers(tmp_path: Path) -> None:
    src = tmp_path / "a.mcap"
    messages = sample_messages()
    write_all(src, messages, flush_every=40)
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = []
    for size in range(0, len(data), max(1, len(data) // 200)):
        cut.write_bytes(data[:size])
        reader = RecordingReader(cut)
        got = list(reader)
        assert not reader.complete
        # a prefix of what was written, in whole chunks of 40
        assert _strip_seq(got) == _strip_seq(messages[: len(got)])
        assert len(got) % 40 == 0 or len(got) == len(messages), (size, len(got))
        seen.append(len(got))
    assert seen == sorted(seen) and seen[-1] >= len(messages) - 40
    cut.write_bytes(data[: len(data) * 2 // 3])
    n = len(list(RecordingReader(cut)))
    assert n > 0 and not is_indexed(cut)
    out = tmp_path / "recovered.mcap"
    assert recover(cut, out) == n
    assert is_indexed(out)
    meta, got = read_recording(out)
    assert meta.run == RUN and _strip_seq(got) == _strip_seq(messages[:n])


def test_not_an_mcap_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    path.write_bytes(b"LCDMREC and more bytes than a magic")
    with pytest.raises(McapError, match="not an MCAP file"):
        list(RecordingReader(path))
    with pytest.raises(McapError, match="not an MCAP file"):
        RecordingReader(path).read_meta()


def test_export_json_decodes_every_payload(tmp_path: Path) -> None:
    src, dst = tmp_path / "a.mcap", tmp_path / "a.json.mcap"
    bid = Bid(run=RUN, episode=2, t=5, demand_mw=np.array([0.5, 0.25]))
    with RecordingWriter(src, RecordingMeta(run=RUN)) as w:
        w.write(Recorded(bid_key(RUN, "12"), "put", 10, 10, encode(bid)))
        w.write(Recorded(bid_key(RUN, "17"), "put", 11, 11, b"\xc1 not msgpack"))
        w.write(Recorded(alive_agent_key(RUN, "12"), "liveliness", 12, 12, alive=True))
    assert export_json(src, dst) == 3
    with dst.open("rb") as f:
        reader = make_reader(f)
        got = {
            c.topic: (c.message_encoding, json.loads(m.data)) for _, c, m in reader.iter_messages()
        }
    enc, doc = got[bid_key(RUN, "12")]
    assert enc == "json" and doc["demand_mw"] == [0.5, 0.25] and doc["t"] == 5
    assert "not valid msgpack" in got[bid_key(RUN, "17")][1]["rejected"]
    assert got[alive_agent_key(RUN, "12")] == ("json", {"alive": True})


# ------------------------------------------------------- the recorder over a real router


def _wait_for(pred, timeout_s: float = 15.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        time.sleep(0.05)


def _start_recorder(zdir: Path, out: Path, log: Path) -> subprocess.Popen:
    return children.spawn(
        [
            sys.executable, "-m", "deploy.recording.recorder",
            "--zenoh-config", str(zdir / "recorder.json5"),
            "--run", RUN, "--out", str(out), "--log", str(log), "--scenario", "ieee33",
        ],
        stderr=subprocess.DEVNULL,
    )  # fmt: skip


def _logged(log: Path, event: str) -> bool:
    return log.exists() and any(
        json.loads(x)["event"] == event for x in log.read_text().split("\n") if x
    )


@pytest.fixture
def router(bus_router: SharedRouter) -> Path:
    """The clients' configs of the session's router (conftest.py)."""
    return bus_router.zenoh


@pytest.mark.integration
def test_recorder_records_everything_and_closes_on_sigterm(tmp_path: Path, router: Path) -> None:
    from bus_schema.session import (
        declare_publisher,
        declare_token,
        open_session,
        wait_for_subscriber,
    )

    out, log = tmp_path / "run.mcap", tmp_path / "recorder.log"
    recorder = _start_recorder(router, out, log)
    sessions = []
    try:
        _wait_for(lambda: _logged(log, "recording"))
        dso, agent = open_session(router / "dso.json5"), open_session(router / "agent-12.json5")
        sessions += [dso, agent]
        bid = Bid(run=RUN, episode=0, t=3, demand_mw=np.array([0.5, 0.25]))
        pub_bid = declare_publisher(agent, bid_key(RUN, "12"))
        pub_ep = declare_publisher(dso, episode_key(RUN))
        assert wait_for_subscriber(pub_bid, 10.0) and wait_for_subscriber(pub_ep, 10.0)
        pub_bid.put(encode(bid))
        pub_ep.put(b"\xc1 not msgpack")  # recorded as is: decoding is the reader's business
        token = declare_token(agent, alive_agent_key(RUN, "12"))
        _wait_for(lambda: len(list(RecordingReader(out))) >= 3)  # flushed within a second
        token.undeclare()
        _wait_for(lambda: len(list(RecordingReader(out))) >= 4)
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(timeout=15) == 0
    finally:
        for s in sessions:
            s.close()
        if recorder.poll() is None:
            recorder.kill()

    assert is_indexed(out)
    meta, got = read_recording(out)
    assert meta.run == RUN and meta.scenario == "ieee33" and meta.subscribed == everything(RUN)
    by_key = {m.key: m for m in got if m.kind == "put"}
    rec_bid = by_key[bid_key(RUN, "12")]
    assert decode(rec_bid.key, rec_bid.payload) == bid
    assert rec_bid.publish_time_ns <= rec_bid.log_time_ns  # the Zenoh timestamp, when set
    assert by_key[episode_key(RUN)].payload == b"\xc1 not msgpack"
    alive = [m.alive for m in got if m.key == alive_agent_key(RUN, "12")]
    assert alive == [True, False]
    times = [m.log_time_ns for m in got]
    assert times == sorted(times)
    closed = [json.loads(line) for line in log.read_text().splitlines()][-1]
    assert closed["event"] == "recorder closed" and closed["records"] == 4


@pytest.mark.integration
def test_sigkill_loses_at_most_about_a_second_and_a_restart_continues(
    tmp_path: Path, router: Path
) -> None:
    """A publisher sends a numbered message every 10 ms; the recorder is SIGKILLed mid-stream.
    What the file holds is compared with what had been sent by the moment of the kill."""
    from bus_schema.session import declare_publisher, open_session, wait_for_subscriber

    out, log = tmp_path / "run.mcap", tmp_path / "recorder.log"
    recorder = _start_recorder(router, out, log)
    period = 0.01
    sent: list[float] = []  # send time of message i
    stop = threading.Event()
    with open_session(router / "dso.json5") as dso:
        pub = declare_publisher(dso, signal_key(RUN))
        try:
            _wait_for(lambda: _logged(log, "recording"))
            assert wait_for_subscriber(pub, 10.0)

            def send() -> None:
                i = 0
                while not stop.is_set():
                    pub.put(i.to_bytes(8, "little"))
                    sent.append(time.monotonic())
                    i += 1
                    time.sleep(period)

            sender = threading.Thread(target=send)
            sender.start()
            time.sleep(3.5)
            recorder.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            recorder.wait(timeout=10)
            stop.set()
            sender.join()
        finally:
            stop.set()
            if recorder.poll() is None:
                recorder.kill()
        reader = RecordingReader(out)
        got = [int.from_bytes(m.payload, "little") for m in reader]
        assert not reader.complete and not is_indexed(out)
        assert got == list(range(len(got)))  # a prefix, in order
        n_sent = sum(1 for t in sent if t < killed_at)
        lost_s = sent[n_sent - 1] - sent[len(got) - 1] if len(got) < n_sent else 0.0
        print(f"SIGKILL: {n_sent} sent, {len(got)} in the file, {lost_s:.3f} s of traffic lost")
        assert len(got) > 100
        assert lost_s <= 1.5  # flushed once a second (+ scheduling under load)

        # a restarted recorder keeps what the killed one saved and goes on recording
        recorder = _start_recorder(router, out, log)
        try:
            _wait_for(
                lambda: sum(1 for x in log.read_text().split("\n") if '"recording"' in x) == 2
            )
            assert wait_for_subscriber(pub, 10.0)
            time.sleep(0.5)
            pub.put(b"after restart")
            _wait_for(lambda: any(m.payload == b"after restart" for m in RecordingReader(out)))
            recorder.send_signal(signal.SIGTERM)
            assert recorder.wait(timeout=15) == 0
        finally:
            if recorder.poll() is None:
                recorder.kill()
    _, after = read_recording(out)
    assert [int.from_bytes(m.payload, "little") for m in after[: len(got)]] == got
    assert after[-1].payload == b"after restart" and is_indexed(out)
    assert not os.path.exists(f"{out}.prev")
