"""Play the agents' side of a recording into a live DSO, in answer to its messages
(``lcdm replay --into dso``).

The player listens to the DSO (``dso/**``, as every agent does) and plays the recording's cues
(``deploy.recording.agent_script``): when the DSO publishes a message, every cue up to that
message's is played, in recorded order, so each bid goes out after the new DSO's Signal of its
hour however long the new DSO takes, and a token goes (a killed agent) at the point of the
protocol where it went. Paced (``rate``), a cue's messages keep their recorded delays after
its DSO message, scaled; with ``max_speed`` they go at once. A repeated Signal naming agents
(``waiting_for``) is answered as an agent answers it: the bid (or Ready) already sent for that
slot is sent again; an agent that never answered that slot in the recording and whose token
went in the next cue loses its token at once (the recorder may write a token's change just
after the DSO message it caused: see ``deploy.recording.agent_script``). Payloads go out as
recorded (with ``run``, under another run id, the payload's ``run`` field rewritten as ``lcdm
replay --run`` does); a recorded re-send of the same bytes is left to the repeats. A DSO
message the recording has no cue for, or an episode started on other days than recorded,
stops the player (:class:`DivergedError`): the new DSO no
longer runs what was recorded.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from bus_schema import EpisodeStart, Signal, SignalCleared, dso_messages
from bus_schema.inbox import Inbox, Received
from bus_schema.jsonlog import log_event
from bus_schema.session import declare_publisher, declare_token, wait_for_subscriber
from deploy.recording.agent_script import AgentScript, Cue, CueKey, Line, cue_key
from deploy.recording.replay import ReplayOptions, Selection

POLL_S = 0.1
"""Longest wait for the DSO's next message before checking whether it has ended."""
MATCH_WAIT_S = 5.0
"""Longest wait for the DSO's subscription before the first put on a key (a lost put costs a
repeat, not more)."""


class FollowOptions(BaseModel):
    """How the agents' side is played."""

    model_config = ConfigDict(extra="forbid")

    rate: float = Field(1.0, gt=0, description="time scale of a cue's recorded delays")
    max_speed: bool = Field(False, description="a cue's messages at once")
    run: str | None = Field(None, description="play under this run id instead")


class DivergedError(ValueError):
    """The live DSO did what the recording has no answer for."""


@dataclass
class Followed:
    """What the live DSO published: each hour's clearing and each attempt's verdict."""

    cleared: dict[CueKey, SignalCleared] = field(default_factory=dict)
    verdicts: dict[tuple[int, int], bool] = field(default_factory=dict)
    sent: int = 0
    resent: int = 0


def timed(
    cues: Sequence[Cue], now: float, last: float, rate: float | None
) -> list[tuple[float, Line]]:
    """The lines of ``cues`` (whose DSO messages the new DSO has just published, at ``now``)
    with the monotonic time each is due: its recorded delay after its cue's DSO message
    divided by ``rate`` (at once with None), never before ``last`` (the last line queued) nor
    before the line recorded before it, so the recorded order is kept."""
    out = []
    for cue in cues:
        for line in cue.lines:
            delay = 0.0 if rate is None else (line.sample.log_time_ns - cue.at_ns) / 1e9 / rate
            last = max(last, now + delay)
            out.append((last, line))
    return out


@dataclass
class _Player:
    script: AgentScript
    session: zenoh.Session
    sel: Selection
    opts: FollowOptions
    logger: logging.Logger
    report: Callable[[str], None]
    out: Followed = field(default_factory=Followed)
    cursor: int = -1  # the last cue scheduled
    queue: deque[tuple[float, Line]] = field(default_factory=deque)
    publishers: dict[str, zenoh.Publisher] = field(default_factory=dict)
    matched: set[str] = field(default_factory=set)
    tokens: dict[str, zenoh.LivelinessToken] = field(default_factory=dict)
    answered: dict[tuple[str, CueKey], tuple[str, bytes]] = field(default_factory=dict)
    early: set[Line] = field(default_factory=set)  # token disappearances played before their cue

    def schedule(self, upto: int, now: float) -> None:
        """Every cue after the cursor up to ``upto``, queued from ``now`` (but the lines
        already played early)."""
        last = self.queue[-1][0] if self.queue else now
        rate = None if self.opts.max_speed else self.opts.rate
        cues = self.script.cues[self.cursor + 1 : upto + 1]
        self.queue.extend(
            item for item in timed(cues, now, last, rate) if item[1] not in self.early
        )
        self.cursor = max(self.cursor, upto)

    def gone_early(self, agent: str, k: int) -> None:
        """The new DSO still waits in cue ``k``'s slot for ``agent``, which never answered it
        in the recording: if its token went in the next cue, it went while the recorded DSO
        waited for it (the recorder wrote the change just after the DSO's next message), so
        it goes now, as it did then."""
        if k + 1 >= len(self.script.cues) or k + 1 <= self.cursor:
            return
        for line in self.script.cues[k + 1].lines:
            if line.agent == agent and line.sample.kind == "liveliness" and not line.sample.alive:
                if line not in self.early:
                    self.early.add(line)
                    self.send(line)
                return

    def send_due(self) -> None:
        while self.queue and self.queue[0][0] <= time.monotonic():
            self.send(self.queue.popleft()[1])

    def send(self, line: Line) -> None:
        s = line.sample
        key = self.sel.key(s.key)
        if s.kind == "liveliness":
            if s.alive and key not in self.tokens:
                self.tokens[key] = declare_token(self.session, key)
            elif not s.alive and key in self.tokens:
                self.tokens.pop(key).undeclare()
            self.out.sent += 1
            return
        payload = self.sel.payload(s.payload)
        if line.answers is not None:
            if (line.agent, line.answers) in self.answered:
                return  # a recorded re-send: the repeats of the new DSO ask for their own
            self.answered[(line.agent, line.answers)] = (key, payload)
        self.put(key, payload)
        self.out.sent += 1

    def put(self, key: str, payload: bytes) -> None:
        if key not in self.publishers:
            self.publishers[key] = declare_publisher(self.session, key)
        if key not in self.matched:
            wait_for_subscriber(self.publishers[key], MATCH_WAIT_S)
            self.matched.add(key)
        self.publishers[key].put(payload)

    def on_dso(self, msg: EpisodeStart | Signal) -> None:
        key = cue_key(msg)
        k = self.script.index.get(key)
        if k is None:
            raise DivergedError(
                f"the new DSO sent {type(msg).__name__} (episode {key[0]}, attempt {key[1]}, "
                f"t {key[2]}, start {key[3]}), which the recording does not have"
            )
        if isinstance(msg, EpisodeStart):
            rec = self.script.starts[(msg.episode, msg.attempt)]
            if not np.array_equal(msg.days, rec.days) or msg.seed != rec.seed:
                raise DivergedError(
                    f"episode {msg.episode}: the new DSO drew days {msg.days.tolist()} (seed "
                    f"{msg.seed}), the recording has {rec.days.tolist()} (seed {rec.seed}): "
                    "another run seed"
                )
        self.schedule(k, time.monotonic())
        if not isinstance(msg, Signal):
            return
        if msg.cleared is not None:
            self.out.cleared.setdefault((*key[:2], msg.t - 1, msg.start), msg.cleared)
        if msg.t == msg.horizon and (msg.episode, msg.attempt) not in self.out.verdicts:
            self.out.verdicts[(msg.episode, msg.attempt)] = msg.void
            self.report(
                f"episode {msg.episode} attempt {msg.attempt} cleared"
                f"{' (void)' if msg.void else ''}"
            )
        ask = key if msg.t < msg.horizon else (msg.episode, msg.attempt, msg.horizon, 0)
        for agent in msg.waiting_for:  # a repeat: answer as the agent would
            if (answer := self.answered.get((agent, ask))) is not None:
                self.put(*answer)
                self.out.resent += 1
            elif (agent, ask) not in self.script.answers:
                self.gone_early(agent, k)

    def close(self) -> None:
        for token in self.tokens.values():
            token.undeclare()
        for p in self.publishers.values():
            p.undeclare()


def follow_dso(
    script: AgentScript,
    session: zenoh.Session,
    opts: FollowOptions,
    logger: logging.Logger,
    done: Callable[[], bool],
    report: Callable[[str], None] = lambda _m: None,
) -> Followed:
    """Play ``script`` into the DSO on ``session`` until ``done()`` (the DSO has ended); the
    DSO's clearings. Raises :class:`DivergedError` when the DSO leaves the recorded protocol."""
    sel = Selection(script.meta.run, ReplayOptions(run=opts.run))
    player = _Player(script, session, sel, opts, logger, report)
    log_event(
        logger, "following the dso", run=sel.new_run, cues=len(script.cues),
        episodes=script.episodes, rate=opts.rate, max_speed=opts.max_speed,
    )  # fmt: skip
    with Inbox(session, logger) as inbox:
        inbox.subscribe(dso_messages(sel.new_run))
        try:
            player.schedule(0, time.monotonic())  # the opening cue: the agents' tokens
            while not done():
                due = player.queue[0][0] - time.monotonic() if player.queue else POLL_S
                item = inbox.next(max(0.0, min(POLL_S, due)))
                if isinstance(item, Received) and isinstance(item.message, EpisodeStart | Signal):
                    player.on_dso(item.message)
                player.send_due()
        finally:
            player.close()
    log_event(logger, "followed the dso", sent=player.out.sent, resent=player.out.resent)
    return player.out
