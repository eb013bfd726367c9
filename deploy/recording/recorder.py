"""The recorder process: every sample of one run, as it arrives, into an MCAP recording.

``python -m deploy.recording.recorder --zenoh-config FILE --run RUN --out FILE [--scenario S]
[--algo A] [--seed N] [--log FILE] [--fsync]``

It subscribes to ``lcdm/<run>/**`` (puts and deletes, any payload, valid or not: the recording is
evidence, decoding is the reader's business) and watches the liveliness tokens under
``keys.everything_alive(run)``. Samples are written as they arrive (``deploy.recording.format``);
the file is flushed right after it is opened and then once a second, so a SIGKILL loses at most
about the last second. A restarted recorder first copies every complete chunk of the file it finds
into a new file and continues there. SIGTERM (or SIGINT) closes the session, writes the index and
exits 0 (the ``bus_schema.session.Bus`` convention).
The recorder declares no publisher: its role may not publish anything.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from bus_schema import keys
from bus_schema.jsonlog import log_event, setup_logging
from bus_schema.session import Bus, declare_liveliness_subscriber, declare_subscriber
from deploy.recording.format import Recorded, RecordingMeta, RecordingReader, RecordingWriter

FLUSH_EVERY_S = 1.0


class _Pump(threading.Thread):
    """Writes every sample of one subscriber; ends when the session closes the channel."""

    def __init__(
        self,
        sub: zenoh.Subscriber,
        writer: RecordingWriter,
        failed: threading.Event,
        liveliness: bool,
    ) -> None:
        super().__init__(daemon=True)
        self.sub, self.writer, self.failed, self.liveliness = sub, writer, failed, liveliness
        self.count = 0
        self.error: BaseException | None = None

    def _recorded(self, s: zenoh.Sample) -> Recorded:
        now = time.time_ns()
        delete = s.kind == zenoh.SampleKind.DELETE
        return Recorded(
            key=str(s.key_expr),
            kind="liveliness" if self.liveliness else "delete" if delete else "put",
            log_time_ns=now,
            publish_time_ns=s.timestamp.get_time_as_ntp64().as_nanos() if s.timestamp else now,
            payload=b"" if self.liveliness else s.payload.to_bytes(),
            alive=self.liveliness and not delete,
        )

    def run(self) -> None:
        while True:
            try:
                s = self.sub.recv()
            except zenoh.ZError:  # channel closed: the session is gone
                return
            try:
                self.writer.write(self._recorded(s))
            except Exception as exc:  # noqa: BLE001 - disk full, closed file: stop, exit 1
                self.error = exc
                self.failed.set()
                return
            self.count += 1


def _continue_from(out: Path, logger: logging.Logger) -> tuple[RecordingMeta | None, Path | None]:
    """If ``out`` exists (a restarted recorder), move it aside and return its metadata and the
    old file, whose complete chunks the new file starts with."""
    if not out.exists() or out.stat().st_size == 0:
        out.unlink(missing_ok=True)
        return None, None
    old = out.with_name(f"{out.name}.prev")
    os.replace(out, old)
    meta = RecordingReader(old).read_meta()
    log_event(logger, "continuing recording", out=str(out), previous=str(old))
    return meta, old


def record(
    zenoh_config: Path,
    meta: RecordingMeta,
    out: Path,
    logger: logging.Logger,
    fsync: bool,
) -> int:
    """Record ``lcdm/<run>/**`` into ``out`` until SIGTERM/SIGINT (or a write error: code 1)."""
    run = meta.run
    previous_meta, previous = _continue_from(out, logger)
    if previous_meta is not None:
        if previous_meta.run != run:
            raise ValueError(f"{out}: a recording of run {previous_meta.run!r}, not {run!r}")
        meta = previous_meta
    failed = threading.Event()
    pumps: list[_Pump] = []
    with RecordingWriter(out, meta, fsync=fsync) as writer:
        if previous is not None:
            for sample in RecordingReader(previous):
                writer.write(sample)
            writer.flush()
            previous.unlink()
        kept = writer.messages
        try:
            with Bus(zenoh_config) as bus:
                subs = [
                    (declare_subscriber(bus.session, keys.everything(run)), False),
                    (declare_liveliness_subscriber(bus.session, keys.everything_alive(run)), True),
                ]
                pumps = [_Pump(sub, writer, failed, live) for sub, live in subs]
                for p in pumps:
                    p.start()
                log_event(logger, "recording", key=keys.everything(run), out=str(out), kept=kept)
                while not failed.wait(FLUSH_EVERY_S):
                    writer.flush()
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
        prog="python -m deploy.recording.recorder",
        description="Record every bus sample of one run into an MCAP file (zstd chunks, "
        "flushed once a second).",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, required=True, help="the recorder's client config"
    )
    parser.add_argument("--run", required=True, help="run id: records lcdm/<run>/**")
    parser.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    parser.add_argument("--scenario", default="", help="scenario name, for the file metadata")
    parser.add_argument("--algo", default="", help="algorithm, for the file metadata")
    parser.add_argument(
        "--seed", default="", help="the run's seed, for the file metadata (lcdm replay --into dso)"
    )
    parser.add_argument("--log", type=Path, default=None, help="JSON-lines log file")
    parser.add_argument("--fsync", action="store_true", help="fsync at every flush")
    args = parser.parse_args(argv)
    try:
        keys.check_run(args.run)
    except ValueError as err:
        parser.error(str(err))
    logger = setup_logging("recorder", args.log)
    meta = RecordingMeta(
        run=args.run,
        scenario=args.scenario,
        algo=args.algo,
        seed=args.seed,
        recorder_host=socket.gethostname(),
        subscribed=keys.everything(args.run),
    )
    return record(args.zenoh_config, meta, args.out, logger, args.fsync)


if __name__ == "__main__":
    sys.exit(main())
