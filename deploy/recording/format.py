"""The recording format: bus traffic of one run in an MCAP file.

MCAP is the field's container for recorded pub/sub traffic (ROS 2 bags; Foxglove, Lichtblick
and the ``mcap`` CLI open it). One recording holds:

- a metadata record ``lcdm`` (:class:`RecordingMeta`: run id, scenario, algorithm, seed, bus
  schema version, lcdm version, who recorded it);
- one channel per key expression, message encoding ``msgpack``, carrying the exact payload
  bytes that crossed the bus, valid or not (the recording is evidence: decoding is the
  reader's business). Log time is the receive time, publish time the Zenoh timestamp of the
  sample when it has one (else the receive time), sequence a per-channel counter;
- liveliness tokens on channels of their key with message encoding ``json`` and channel
  metadata ``sample=liveliness``: ``{"alive": true}`` when the token appears, ``false`` when it
  goes; a DELETE sample on a data key goes to a channel with metadata ``sample=delete``;
- zstd-compressed chunks. The writer's ``flush`` closes the chunk in progress, so a process
  that flushes once a second and is then killed leaves every flushed chunk readable.

``iter_recording`` reads a complete (indexed) file or one cut mid-write, returning every
complete chunk; ``recover`` rewrites a cut file into an indexed one; ``export_json`` writes
the same recording with every payload decoded to JSON, for plotting in Foxglove/Lichtblick.
See docs/design.md#recording-and-replay.
"""

from __future__ import annotations

import io
import json
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import IO, Literal

import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel, ConfigDict, Field

from bus_schema import SCHEMA_VERSION, SchemaError, decode, keys

META_NAME = "lcdm"
"""Name of the metadata record that holds :class:`RecordingMeta`."""
PROFILE = "lcdm"
MSGPACK, JSON = "msgpack", "json"
CHUNK_BYTES = 1 << 20
"""Largest uncompressed chunk (1 MiB); the recorder's flush once a second closes smaller ones."""

_CUT = (EndOfFile, struct.error, zstandard.ZstdError, ValueError)
"""What the streaming reader raises where a file was cut mid-write (a torn record or chunk)."""


class RecordingError(McapError, ValueError):
    """The file is not an lcdm recording (not MCAP at all, or no lcdm metadata)."""


SampleKind = Literal["put", "delete", "liveliness"]


def lcdm_version() -> str:
    try:
        return version("lcdm")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


class RecordingMeta(BaseModel):
    """What a recording is of: stored as the MCAP metadata record ``lcdm`` (all strings)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    run: str
    scenario: str = ""
    algo: str = ""
    seed: str = Field("", description="the run's seed: the days a fresh DSO draws again")
    bus_schema_version: str = str(SCHEMA_VERSION)
    lcdm_version: str = Field(default_factory=lcdm_version)
    created_ns: str = Field(default_factory=lambda: str(time.time_ns()))


@dataclass(frozen=True)
class Recorded:
    """One recorded sample. ``payload`` is the bus payload for ``put``/``delete`` samples;
    a liveliness sample has ``alive`` instead."""

    key: str
    kind: SampleKind
    log_time_ns: int
    publish_time_ns: int
    payload: bytes = b""
    alive: bool = False
    sequence: int = 0


class RecordingWriter:
    """Append samples to a new MCAP recording (thread-safe); ``close`` writes the index.

    ``flush`` closes the chunk in progress and hands it to the OS; everything flushed survives
    a SIGKILL of the writing process (``fsync=True`` also makes it survive a power loss).
    """

    def __init__(
        self, path: Path, meta: RecordingMeta, *, encoding: str = MSGPACK, fsync: bool = False
    ) -> None:
        keys.check_run(meta.run)
        self.path = Path(path)
        self.meta = meta
        self.encoding = encoding
        self._fsync = fsync
        self._lock = threading.Lock()
        self._channels: dict[tuple[str, SampleKind], int] = {}
        self._sequence: dict[int, int] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] | None = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"lcdm {meta.lcdm_version}")
        self._writer.add_metadata(META_NAME, {k: str(v) for k, v in meta.model_dump().items()})
        self.messages = 0
        self.flush()

    def _channel(self, key: str, kind: SampleKind) -> int:
        cid = self._channels.get((key, kind))
        if cid is None:
            encoding = JSON if kind == "liveliness" else self.encoding
            metadata = {} if kind == "put" else {"sample": kind}
            cid = self._writer.register_channel(key, encoding, 0, metadata)
            self._channels[(key, kind)] = cid
            self._sequence[cid] = 0
        return cid

    def write(self, sample: Recorded) -> None:
        """Add one sample (its sequence is assigned here, per channel)."""
        data = json.dumps({"alive": sample.alive}).encode() if sample.kind == "liveliness" else None
        with self._lock:
            if self._file is None:
                raise ValueError(f"{self.path}: recording is closed")
            cid = self._channel(sample.key, sample.kind)
            self._sequence[cid] += 1
            self._writer.add_message(
                cid,
                log_time=sample.log_time_ns,
                data=sample.payload if data is None else data,
                publish_time=sample.publish_time_ns,
                sequence=self._sequence[cid],
            )
            self.messages += 1

    def flush(self) -> None:
        """Close the chunk in progress and write it out (fsync too if asked)."""
        with self._lock:
            if self._file is not None:
                self._writer.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())

    def close(self) -> None:
        """Write the summary and index, fsync and close (idempotent)."""
        with self._lock:
            if self._file is None:
                return
            f, self._file = self._file, None
            try:
                self._writer.finish()
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class RecordingReader:
    """Stream the samples of a recording in file order (the receive order).

    Reads complete and cut files alike: a file cut mid-write ends at the last complete chunk
    (``complete`` is then False). ``meta`` is known once the first sample has been read (or
    after ``read_meta``). Raises RecordingError for a file that is not MCAP at all.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.meta: RecordingMeta | None = None
        self.complete = False
        self.channels: dict[int, Channel] = {}

    def __iter__(self) -> Iterator[Recorded]:
        self.complete = False
        with open(self.path, "rb") as f:
            try:
                for record in StreamReader(f, validate_crcs=True).records:
                    sample = self._take(record)
                    if sample is not None:
                        yield sample
                self.complete = True
            except InvalidMagic as exc:
                raise RecordingError(f"{self.path}: not an MCAP file ({exc})") from None
            except _CUT:
                pass  # the end of a file cut mid-write: every complete chunk has been read

    def _take(self, record: object) -> Recorded | None:
        if isinstance(record, Metadata) and record.name == META_NAME:
            self.meta = RecordingMeta(**record.metadata)
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            channel = self.channels[record.channel_id]
            kind: SampleKind = channel.metadata.get("sample", "put")  # type: ignore[assignment]
            if kind == "liveliness":
                alive = bool(json.loads(record.data)["alive"])
                return Recorded(
                    channel.topic, kind, record.log_time, record.publish_time, b"", alive,
                    record.sequence,
                )  # fmt: skip
            return Recorded(
                channel.topic, kind, record.log_time, record.publish_time, bytes(record.data),
                sequence=record.sequence,
            )  # fmt: skip
        return None

    def read_meta(self) -> RecordingMeta:
        """The recording's metadata (read from the start of the file)."""
        if self.meta is None:
            with open(self.path, "rb") as f:
                try:
                    for record in StreamReader(f).records:
                        self._take(record)
                        if self.meta is not None or isinstance(record, Message):
                            break
                except InvalidMagic as exc:
                    raise RecordingError(f"{self.path}: not an MCAP file ({exc})") from None
                except _CUT:
                    pass
        if self.meta is None:
            raise RecordingError(f"{self.path}: no lcdm metadata record (not an lcdm recording)")
        return self.meta


def read_recording(path: Path) -> tuple[RecordingMeta, list[Recorded]]:
    """The metadata and every sample of a recording, in memory."""
    reader = RecordingReader(path)
    samples = list(reader)
    return reader.read_meta(), samples


def rewrite(
    src: Path,
    dst: Path,
    encoding: str = MSGPACK,
    transform: Callable[[Recorded], bytes] | None = None,
) -> int:
    """Copy every readable sample of ``src`` into a new indexed recording ``dst``.

    ``transform(sample) -> bytes``, when given, replaces each put/delete payload (used by
    ``export_json``). Returns the number of samples written.
    """
    reader = RecordingReader(src)
    meta = reader.read_meta()
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    with RecordingWriter(tmp, meta, encoding=encoding) as writer:
        for sample in reader:
            if transform is not None and sample.kind != "liveliness":
                sample = Recorded(
                    sample.key, sample.kind, sample.log_time_ns, sample.publish_time_ns,
                    transform(sample),
                )  # fmt: skip
            writer.write(sample)
        n = writer.messages
    os.replace(tmp, dst)
    return n


def recover(src: Path, dst: Path) -> int:
    """Rewrite a recording cut mid-write into an indexed one; returns the samples saved."""
    return rewrite(src, dst)


def to_json(sample: Recorded) -> bytes:
    """A recorded payload as JSON: the decoded message (arrays as lists), or for a payload the
    codec rejects ``{"rejected": reason, "payload_hex": ...}``."""
    try:
        doc = decode(sample.key, sample.payload).model_dump(mode="json", by_alias=True)
    except SchemaError as err:
        doc = {"rejected": str(err), "payload_hex": sample.payload.hex()}
    return json.dumps(doc).encode()


def export_json(src: Path, dst: Path) -> int:
    """``lcdm record export --json``: the recording with every payload decoded to JSON."""
    return rewrite(src, dst, encoding=JSON, transform=to_json)


def is_indexed(path: Path) -> bool:
    """Whether ``path`` ends with a footer and summary (a cleanly closed MCAP file)."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, EOFError, struct.error, OSError, io.UnsupportedOperation):
            return False
        return summary is not None and bool(summary.chunk_indexes)
