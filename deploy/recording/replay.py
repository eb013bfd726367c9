"""Replay a recording onto a live bus with its recorded timing (``lcdm replay``).

Modelled on ``ros2 bag play``: ``rate`` scales time (2 = twice as fast), ``max_speed`` drops
the pacing but keeps the order, ``keys`` selects key expressions relative to the run
(``agent/*/bid``, ``dso/**``; repeatable), ``start_offset_s`` skips the first seconds of the
recording, ``loop`` plays it again until stopped, ``run`` publishes under another run id so a
replay never mixes with a live run. Payloads go out byte for byte as recorded; only with
``run`` is the ``run`` field inside each msgpack payload rewritten to match the new key
(every other byte stays). Recorded liveliness tokens are declared and undeclared again, so a
replay of the agents' side (``--keys 'agent/*/bid' --keys 'alive/agent/*'``) looks to a fresh
DSO like live agents bidding.

The replay process has its own role in the access control (``deploy.bus.acl`` ``replay``): it
may publish only under the run id it replays to.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from bus_schema import keys
from bus_schema.jsonlog import log_event
from bus_schema.session import declare_publisher, declare_token, wait_for_subscriber
from deploy.recording.format import Recorded, RecordingReader

PROGRESS_EVERY_S = 10.0


class ReplayOptions(BaseModel):
    """What ``lcdm replay`` was asked for."""

    model_config = ConfigDict(extra="forbid")

    rate: float = Field(1.0, gt=0, description="time scale: 2 plays twice as fast")
    max_speed: bool = Field(False, description="no pacing at all, order kept")
    keys: list[str] = Field(default_factory=list, description="key expressions under the run")
    start_offset_s: float = Field(0.0, ge=0, description="skip this much of the recording")
    loop: bool = False
    run: str | None = Field(None, description="publish under this run id instead")
    wait_s: float = Field(5.0, ge=0, description="wait this long for subscribers first")


class Selection:
    """Which samples of a recording a replay publishes, and under which key and payload."""

    def __init__(self, recorded_run: str, opts: ReplayOptions) -> None:
        self.old = keys.run_prefix(recorded_run) + "/"
        self.new = keys.run_prefix(opts.run or recorded_run) + "/"
        self.rewrite = opts.run is not None and opts.run != recorded_run
        self.new_run = opts.run or recorded_run
        self.filters = []
        for k in opts.keys:
            try:
                self.filters.append(zenoh.KeyExpr(self.old + k.strip("/")))
            except zenoh.ZError as err:
                raise ValueError(f"--keys {k!r}: not a key expression ({err})") from None

    def wanted(self, key: str) -> bool:
        if not key.startswith(self.old):
            return False
        return not self.filters or any(f.includes(zenoh.KeyExpr(key)) for f in self.filters)

    def key(self, key: str) -> str:
        return self.new + key[len(self.old) :]

    def payload(self, payload: bytes) -> bytes:
        """The payload as recorded, or with its ``run`` field set to the new run id."""
        if not self.rewrite:
            return payload
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception:  # noqa: BLE001 - an undecodable payload is replayed as recorded
            return payload
        if not isinstance(obj, dict) or "run" not in obj:
            return payload
        obj["run"] = self.new_run
        return msgpack.packb(obj, use_bin_type=True)


def _selected(path: Path, sel: Selection, start_ns: int) -> Iterator[Recorded]:
    for s in RecordingReader(path):
        if s.log_time_ns >= start_ns and sel.wanted(s.key):
            yield s


def replay(
    path: Path,
    session: zenoh.Session,
    opts: ReplayOptions,
    logger: logging.Logger,
    report: Callable[[str], None] = lambda _m: None,
) -> int:
    """Publish the selected samples of ``path`` on ``session``; returns how many were sent."""
    reader = RecordingReader(path)
    meta = reader.read_meta()
    sel = Selection(meta.run, opts)
    first = next(iter(reader), None)
    if first is None:
        raise ValueError(f"{path}: the recording holds no messages")
    start_ns = first.log_time_ns + int(opts.start_offset_s * 1e9)
    data_keys: set[str] = set()
    total = 0
    for s in _selected(path, sel, start_ns):
        total += 1
        if s.kind != "liveliness":
            data_keys.add(s.key)
    if total == 0:
        raise ValueError(f"{path}: no message matches --keys {opts.keys} after the offset")
    publishers = {k: declare_publisher(session, sel.key(k)) for k in sorted(data_keys)}
    deadline = time.monotonic() + opts.wait_s
    matched = sum(
        wait_for_subscriber(p, max(0.0, deadline - time.monotonic())) for p in publishers.values()
    )
    log_event(
        logger, "replaying", file=str(path), messages=total, keys=len(publishers),
        subscribed_keys=matched, run=sel.new_run, rate=opts.rate, max_speed=opts.max_speed,
    )  # fmt: skip
    report(f"replaying {total} messages on {len(publishers)} keys ({matched} with subscribers)")
    sent = 0
    tokens: dict[str, zenoh.LivelinessToken] = {}
    try:
        while True:
            sent += _play_once(path, sel, start_ns, opts, publishers, tokens, session, report)
            for token in tokens.values():
                token.undeclare()
            tokens.clear()
            if not opts.loop:
                break
    finally:
        for token in tokens.values():
            token.undeclare()
        for p in publishers.values():
            p.undeclare()
    log_event(logger, "replay done", sent=sent)
    return sent


def _play_once(
    path: Path,
    sel: Selection,
    start_ns: int,
    opts: ReplayOptions,
    publishers: dict[str, zenoh.Publisher],
    tokens: dict[str, zenoh.LivelinessToken],
    session: zenoh.Session,
    report: Callable[[str], None],
) -> int:
    """One pass over the recording, paced by its log times."""
    t0: float | None = None
    base = 0
    sent = 0
    last_report = time.monotonic()
    for s in _selected(path, sel, start_ns):
        if t0 is None:
            t0, base = time.monotonic(), s.log_time_ns
        if not opts.max_speed:
            delay = t0 + (s.log_time_ns - base) / 1e9 / opts.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        key = sel.key(s.key)
        if s.kind == "liveliness":
            if s.alive and key not in tokens:
                tokens[key] = declare_token(session, key)
            elif not s.alive and key in tokens:
                tokens.pop(key).undeclare()
        elif s.kind == "delete":
            publishers[s.key].delete()
        else:
            publishers[s.key].put(sel.payload(s.payload))
        sent += 1
        if time.monotonic() - last_report > PROGRESS_EVERY_S:
            last_report = time.monotonic()
            report(f"replayed {sent} messages ({(s.log_time_ns - base) / 1e9:.0f} s of recording)")
    return sent
