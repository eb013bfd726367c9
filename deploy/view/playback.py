"""``lcdm view FILE.mcap``: play a recording into the view with its recorded timing.

The DSO's messages (``dso/episode``, ``dso/signal``, ``dso/buses``) and its token
(``alive/dso``) are read with ``deploy.recording.format.RecordingReader`` and applied to a
``ViewState`` at their recorded log times (relative to the first sample), scaled by the rate;
pause stops the clock, seek moves it (backwards: the state is rebuilt from the start, which is
a pure replay of the payloads). At the end the clock stops on the last sample.

``--compare B.mcap`` shows a second recording of the same episodes beside the first (``lcdm
replay A --into dso --set ... --record B.mcap``: the what-if of a fresh DSO): ``Beside`` keeps
it at the protocol position of the first, the same (episode, attempt, hour), whatever either
run's timing was.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus_schema import BusResults, EpisodeStart, SchemaError, Signal, decode, keys
from deploy.recording.agent_script import CueKey
from deploy.recording.format import RecordingReader
from deploy.scenario.model import Scenario
from deploy.view.document import Document, Playback, Shown
from deploy.view.feeder import feeder_of
from deploy.view.server import Hub
from deploy.view.state import BEFORE, ViewState, position

TICK_S = 0.05
"""Longest sleep of the playback clock (a control is taken at once)."""


@dataclass(frozen=True)
class _Sample:
    offset_s: float  # log time after the recording's first sample
    key: str
    payload: bytes | None  # None: the DSO's token; ``alive`` says which way
    alive: bool = False


def dso_samples(path: Path, run: str) -> list[_Sample]:
    """The DSO's messages and token changes of ``run`` in a recording, in file order, timed
    from the first of them."""
    wanted = {keys.episode_key(run), keys.signal_key(run), keys.buses_key(run)}
    token = keys.alive_dso_key(run)
    out: list[_Sample] = []
    first: int | None = None
    for s in RecordingReader(path):
        put = s.kind == "put" and s.key in wanted
        if not put and not (s.kind == "liveliness" and s.key == token):
            continue
        first = s.log_time_ns if first is None else first
        offset = (s.log_time_ns - first) / 1e9
        out.append(_Sample(offset, s.key, s.payload if put else None, s.alive))
    return out


def _apply(state: ViewState, s: _Sample) -> None:
    """One recorded sample into ``state``: the DSO's token, or a payload."""
    if s.payload is None:
        state.set_dso_alive(s.alive)
    else:
        state.apply(s.key, s.payload)


@dataclass(frozen=True)
class Source:
    """A recording to show beside the played one: its DSO samples, run id and label."""

    samples: list[_Sample]
    run: str
    label: str


class Beside:
    """A second recording's state, kept at the protocol position the first one shows."""

    def __init__(self, source: Source, agent_ids: list[str], n_bus: int) -> None:
        self.samples, self.run_id, self.label = source.samples, source.run, source.label
        self.agent_ids, self.n_bus = agent_ids, n_bus
        self.at: list[CueKey] = []  # each sample's position (a token: its predecessor's)
        for s in self.samples:
            self.at.append(self.at[-1] if self.at else BEFORE)
            if s.payload is not None:
                try:
                    msg = decode(s.key, s.payload)
                except SchemaError:
                    continue
                if isinstance(msg, EpisodeStart | Signal | BusResults):
                    self.at[-1] = position(msg)
        self._reset()

    def _reset(self) -> None:
        self.state = ViewState(self.run_id, self.agent_ids, self.n_bus)
        self.applied = 0

    def follow(self, at: CueKey) -> Shown:
        """Apply every sample up to position ``at`` (rebuilt from the start for an earlier
        one) and stop before the first past it; what to show."""
        if self.applied and self.at[self.applied - 1] > at:
            self._reset()
        while self.applied < len(self.samples) and self.at[self.applied] <= at:
            _apply(self.state, self.samples[self.applied])
            self.applied += 1
        return Shown(label=self.label, state=self.state.snapshot())


class Player:
    """Plays ``samples`` into a fresh ``ViewState`` until ``stop``; controls from the page.
    ``beside``: a second recording shown at the same protocol position."""

    def __init__(
        self,
        samples: list[_Sample],
        run: str,
        scenario: Scenario,
        hub: Hub,
        stop: threading.Event,
        returns: Callable[[], dict[int, float]] = dict,
        label: str | None = None,
        beside: Source | None = None,
    ) -> None:
        self.samples, self.run_id, self.hub, self.stop = samples, run, hub, stop
        self.agent_ids = scenario.agent_ids
        self.feeder = feeder_of(scenario)
        self.returns = returns
        self.label = label
        n_bus = len(self.feeder.bus_names)
        self.beside = None if beside is None else Beside(beside, self.agent_ids, n_bus)
        self.duration_s = samples[-1].offset_s if samples else 0.0
        self.rate = 1.0
        self.playing = True
        self._base_pos, self._base_t = 0.0, time.monotonic()
        self._wake = threading.Condition()
        self._reset()
        hub.control = self.control

    def _reset(self) -> None:
        self.state = ViewState(self.run_id, self.agent_ids, len(self.feeder.bus_names))
        self.state.set_returns(self.returns())
        self.applied = 0  # samples[:applied] are in the state

    def position(self) -> float:
        if not self.playing:
            return self._base_pos
        pos = self._base_pos + (time.monotonic() - self._base_t) * self.rate
        return min(pos, self.duration_s)

    def _rebase(self, pos: float) -> None:
        self._base_pos, self._base_t = min(max(pos, 0.0), self.duration_s), time.monotonic()

    def control(self, body: dict[str, Any]) -> None:
        """``{"action": "play" | "pause" | "seek" | "rate", "value": ...}`` from the page."""
        action = body["action"]
        with self._wake:
            if action == "pause":
                self._rebase(self.position())
                self.playing = False
            elif action == "play":
                start = 0.0 if self.position() >= self.duration_s else self.position()
                self._rebase(start)
                self.playing = True
            elif action == "seek":
                value = float(body["value"])
                if not 0.0 <= value <= self.duration_s:
                    raise ValueError(f"seek: value {value} outside 0..{self.duration_s:.1f} s")
                self._rebase(value)
            elif action == "rate":
                value = float(body["value"])
                if not 0.0 < value <= 1000.0:
                    raise ValueError(f"rate: value {value} must be in (0, 1000]")
                self._rebase(self.position())
                self.rate = value
            else:
                raise ValueError(f"action: {action!r} is not play, pause, seek or rate")
            self._wake.notify_all()
        self._advance()

    def _advance(self) -> None:
        """Apply every sample up to the clock's position (rebuilding for a seek backwards)."""
        with self._wake:
            pos = self.position()
            if self.applied and self.samples[self.applied - 1].offset_s > pos:
                self._reset()
            while self.applied < len(self.samples) and self.samples[self.applied].offset_s <= pos:
                _apply(self.state, self.samples[self.applied])
                self.applied += 1
            if pos >= self.duration_s and self.playing:
                self._rebase(self.duration_s)
                self.playing = False
            doc = Document(
                source="recording",
                status=f"{'playing' if self.playing else 'paused'}: run {self.run_id}",
                feeder=self.feeder,
                state=self.state.snapshot(),
                label=self.label,
                beside=None if self.beside is None else self.beside.follow(self.state.at),
                playback=Playback(
                    position_s=pos,
                    duration_s=self.duration_s,
                    rate=self.rate,
                    playing=self.playing,
                ),  # fmt: skip
            )
        self.hub.publish(doc.encode())

    def run(self) -> None:
        """Play until ``stop``: sleep until the next sample is due (or a control), apply."""
        while not self.stop.is_set():
            self._advance()
            with self._wake:
                wait = TICK_S
                if self.playing and self.applied < len(self.samples):
                    due = (self.samples[self.applied].offset_s - self.position()) / self.rate
                    wait = min(max(due, 0.0), TICK_S)
                self._wake.wait(wait)
