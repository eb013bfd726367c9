"""A process's inbox: subscriber callbacks enqueue raw samples, the main thread decodes them.

Decoding happens in one place (``bus_schema.decode``); anything that fails is counted, logged
and dropped, never fatal. Liveliness changes arrive in the same queue, in order. With a fault
plan, every payload and liveliness change passes through the process's
``bus_schema.faults.Injector`` between the queue and the decoder; without one, nothing extra
runs.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass

import zenoh

from bus_schema.codec import SchemaError, decode
from bus_schema.faults import Hold, Injector, Item
from bus_schema.jsonlog import log_event
from bus_schema.messages import Message
from bus_schema.session import raise_if_stopping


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

    def __init__(
        self,
        session: zenoh.Session,
        logger: logging.Logger,
        n_envs: int | None = None,
        faults: Injector | None = None,
        groups: Mapping[int, int] | None = None,
    ):
        self.session = session
        self.logger = logger
        self.n_envs = n_envs
        self.groups = groups
        self.faults = faults
        self.rejected: Counter[str] = Counter()
        self._queue: queue.Queue[Item] = queue.Queue()
        self._delivered: deque[Item] = deque()  # faults: admitted, not read
        self._hold = Hold()  # faults: what they hold back in this inbox
        self._handles: list[zenoh.Subscriber] = []
        self._liveliness: dict[str, zenoh.Subscriber] = {}  # by key expression

    def subscribe(self, key: str) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._queue.put(("msg", str(sample.key_expr), sample.payload.to_bytes()))

        self._handles.append(self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, key: str) -> None:
        """Liveliness changes under ``key``, starting with every token alive now."""
        self._liveliness[key] = self._liveliness_subscriber(key)

    def refresh_liveliness(self) -> None:
        """Every token alive now, once more: a change lost on the way (a faulty link, or a
        fault plan's drop) would otherwise go unseen until the next one. The subscriber is
        declared anew (``history=True`` replays the alive tokens), then the old one goes; a
        change both see arrives twice, which a token's state absorbs."""
        for key, old in self._liveliness.items():
            self._liveliness[key] = self._liveliness_subscriber(key)
            old.undeclare()

    def _liveliness_subscriber(self, key: str) -> zenoh.Subscriber:
        def on_token(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._queue.put(("live", str(sample.key_expr), alive))

        return self.session.liveliness().declare_subscriber(key, on_token, history=True)

    def next(self, timeout_s: float) -> Received | Liveliness | None:
        """The next valid message or liveliness change within ``timeout_s`` (0: only what has
        already arrived), else None."""
        raise_if_stopping()
        deadline = time.monotonic() + timeout_s
        while (item := self._take(deadline)) is not None:
            kind, key, body = item
            if kind == "live":
                return Liveliness(key, bool(body))
            assert isinstance(body, bytes)
            try:
                msg = decode(key, body, n_envs=self.n_envs, groups=self.groups)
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
                continue
            if self.faults is not None:
                self.faults.observe(getattr(msg, "episode", None), getattr(msg, "t", None))
            return Received(key, msg)
        return None

    def _get(self, until: float) -> Item | None:
        remaining = until - time.monotonic()
        try:
            if remaining > 0:
                return self._queue.get(timeout=remaining)
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def _take(self, deadline: float) -> Item | None:
        """The next raw item by ``deadline``; with faults, every item passes the injector
        first and a held one is delivered when due."""
        if self.faults is None:
            return self._get(deadline)
        while True:
            self._delivered.extend(self._hold.release())
            if self._delivered:
                return self._delivered.popleft()
            item = self._get(min(deadline, self._hold.next_due()))
            if item is None:
                if time.monotonic() >= deadline:
                    self._delivered.extend(self._hold.release())
                    return self._delivered.popleft() if self._delivered else None
                continue
            self._delivered.extend(self.faults.admit(item, self._hold))

    def __enter__(self) -> Inbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for handle in [*self._handles, *self._liveliness.values()]:
            handle.undeclare()
        self._handles.clear()
        self._liveliness.clear()
