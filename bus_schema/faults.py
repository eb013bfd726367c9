"""Message faults on the receiving side: what a fault plan does to the bytes a process receives.

A process's private config carries a :class:`MessageFaults` (written by ``deploy`` from the
fault plan, only the rules that concern this process, with a seed derived for it); its
:class:`~bus_schema.inbox.Inbox` passes every received payload through an :class:`Injector`
before the payload reaches :func:`bus_schema.decode`, so the code under test is the unchanged
codec and process code. Without a plan there is no injector and the inbox does what it did.

Kinds (each rule: key expressions, a probability, an optional episode window):

- ``drop``: the payload never arrives;
- ``delay``: it arrives ``delay_ms`` (+- uniform ``jitter_ms``) later;
- ``duplicate``: it arrives twice;
- ``reorder``: it is held back and arrives after the next payload of this inbox (at most
  ``REORDER_HOLD_S`` later when none follows);
- ``corrupt``: it arrives truncated at a random byte or with random bytes appended, damage
  that msgpack always detects (the contract carries no checksum, so a bit flip inside an
  array's data would decode as another valid value: that is not what this kind tests);
- ``cut``: every payload on the keys is dropped, with probability 1, for ``duration_s`` from
  the first message of episode ``at_episode`` (hour ``at_hour``) this process decodes, on any
  key: one side of a partition.

Rules on liveliness keys (``alive/**``) act on the liveliness changes a process watches too
(a token appearing or going): ``drop`` loses the change, ``delay``, ``duplicate`` and ``reorder``
act as on a payload; ``corrupt`` has no bytes to damage and a ``cut`` (one side of a loopback
partition, where the tokens stay up) leaves them alone (``LIVELINESS_KINDS``).

Every injected fault is a JSON-lines event ``fault injected`` (kind, key, episode, hour) in the
process's log; ``episode`` and ``hour`` are those of the latest message this process decoded.
"""

from __future__ import annotations

import heapq
import logging
import math
import time
from collections import deque
from typing import Literal

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bus_schema.jsonlog import log_event

REORDER_HOLD_S = 1.0
"""Longest a reordered payload is held when no other payload follows it."""

MessageKind = Literal["drop", "delay", "duplicate", "reorder", "corrupt", "cut"]
LIVELINESS_KINDS: tuple[MessageKind, ...] = ("drop", "delay", "duplicate", "reorder")
"""The kinds that act on a liveliness change as well as on a payload."""


class MessageRule(BaseModel):
    """One message fault acting on payloads received on ``keys`` (absolute key expressions)."""

    model_config = ConfigDict(extra="forbid")

    kind: MessageKind
    keys: list[str] = Field(min_length=1, description="key expressions (lcdm/<run>/...)")
    probability: float = Field(1.0, ge=0.0, le=1.0, description="chance per payload")
    episodes: tuple[int, int] | None = Field(
        None, description="[first, last] episodes the rule acts in (all when absent)"
    )
    delay_ms: float = Field(0.0, ge=0.0, description="delay: added latency")
    jitter_ms: float = Field(0.0, ge=0.0, description="delay: +- uniform jitter")
    at_episode: int = Field(0, ge=0, description="cut: the episode it starts in")
    at_hour: int = Field(0, ge=0, description="cut: the hour it starts at")
    duration_s: float = Field(0.0, ge=0.0, description="cut: how long it lasts")

    @model_validator(mode="after")
    def _window(self) -> MessageRule:
        if self.episodes is not None and self.episodes[1] < self.episodes[0]:
            raise ValueError(f"episodes: window {list(self.episodes)} ends before it starts")
        if self.kind == "cut" and self.duration_s <= 0:
            raise ValueError("duration_s: a cut needs a positive duration")
        return self


class MessageFaults(BaseModel):
    """The message faults of one process: its rules and the seed of its random choices."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(ge=0, description="derived from the plan's seed, the run seed, the process")
    rules: list[MessageRule] = Field(default_factory=list)


Item = tuple[str, str, bytes | bool]
"""(kind, key, body) as an inbox queues it: ("msg", key, payload) or ("live", key, alive)."""


class Hold:
    """One inbox's payloads held back by delay and reorder faults (each inbox has its own,
    so a held payload comes back out of the inbox it went into)."""

    def __init__(self) -> None:
        self.held: list[tuple[float, int, Item]] = []  # (release time, order, item) heap
        self.reordered: deque[Item] = deque()
        self._order = 0

    def put(self, until: float, item: Item) -> None:
        self._order += 1
        heapq.heappush(self.held, (until, self._order, item))

    def overtaken(self) -> list[Item]:
        """The reordered payloads, now that another one has passed them."""
        out = list(self.reordered)
        ids = {id(x) for x in out}
        self.held = [h for h in self.held if id(h[2]) not in ids]
        heapq.heapify(self.held)
        self.reordered.clear()
        return out

    def next_due(self) -> float:
        """Monotonic time the next held payload is due (inf when none is held)."""
        return self.held[0][0] if self.held else math.inf

    def release(self) -> list[Item]:
        """Held payloads whose time has come, in due order."""
        now = time.monotonic()
        out = []
        while self.held and self.held[0][0] <= now:
            item = heapq.heappop(self.held)[2]
            if any(x is item for x in self.reordered):
                self.reordered = deque(x for x in self.reordered if x is not item)
            out.append(item)
        return out


class Injector:
    """Applies one process's rules to what its inboxes receive (main thread only).

    ``admit`` takes a payload or liveliness change as it leaves an inbox's subscriber queue
    and returns what is delivered now (nothing, it, or it twice, a payload possibly damaged);
    held items (delayed, reordered) go to that inbox's :class:`Hold`. ``observe`` tells it
    the episode and hour of each decoded message, which place the episode windows and the
    evidence.
    """

    def __init__(self, faults: MessageFaults, logger: logging.Logger) -> None:
        self.rules = faults.rules
        self.logger = logger
        self.rng = np.random.default_rng(faults.seed)
        self.episode = -1
        self.hour = -1
        self._exprs = [[zenoh.KeyExpr(k) for k in r.keys] for r in self.rules]
        self._matches: dict[str, list[int]] = {}
        self._cut_started: dict[int, float] = {}

    def observe(self, episode: int | None, hour: int | None) -> None:
        """The episode and hour of a decoded message. A cut begins as soon as this process
        has seen its hour, whatever the message's key, so both sides of a partition begin it
        at about the same moment."""
        if episode is not None and episode >= self.episode:
            if episode > self.episode:
                self.hour = -1
            self.episode = episode
            if hour is not None:
                self.hour = max(self.hour, hour)
        for i, rule in enumerate(self.rules):
            if (
                rule.kind == "cut"
                and i not in self._cut_started
                and (self.episode, self.hour) >= (rule.at_episode, rule.at_hour)
            ):
                self._cut_started[i] = time.monotonic()
                self._event("cut begins", key=",".join(rule.keys), duration_s=rule.duration_s)

    def _rules_for(self, key: str) -> list[int]:
        found = self._matches.get(key)
        if found is None:
            expr = zenoh.KeyExpr(key)
            found = [
                i for i, exprs in enumerate(self._exprs) if any(e.intersects(expr) for e in exprs)
            ]
            self._matches[key] = found
        return found

    def _active(self, i: int, now: float) -> bool:
        rule = self.rules[i]
        if rule.kind == "cut":
            started = self._cut_started.get(i)
            return started is not None and now - started < rule.duration_s
        if rule.episodes is not None and not rule.episodes[0] <= self.episode <= rule.episodes[1]:
            return False
        return rule.probability >= 1.0 or self.rng.random() < rule.probability

    def _event(self, event: str, **fields: object) -> None:
        log_event(
            self.logger, event, logging.WARNING, episode=self.episode, hour=self.hour, **fields
        )

    def admit(self, item: Item, hold: Hold) -> list[Item]:
        """What is delivered now of a payload or liveliness change just received (and any
        reordered before it)."""
        now = time.monotonic()
        kind, key, _ = item
        out = [item]
        for i in self._rules_for(key):
            rule = self.rules[i]
            if kind == "live" and rule.kind not in LIVELINESS_KINDS:
                continue
            if not self._active(i, now):
                continue
            self._event("fault injected", kind=rule.kind, key=key)
            if rule.kind in ("drop", "cut"):
                out = []
                break
            if rule.kind == "duplicate":
                out = [item, item]
            elif rule.kind == "corrupt":
                out = [(k, key, self._corrupt(body)) for k, _, body in out]
            elif rule.kind == "delay":
                jitter = rule.jitter_ms * (2.0 * self.rng.random() - 1.0)
                hold.put(now + max(0.0, rule.delay_ms + jitter) / 1000.0, item)
                out = []
                break
            elif rule.kind == "reorder":
                hold.put(now + REORDER_HOLD_S, item)
                hold.reordered.append(item)
                out = []
                break
        if out and hold.reordered:
            out.extend(hold.overtaken())  # held back: arrives after the one that overtook it
        return out

    def _corrupt(self, payload: bytes | bool) -> bytes:
        assert isinstance(payload, bytes)  # LIVELINESS_KINDS: never a liveliness change
        if payload and self.rng.random() < 0.5:
            return payload[: int(self.rng.integers(0, len(payload)))]
        return payload + self.rng.bytes(int(self.rng.integers(1, 9)))
