"""The recording format: a framed, versioned, append-only log of bus samples.

See docs/design.md#recording-and-replay.

Layout (all integers little-endian)::

    header  = MAGIC b"LCDMREC" | u16 FORMAT_VERSION | u32 n | n bytes of JSON | u32 crc32
              JSON: {"run": str, "created_ns": int, "metadata": {...}}; the CRC covers
              version, n and the JSON.
    record  = SYNC b"\\xa5\\x5aRC" | u32 n | body (n bytes) | u32 crc32 over (n, body)
    body    = u64 time_ns | u8 kind (0 put, 1 delete) | u16 len + key (UTF-8)
              | u16 len + encoding (UTF-8) | u32 len + attachment | payload (the rest)

The writer emits each record with one unbuffered ``write`` call, so a crash loses at most the
record being written. The reader:

- skips a truncated tail (an incomplete last frame, the mark of a crash mid-write) and reports
  its size in ``tail_bytes``;
- on a frame that fails its checks in the middle (CRC mismatch, impossible lengths), counts it
  in ``bad_crc`` and *resyncs*: it scans forward for the next SYNC marker that starts a frame
  with a valid CRC and continues there; every byte passed over is added to ``skipped_bytes``
  (which includes ``tail_bytes``). A damaged frame at the very end whose length field points
  past the end of the file is indistinguishable from a truncated one and reported as a tail.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Literal

from pydantic import BaseModel, ConfigDict, Field

from bus_schema import keys

MAGIC = b"LCDMREC"
FORMAT_VERSION = 1
SYNC = b"\xa5\x5aRC"
MAX_HEADER_JSON_BYTES = 1 << 20
"""Largest header JSON (1 MiB)."""
MAX_RECORD_BYTES = 256 << 20
"""Largest record body (256 MiB): far above bus_schema.MAX_PAYLOAD_BYTES, so an oversized
(rejected) bus message is still recorded as evidence."""

_VERSION_LEN = struct.Struct("<HI")
_FRAME = struct.Struct("<4sI")  # sync, body length
_FIXED = struct.Struct("<QBH")  # time_ns, kind, key length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_KINDS: tuple[Literal["put"], Literal["delete"]] = ("put", "delete")
_MIN_BODY = _FIXED.size + _U16.size + _U32.size


class RecordingFormatError(ValueError):
    """The file is not a readable recording (wrong magic, unknown version, damaged header)."""


class RecordingHeader(BaseModel):
    """The header of a recording: format version, run id, creation time and free metadata."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: int = FORMAT_VERSION
    run: str
    created_ns: int = Field(description="creation time, ns since the Unix epoch (UTC)")
    metadata: dict[str, Any] = Field(default_factory=dict)


class Record(BaseModel):
    """One recorded bus sample."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    time_ns: int = Field(ge=0, description="receive time, ns since the Unix epoch (UTC)")
    key: str
    kind: Literal["put", "delete"] = "put"
    encoding: str = ""
    attachment: bytes = b""
    payload: bytes = b""


class Recording(BaseModel):
    """A whole recording read back, with what the reader had to skip."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    header: RecordingHeader
    records: list[Record]
    skipped_bytes: int = Field(description="bytes passed over: damaged frames and the tail")
    bad_crc: int = Field(description="damaged frames in the middle, each followed by a resync")
    tail_bytes: int = Field(description="bytes of an incomplete last frame (crash mid-write)")


def encode_header(header: RecordingHeader) -> bytes:
    """The header bytes of a recording."""
    doc = json.dumps(header.model_dump(exclude={"format_version"}), sort_keys=True).encode()
    if len(doc) > MAX_HEADER_JSON_BYTES:
        raise ValueError(f"header JSON of {len(doc)} bytes exceeds {MAX_HEADER_JSON_BYTES}")
    body = _VERSION_LEN.pack(header.format_version, len(doc)) + doc
    return MAGIC + body + _U32.pack(zlib.crc32(body))


def encode_record(record: Record) -> bytes:
    """The frame bytes of one record."""
    key, enc = record.key.encode(), record.encoding.encode()
    if not key or len(key) > 0xFFFF or len(enc) > 0xFFFF:
        raise ValueError(f"key ({len(key)} B) must be 1..65535 B, encoding ({len(enc)} B) <= 65535")
    body = b"".join(
        (
            _FIXED.pack(record.time_ns, _KINDS.index(record.kind), len(key)),
            key,
            _U16.pack(len(enc)),
            enc,
            _U32.pack(len(record.attachment)),
            record.attachment,
            record.payload,
        )
    )
    if len(body) > MAX_RECORD_BYTES:
        raise ValueError(f"record of {len(body)} bytes exceeds MAX_RECORD_BYTES={MAX_RECORD_BYTES}")
    n = _U32.pack(len(body))
    return SYNC + n + body + _U32.pack(zlib.crc32(body, zlib.crc32(n)))


def _decode_body(body: bytes) -> Record | None:
    """The record a CRC-checked body holds, or None if its inner lengths are impossible."""
    if len(body) < _MIN_BODY:
        return None
    time_ns, kind, key_len = _FIXED.unpack_from(body)
    p = _FIXED.size
    key, p = body[p : p + key_len], p + key_len
    if kind >= len(_KINDS) or p + _U16.size > len(body):
        return None
    (enc_len,) = _U16.unpack_from(body, p)
    p += _U16.size
    enc, p = body[p : p + enc_len], p + enc_len
    if p + _U32.size > len(body):
        return None
    (att_len,) = _U32.unpack_from(body, p)
    p += _U32.size
    if p + att_len > len(body) or not key:
        return None
    try:
        return Record(
            time_ns=time_ns,
            key=key.decode(),
            kind=_KINDS[kind],
            encoding=enc.decode(),
            attachment=body[p : p + att_len],
            payload=body[p + att_len :],
        )
    except UnicodeDecodeError:
        return None


class RecordingReader:
    """Iterate the records of a recording; the skip counters are final once iteration ends.

    ``header`` is read (and checked) on construction; RecordingFormatError if it is not a
    recording of a known format version. ``valid_end`` is the offset just past the last good
    record seen (where an appending writer continues).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.skipped_bytes = 0
        self.bad_crc = 0
        self.tail_bytes = 0
        with open(self.path, "rb") as f:
            self._size = os.fstat(f.fileno()).st_size
            self.header = self._read_header(f)
            self._start = f.tell()
        self.valid_end = self._start

    def _read_header(self, f: BinaryIO) -> RecordingHeader:
        """Read and check the header at the start of ``f``, leaving ``f`` just past it."""
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise RecordingFormatError(
                f"{self.path}: not an lcdm recording (starts {magic!r}, expected magic {MAGIC!r})"
            )
        fixed = f.read(_VERSION_LEN.size)
        if len(fixed) < _VERSION_LEN.size:
            raise RecordingFormatError(f"{self.path}: header truncated ({self._size} bytes)")
        version, n = _VERSION_LEN.unpack(fixed)
        if version != FORMAT_VERSION:
            raise RecordingFormatError(
                f"{self.path}: recording format version {version}, this reader reads "
                f"version {FORMAT_VERSION}"
            )
        if n > MAX_HEADER_JSON_BYTES:
            raise RecordingFormatError(f"{self.path}: header length {n} is damaged")
        doc, crc = f.read(n), f.read(_U32.size)
        if len(doc) < n or len(crc) < _U32.size:
            raise RecordingFormatError(f"{self.path}: header truncated ({self._size} bytes)")
        if zlib.crc32(fixed + doc) != _U32.unpack(crc)[0]:
            raise RecordingFormatError(f"{self.path}: header CRC mismatch")
        try:
            return RecordingHeader(format_version=version, **json.loads(doc))
        except (ValueError, TypeError) as exc:
            raise RecordingFormatError(f"{self.path}: header JSON invalid ({exc})") from None

    def __iter__(self) -> Iterator[Record]:
        if self._size <= self._start:
            return
        with (
            open(self.path, "rb") as f,
            mmap.mmap(f.fileno(), self._size, access=mmap.ACCESS_READ) as mm,
        ):
            p = self._start
            while p < self._size:
                status, record, end = self._frame_at(mm, p)
                if record is not None:
                    self.valid_end = end
                    p = end
                    yield record
                    continue
                q = self._resync(mm, p + 1)
                if q is None:
                    gap = self._size - p
                    self.skipped_bytes += gap
                    if status == "short":
                        self.tail_bytes = gap
                    else:
                        self.bad_crc += 1
                    return
                self.bad_crc += 1
                self.skipped_bytes += q - p
                p = q

    def _frame_at(self, mm: mmap.mmap, p: int) -> tuple[str, Record | None, int]:
        """("ok", record, end) for a good frame at p; ("short" | "bad", None, p) otherwise."""
        if p + _FRAME.size > self._size:
            return ("short" if mm[p:].startswith(SYNC[: self._size - p]) else "bad"), None, p
        sync, n = _FRAME.unpack_from(mm, p)
        if sync != SYNC or n > MAX_RECORD_BYTES or n < _MIN_BODY:
            return "bad", None, p
        end = p + _FRAME.size + n + _U32.size
        if end > self._size:
            return "short", None, p
        body = mm[p + _FRAME.size : end - _U32.size]
        (crc,) = _U32.unpack_from(mm, end - _U32.size)
        if zlib.crc32(body, zlib.crc32(mm[p + 4 : p + 8])) != crc:
            return "bad", None, p
        record = _decode_body(body)
        return ("ok", record, end) if record is not None else ("bad", None, p)

    def _resync(self, mm: mmap.mmap, start: int) -> int | None:
        """Offset of the next good frame at or after ``start``, or None."""
        q = mm.find(SYNC, start)
        while q != -1:
            if self._frame_at(mm, q)[1] is not None:
                return q
            q = mm.find(SYNC, q + 1)
        return None


def read_recording(path: Path) -> Recording:
    """Read a whole recording into memory (see RecordingReader to stream a large one)."""
    reader = RecordingReader(path)
    records = list(reader)
    return Recording(
        header=reader.header,
        records=records,
        skipped_bytes=reader.skipped_bytes,
        bad_crc=reader.bad_crc,
        tail_bytes=reader.tail_bytes,
    )


class RecordingWriter:
    """Append records to a recording, each flushed to the OS as one ``write`` (thread-safe).

    A new file gets a fresh header; ``append=True`` continues an existing recording of the same
    run (a restarted recorder): it cuts off any incomplete tail first, so the file stays clean.
    ``fsync=True`` also fsyncs every record (survives a power loss, not only a process crash).
    """

    def __init__(
        self,
        path: Path,
        run: str,
        metadata: dict[str, Any] | None = None,
        *,
        append: bool = False,
        fsync: bool = False,
    ) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._lock = threading.Lock()
        keys.check_run(run)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if append and self.path.exists() and self.path.stat().st_size > 0:
            reader = RecordingReader(self.path)
            for _ in reader:
                pass
            if reader.header.run != run:
                raise ValueError(
                    f"{self.path}: a recording of run {reader.header.run!r}, not {run!r}"
                )
            self.header = reader.header
            self._fd: int | None = os.open(self.path, os.O_WRONLY)
            os.ftruncate(self._fd, reader.valid_end)
            os.lseek(self._fd, 0, os.SEEK_END)
        else:
            self.header = RecordingHeader(
                run=run, created_ns=time.time_ns(), metadata=metadata or {}
            )
            flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_EXCL)
            self._fd = os.open(self.path, flags, 0o644)
            self._write(encode_header(self.header))
            os.fsync(self._fd)

    def _write(self, data: bytes) -> None:
        assert self._fd is not None
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def write(
        self,
        key: str,
        payload: bytes,
        kind: Literal["put", "delete"] = "put",
        encoding: str = "",
        attachment: bytes = b"",
        time_ns: int | None = None,
    ) -> int:
        """Append one record (time defaults to now) and return its size in bytes."""
        with self._lock:
            if self._fd is None:
                raise ValueError(f"{self.path}: recording is closed")
            record = Record(
                time_ns=time.time_ns() if time_ns is None else time_ns,
                key=key,
                kind=kind,
                encoding=encoding,
                attachment=bytes(attachment),
                payload=bytes(payload),
            )
            frame = encode_record(record)
            self._write(frame)
            if self._fsync:
                os.fsync(self._fd)
            return len(frame)

    def close(self) -> None:
        """fsync and close (idempotent)."""
        with self._lock:
            if self._fd is not None:
                fd, self._fd = self._fd, None
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
