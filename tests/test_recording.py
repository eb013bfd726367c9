"""The recording format (round trip, torn tails, CRC damage, bad headers, append) and the
recorder process over a real router."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus_schema import Bid, bid_key, decode, encode, episode_key, everything, signal_key
from bus_schema.keys import alive_agent_key
from deploy.recording import (
    FORMAT_VERSION,
    MAGIC,
    Record,
    RecordingFormatError,
    RecordingReader,
    RecordingWriter,
    encode_record,
    read_recording,
)

RUN = "rec-1"


def sample_records(n: int = 6) -> list[Record]:
    return [
        Record(
            time_ns=1_700_000_000_000_000_000 + i,
            key=bid_key(RUN, str(12 + i)),
            kind="delete" if i % 3 == 2 else "put",
            encoding="zenoh/bytes" if i % 2 else "",
            attachment=b"att" * (i % 2),
            payload=bytes(range(i * 7 % 256)) * (i + 1),
        )
        for i in range(n)
    ]


def write_all(path: Path, records: list[Record], metadata: dict | None = None) -> list[int]:
    """Write ``records``; return the offset where each frame starts (plus the end offset)."""
    with RecordingWriter(path, RUN, metadata or {"scenario": "ieee33"}) as w:
        offsets = []
        for r in records:
            offsets.append(path.stat().st_size)
            w.write(r.key, r.payload, r.kind, r.encoding, r.attachment, r.time_ns)
        offsets.append(path.stat().st_size)
    return offsets


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    records = sample_records()
    write_all(path, records, {"scenario": "ieee33", "n_envs": 4})
    rec = read_recording(path)
    assert rec.records == records
    assert (rec.skipped_bytes, rec.bad_crc, rec.tail_bytes) == (0, 0, 0)
    assert rec.header.run == RUN and rec.header.format_version == FORMAT_VERSION
    assert rec.header.metadata == {"scenario": "ieee33", "n_envs": 4}
    assert abs(rec.header.created_ns - time.time_ns()) < 60e9


def test_writer_frames_match_encode_record(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    records = sample_records(3)
    offsets = write_all(path, records)
    data = path.read_bytes()
    for r, a, b in zip(records, offsets, offsets[1:], strict=False):
        assert data[a:b] == encode_record(r)


def test_empty_recording_has_a_header_and_no_records(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    with RecordingWriter(path, RUN):
        pass
    rec = read_recording(path)
    assert rec.records == [] and rec.skipped_bytes == 0 and rec.header.metadata == {}


def test_truncated_tail_at_every_offset_is_skipped(tmp_path: Path) -> None:
    src = tmp_path / "a.rec"
    records = sample_records()
    offsets = write_all(src, records)
    data = src.read_bytes()
    last_start, end = offsets[-2], offsets[-1]
    cut_path = tmp_path / "cut.rec"
    for cut in range(last_start, end):
        cut_path.write_bytes(data[:cut])
        rec = read_recording(cut_path)
        assert rec.records == records[:-1], cut
        assert rec.tail_bytes == cut - last_start
        assert rec.skipped_bytes == cut - last_start
        assert rec.bad_crc == 0


@pytest.mark.parametrize("which", [1, 3])
def test_corrupted_byte_is_detected_and_the_reader_resyncs(tmp_path: Path, which: int) -> None:
    src = tmp_path / "a.rec"
    records = sample_records()
    offsets = write_all(src, records)
    data = src.read_bytes()
    bad = tmp_path / "bad.rec"
    start, stop = offsets[which], offsets[which + 1]
    for i in range(start, stop):
        damaged = bytearray(data)
        damaged[i] ^= 0x40
        bad.write_bytes(bytes(damaged))
        rec = read_recording(bad)
        assert rec.records == records[:which] + records[which + 1 :], i
        assert rec.bad_crc == 1
        assert rec.skipped_bytes == stop - start
        assert rec.tail_bytes == 0


def test_corrupted_last_record_counts_as_bad_crc(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    records = sample_records()
    write_all(path, records)
    damaged = bytearray(path.read_bytes())
    damaged[-1] ^= 0xFF  # the last record's CRC
    path.write_bytes(bytes(damaged))
    rec = read_recording(path)
    assert rec.records == records[:-1]
    assert (rec.bad_crc, rec.tail_bytes) == (1, 0)


def test_wrong_magic_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    write_all(path, sample_records(1))
    path.write_bytes(b"NOTAREC" + path.read_bytes()[len(MAGIC) :])
    with pytest.raises(RecordingFormatError, match="not an lcdm recording.*magic"):
        read_recording(path)


def test_unknown_format_version_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    write_all(path, sample_records(1))
    data = bytearray(path.read_bytes())
    struct.pack_into("<H", data, len(MAGIC), FORMAT_VERSION + 1)
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingFormatError, match=f"version {FORMAT_VERSION + 1}"):
        read_recording(path)


def test_damaged_header_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    write_all(path, sample_records(1))
    data = bytearray(path.read_bytes())
    data[len(MAGIC) + 8] ^= 0x01  # a byte of the header JSON
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingFormatError, match="header CRC"):
        read_recording(path)
    path.write_bytes(b"")
    with pytest.raises(RecordingFormatError, match="not an lcdm recording"):
        read_recording(path)


def test_append_cuts_the_torn_tail_and_continues(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    records = sample_records()
    offsets = write_all(path, records)
    path.write_bytes(path.read_bytes()[: offsets[-1] - 3])
    with RecordingWriter(path, RUN, append=True) as w:
        w.write(signal_key(RUN), b"after restart", time_ns=5)
    rec = read_recording(path)
    assert rec.records[:-1] == records[:-1]
    assert rec.records[-1].payload == b"after restart"
    assert (rec.skipped_bytes, rec.bad_crc) == (0, 0)
    assert rec.header.metadata == {"scenario": "ieee33"}  # the original header is kept


def test_append_refuses_another_run_and_create_refuses_to_clobber(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    write_all(path, sample_records(1))
    with pytest.raises(ValueError, match="rec-1"):
        RecordingWriter(path, "other-run", append=True)
    with pytest.raises(FileExistsError):
        RecordingWriter(path, RUN)


def test_reader_streams_and_writer_rejects_bad_records(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    records = sample_records()
    write_all(path, records)
    reader = RecordingReader(path)
    assert next(iter(reader)) == records[0]
    with RecordingWriter(tmp_path / "b.rec", RUN) as w, pytest.raises(ValueError):
        w.write("k", b"", kind="patch")  # type: ignore[arg-type]


# ------------------------------------------------------- the recorder over a real router


def _wait_for(pred, timeout_s: float = 15.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        time.sleep(0.05)


@pytest.mark.integration
def test_recorder_process_records_everything_and_closes_on_sigterm(tmp_path: Path) -> None:
    from bus_schema.session import (
        declare_publisher,
        declare_token,
        open_session,
        wait_for_subscriber,
    )
    from deploy.router import start_router_process

    router, _ = start_router_process(["12", "17"], [("12", "17")], tmp_path, run=RUN)
    zdir = tmp_path / "zenoh"
    out, log = tmp_path / "run.rec", tmp_path / "recorder.log"
    recorder = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.recorder",
            "--zenoh-config",
            str(zdir / "recorder.json5"),
            "--run",
            RUN,
            "--out",
            str(out),
            "--log",
            str(log),
        ],
        stderr=subprocess.DEVNULL,
    )
    sessions = []
    try:
        _wait_for(lambda: log.exists() and '"recording"' in log.read_text())
        dso = open_session(zdir / "dso.json5")
        agent = open_session(zdir / "agent-12.json5")
        sessions += [dso, agent]
        bid = Bid(run=RUN, episode=0, t=3, demand_mw=np.array([0.5, 0.25]))
        pub_bid = declare_publisher(agent, bid_key(RUN, "12"))
        pub_ep = declare_publisher(dso, episode_key(RUN))
        assert wait_for_subscriber(pub_bid, 10.0) and wait_for_subscriber(pub_ep, 10.0)
        pub_bid.put(encode(bid), attachment=b"seq=1")
        pub_ep.put(b"\xc1 not msgpack")  # recorded as is: decoding is the reader's business
        token = declare_token(agent, alive_agent_key(RUN, "12"))

        def has(n: int) -> bool:
            return out.exists() and len(read_recording(out).records) >= n

        _wait_for(lambda: has(3))
        token.undeclare()
        _wait_for(lambda: has(4))
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(timeout=15) == 0
    finally:
        for s in sessions:
            s.close()
        if recorder.poll() is None:
            recorder.kill()
        router.terminate()
        router.wait(timeout=15)

    rec = read_recording(out)
    assert (rec.skipped_bytes, rec.bad_crc) == (0, 0)
    assert rec.header.run == RUN and rec.header.metadata["subscribed"] == everything(RUN)
    by_key = {(r.key, r.kind): r for r in rec.records}
    got = by_key[(bid_key(RUN, "12"), "put")]
    assert decode(got.key, got.payload) == bid and got.attachment == b"seq=1"
    assert by_key[(episode_key(RUN), "put")].payload == b"\xc1 not msgpack"
    alive = alive_agent_key(RUN, "12")
    assert [r.kind for r in rec.records if r.key == alive] == ["put", "delete"]
    times = [r.time_ns for r in rec.records]
    assert times == sorted(times)
    closed = [json.loads(line) for line in log.read_text().splitlines()][-1]
    assert closed["event"] == "recorder closed" and closed["records"] == 4
