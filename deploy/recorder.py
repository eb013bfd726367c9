"""The recorder process: every sample of one run, as it arrives, into a recording file.

``python -m deploy.recorder --zenoh-config FILE --run RUN --out FILE [--log FILE] [--fsync]``

It subscribes to ``lcdm/<run>/**`` (puts and deletes, any payload, valid or not: the
recording is evidence, decoding is the reader's business) and watches the liveliness tokens
under ``lcdm/<run>/alive/**`` (recorded as put/delete with an empty payload). Each sample is
written as one record and flushed to the OS at once. A restarted recorder appends to its file
(after cutting a torn tail). SIGTERM closes the session, writes what was received, fsyncs and
exits 0 (the ``bus_schema.session.Bus`` convention: SIGTERM is an orderly stop); SIGINT
likewise.
The recorder declares no publisher: its role may not publish anything.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from bus_schema import SCHEMA_VERSION, keys
from bus_schema.jsonlog import log_event, setup_logging
from bus_schema.session import Bus, declare_liveliness_subscriber, declare_subscriber
from deploy.recording import FORMAT_VERSION, RecordingWriter


class _Pump(threading.Thread):
    """Writes every sample of one subscriber; ends when the session closes the channel."""

    def __init__(
        self, sub: zenoh.Subscriber, writer: RecordingWriter, failed: threading.Event
    ) -> None:
        super().__init__(daemon=True)
        self.sub, self.writer, self.failed = sub, writer, failed
        self.count = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        while True:
            try:
                s = self.sub.recv()
            except zenoh.ZError:  # channel closed: the session is gone
                return
            try:
                self.writer.write(
                    str(s.key_expr),
                    s.payload.to_bytes(),
                    kind="delete" if s.kind == zenoh.SampleKind.DELETE else "put",
                    encoding=str(s.encoding),
                    attachment=s.attachment.to_bytes() if s.attachment is not None else b"",
                )
            except (OSError, ValueError) as exc:  # disk full, closed file, oversized record
                self.error = exc
                self.failed.set()
                return
            self.count += 1


def record(zenoh_config: Path, run: str, out: Path, logger: logging.Logger, fsync: bool) -> int:
    """Record ``lcdm/<run>/**`` into ``out`` until SIGTERM/SIGINT (or a write error: code 1)."""
    metadata = {
        "recorder": {"host": socket.gethostname(), "pid": os.getpid()},
        "subscribed": keys.everything(run),
        "bus_schema_version": SCHEMA_VERSION,
    }
    failed = threading.Event()
    pumps: list[_Pump] = []
    with RecordingWriter(out, run, metadata, append=True, fsync=fsync) as writer:
        try:
            with Bus(zenoh_config) as bus:
                subs = [
                    declare_subscriber(bus.session, keys.everything(run)),
                    declare_liveliness_subscriber(bus.session, keys.everything_alive(run)),
                ]
                pumps = [_Pump(sub, writer, failed) for sub in subs]
                for p in pumps:
                    p.start()
                log_event(
                    logger,
                    "recording",
                    key=keys.everything(run),
                    out=str(out),
                    format_version=FORMAT_VERSION,
                )
                while not failed.wait(1.0):
                    pass
        finally:
            for p in pumps:
                p.join(timeout=5.0)
            errors = [str(p.error) for p in pumps if p.error is not None]
            log_event(
                logger,
                "recorder closed",
                level=logging.ERROR if errors else logging.INFO,
                records=sum(p.count for p in pumps),
                errors=errors,
            )
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deploy.recorder",
        description="Record every bus sample of one run into a framed, CRC-checked log file.",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, required=True, help="the recorder's client config"
    )
    parser.add_argument("--run", required=True, help="run id: records lcdm/<run>/**")
    parser.add_argument("--out", type=Path, required=True, help="recording file (appended to)")
    parser.add_argument("--log", type=Path, default=None, help="JSON-lines log file")
    parser.add_argument("--fsync", action="store_true", help="fsync every record")
    args = parser.parse_args(argv)
    try:
        keys.check_run(args.run)
    except ValueError as err:
        parser.error(str(err))
    logger = setup_logging("recorder", args.log)
    return record(args.zenoh_config, args.run, args.out, logger, args.fsync)


if __name__ == "__main__":
    sys.exit(main())
