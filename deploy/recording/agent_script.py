"""The agents' side of a recording, cut at the DSO's messages: what ``lcdm replay --into dso``
plays into a fresh DSO, and the clearings that DSO is compared with.

The DSO is the clock (docs/design.md#episode-protocol): every bid, Ready and token change an
agent sent answered the last DSO message it had seen. So the recording is read as a sequence
of *cues*, one per distinct DSO message (an ``EpisodeStart`` of (episode, attempt), a
``Signal`` of (episode, attempt, t, start); its repeats are not new cues), each holding the
agents' messages recorded after it and before the next cue, in recorded order: their bids
(``agent/*/bid``), Ready notes (``agent/*/ready``) and liveliness changes
(``alive/agent/*``). What came before the DSO's first message (the agents' tokens at start)
is the opening cue. A player sends a cue's messages once the new DSO has published that cue's
message, so a bid answers the new DSO's Signal of its hour whatever the new DSO's timing, and
an agent that was gone (killed) is gone at the same point of the protocol. Critics are left
out: the DSO does not hear them.

A token's change is placed where the recorder wrote it among the DSO's messages; the recorder
takes data and liveliness on two subscribers, so a change and a DSO message a few
milliseconds apart may be recorded in either order. The player takes a disappearance one cue
early when the new DSO is still waiting for that agent (``deploy.recording.follow``); an
appearance played one cue late costs the new DSO a rejoin wait. The clearing is the same.
A bid the DSO took goes in the cue of its own hour's Signal even when the recorder wrote it
after the signal that cleared it (``_to_their_hours``: played there, it came too late and was
imputed: 2 of 96 hours differed in one suite run of five).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from bus_schema import (
    Bid,
    EpisodeStart,
    Ready,
    SchemaError,
    Signal,
    SignalCleared,
    alive_agent_of,
    decode,
    parse_key,
)
from deploy.recording.format import Recorded, RecordingMeta, RecordingReader

EPISODE_START = -1
"""``t`` of an EpisodeStart's cue key: before hour 0."""

CueKey = tuple[int, int, int, int]
"""(episode, attempt, t, start) of a DSO message; t = EPISODE_START for an EpisodeStart."""


def cue_key(msg: EpisodeStart | Signal) -> CueKey:
    if isinstance(msg, EpisodeStart):
        return (msg.episode, msg.attempt, EPISODE_START, 0)
    return (msg.episode, msg.attempt, msg.t, msg.start)


@dataclass(frozen=True)
class Line:
    """One agent-side sample of a cue; ``answers`` names what a repeat would ask again: a
    bid's (episode, attempt, t, start) or a Ready's (episode, attempt, horizon, 0)."""

    sample: Recorded
    agent: str
    answers: CueKey | None = None


@dataclass
class Cue:
    """The agents' messages recorded after one DSO message (``key`` None: before the first)."""

    key: CueKey | None
    at_ns: int  # log time of the DSO message (the recording's first sample for the opening)
    lines: list[Line] = field(default_factory=list)


@dataclass
class AgentScript:
    """A recording read as cues, with what a fresh DSO needs to run it again."""

    meta: RecordingMeta
    cues: list[Cue]
    index: dict[CueKey, int]  # cue of each DSO message
    starts: dict[tuple[int, int], EpisodeStart]  # the first of each (episode, attempt)
    cleared: dict[CueKey, SignalCleared]  # (episode, attempt, t, start) of the hour cleared
    verdicts: dict[tuple[int, int], bool]  # (episode, attempt) -> void, from its last Signal
    agent_ids: list[str]
    episodes: int  # counted episodes 0..episodes-1, each recorded to its last Signal

    @property
    def first(self) -> EpisodeStart:
        return self.starts[min(self.starts)]

    @cached_property
    def answers(self) -> set[tuple[str, CueKey]]:
        """(agent, slot) of every bid and Ready recorded."""
        return {(ln.agent, ln.answers) for c in self.cues for ln in c.lines if ln.answers}


def _agent_line(sample: Recorded, horizon: int | None) -> Line | None:
    """The sample as an agent-side line, or None if it is not one (critics, DSO, others)."""
    if sample.kind == "liveliness":
        agent = alive_agent_of(sample.key)
        return Line(sample, agent) if agent is not None else None
    parsed = parse_key(sample.key)
    if sample.kind != "put" or parsed is None or parsed.kind not in ("bid", "ready"):
        return None
    assert parsed.agent_id is not None
    try:
        msg = decode(sample.key, sample.payload)
    except SchemaError:
        return Line(sample, parsed.agent_id)  # replayed as recorded: the DSO rejects it too
    if isinstance(msg, Bid):
        return Line(sample, parsed.agent_id, (msg.episode, msg.attempt, msg.t, msg.start))
    assert isinstance(msg, Ready)
    answers = None if horizon is None else (msg.episode, msg.attempt, horizon, 0)
    return Line(sample, parsed.agent_id, answers)


def _to_their_hours(
    cues: list[Cue],
    index: dict[CueKey, int],
    cleared: dict[CueKey, SignalCleared],
    agent_ids: list[str],
) -> None:
    """Move each bid the DSO took into the cue of its own hour's Signal: the recorder hears the
    agents and the DSO on different routes, so a taken bid can be written after the signal that
    cleared it, and played there it would reach the new DSO too late (imputed). A bid the DSO
    imputed stays where it was recorded (it was late)."""
    column = {a: j for j, a in enumerate(agent_ids)}
    for k, cue in enumerate(cues):
        kept = []
        for line in cue.lines:
            slot = line.answers
            home = index.get(slot) if slot is not None else None
            taken = (
                home is not None
                and slot in cleared  # a bid's slot (a Ready's is no cleared hour)
                and line.agent in column
                and not cleared[slot].imputed[:, column[line.agent]].any()
            )
            if taken and home is not None and home < k:
                cues[home].lines.append(line)
            else:
                kept.append(line)
        cue.lines = kept


def read_script(path: Path) -> AgentScript:
    """Read ``path`` into cues; ValueError if it holds no episode a fresh DSO could run."""
    reader = RecordingReader(path)
    meta = reader.read_meta()
    cues: list[Cue] = []
    index: dict[CueKey, int] = {}
    starts: dict[tuple[int, int], EpisodeStart] = {}
    cleared: dict[CueKey, SignalCleared] = {}
    verdicts: dict[tuple[int, int], bool] = {}
    agent_ids: list[str] | None = None
    horizon: int | None = None
    for sample in reader:
        if not cues:
            cues.append(Cue(None, sample.log_time_ns))
        parsed = parse_key(sample.key)
        if sample.kind == "put" and parsed is not None and parsed.kind in ("episode", "signal"):
            try:
                msg = decode(sample.key, sample.payload)
            except SchemaError:
                continue
            assert isinstance(msg, EpisodeStart | Signal)
            key = cue_key(msg)
            if key in index:
                continue  # a repeat
            index[key] = len(cues)
            cues.append(Cue(key, sample.log_time_ns))
            if isinstance(msg, EpisodeStart):
                starts[(msg.episode, msg.attempt)] = msg
                horizon = msg.horizon
            else:
                agent_ids = agent_ids or msg.agent_ids
                if msg.cleared is not None:
                    cleared[(msg.episode, msg.attempt, msg.t - 1, msg.start)] = msg.cleared
                if msg.t == msg.horizon:
                    verdicts[(msg.episode, msg.attempt)] = msg.void
            continue
        line = _agent_line(sample, horizon)
        if line is not None:
            cues[-1].lines.append(line)
    if not starts or agent_ids is None:
        raise ValueError(f"{path}: the recording holds no episode of the DSO")
    _to_their_hours(cues, index, cleared, agent_ids)
    first = starts[min(starts)]
    if first.episode != 0 or first.attempt != 0:
        raise ValueError(
            f"{path}: the recording starts at episode {first.episode}, attempt {first.attempt} "
            "(a resumed run): a fresh DSO starts at episode 0"
        )
    counted = sorted({e for (e, _), void in verdicts.items() if not void})
    episodes = next((k for k, e in enumerate(counted) if e != k), len(counted))
    if episodes == 0:
        raise ValueError(f"{path}: no episode was recorded to its last Signal")
    return AgentScript(meta, cues, index, starts, cleared, verdicts, agent_ids, episodes)
