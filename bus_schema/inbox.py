"""A process's inbox: subscriber callbacks enqueue raw samples, the main thread decodes them.

Decoding happens in one place (``bus_schema.decode``); anything that fails is counted, logged
and dropped, never fatal. Liveliness changes arrive in the same queue, in order.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from dataclasses import dataclass

import zenoh

from bus_schema.codec import SchemaError, decode
from bus_schema.jsonlog import log_event
from bus_schema.messages import Message


@dataclass(frozen=True)
class Liveliness:
    """A liveliness token appeared (alive=True) or disappeared under ``key``."""

    key: str
    alive: bool


@dataclass(frozen=True)
class Received:
    """A decoded message and the key it came on."""

    key: str
    message: Message


class Inbox:
    """Subscriptions feeding one FIFO queue; ``next`` returns decoded messages in arrival order."""

    def __init__(self, session: zenoh.Session, logger: logging.Logger, n_envs: int | None = None):
        self.session = session
        self.logger = logger
        self.n_envs = n_envs
        self.rejected: Counter[str] = Counter()
        self._queue: queue.Queue[tuple[str, str, bytes | bool]] = queue.Queue()
        self._handles: list[zenoh.Subscriber] = []

    def subscribe(self, key: str) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._queue.put(("msg", str(sample.key_expr), sample.payload.to_bytes()))

        self._handles.append(self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, key: str) -> None:
        def on_token(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._queue.put(("live", str(sample.key_expr), alive))

        self._handles.append(
            self.session.liveliness().declare_subscriber(key, on_token, history=True)
        )

    def next(self, timeout_s: float) -> Received | Liveliness | None:
        """The next valid message or liveliness change within ``timeout_s`` (0: only what has
        already arrived), else None."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                if remaining > 0:
                    kind, key, body = self._queue.get(timeout=remaining)
                else:
                    kind, key, body = self._queue.get_nowait()
            except queue.Empty:
                return None
            if kind == "live":
                return Liveliness(key, bool(body))
            assert isinstance(body, bytes)
            try:
                return Received(key, decode(key, body, n_envs=self.n_envs))
            except SchemaError as err:
                self.rejected[key] += 1
                log_event(
                    self.logger,
                    "rejected message",
                    logging.WARNING,
                    key=key,
                    field=err.field,
                    reason=err.reason,
                    rejected_on_key=self.rejected[key],
                )

    def close(self) -> None:
        for handle in self._handles:
            handle.undeclare()
        self._handles.clear()
