"""What the page shows, built from the DSO's public messages alone (pure: no bus, no files).

``ViewState`` takes the payloads of ``dso/episode``, ``dso/signal`` and ``dso/buses`` in the
order they came (from the bus or a recording) and keeps the current attempt of the current
episode: the last cleared hour's DLMP, carbon intensity, demand and imputed flags at each agent
bus, the voltage, DLMP and intensity of every bus (``BusResults``), each agent's
emission so far in the episode (cleared demand x nodal intensity, summed over the hours, mean
over the episode's days: t/day, against its daily allowance), the feeder's lowest voltage, and
one row per finished episode (the team's emission; its return comes from the agents' metrics,
``set_returns``). A newer (episode, attempt) replaces the one in progress, as in every
process; a repeated Signal counts once; a payload the codec rejects is counted and dropped.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel

from bus_schema import BusResults, EpisodeStart, Message, SchemaError, Signal, decode
from deploy.recording.agent_script import CueKey, cue_key

BEFORE: CueKey = (-1, -1, -2, -1)
"""The protocol position before any DSO message."""


def position(msg: EpisodeStart | Signal | BusResults) -> CueKey:
    """Where a DSO message stands in the protocol, (episode, attempt, t, start) as
    ``deploy.recording.agent_script.cue_key``; the per-bus results of hour t stand with the
    Signal that carries hour t's clearing, Signal(t + 1)."""
    if isinstance(msg, BusResults):
        return (msg.episode, msg.attempt, msg.t + 1, msg.start)
    return cue_key(msg)


class EpisodeRow(BaseModel):
    """One finished episode (its last attempt): the team's emission and return per day."""

    episode: int
    attempt: int
    split: Literal["train", "eval"]
    void: bool
    emission_t: float
    return_usd: float | None = None


class BusValues(BaseModel):
    """Every bus's results of the last hour the DSO published them for (the network's bus
    order; mean over the days cleared)."""

    episode: int
    attempt: int
    t: int  # the hour (0-based) of the latest of them
    vm_pu: list[float | None]
    dlmp_usd_per_mwh: list[float | None]
    ci_t_per_mwh: list[float | None]


class Snapshot(BaseModel):
    """The page's state at one moment; lists over agents are in ``agent_ids`` order."""

    version: int
    run: str
    dso_alive: bool | None
    rejected: int
    episode: int | None
    attempt: int | None
    split: str | None
    days: list[int]
    horizon: int
    hour: int | None  # the last cleared hour (0-based) of the episode, None before the first
    hours_cleared: int  # distinct cleared (episode, attempt, hour, group) seen by the view
    agent_ids: list[str]
    dlmp_usd_per_mwh: list[float | None]  # mean over the days cleared in that hour
    ci_t_per_mwh: list[float | None]
    demand_mw: list[float | None]
    imputed: list[bool]
    emission_t: list[float]  # the episode so far, t/day
    v_pu_min: float | None
    buses: BusValues | None  # None: none published yet this attempt (or by this DSO)
    episodes: list[EpisodeRow]


def _mean_over_days(x: np.ndarray, ok: np.ndarray) -> list[float | None]:
    """Per column (agent or bus), the mean over the days ``ok`` of ``x`` [E, k]; None where no
    day is."""
    if not ok.any():
        return [None] * x.shape[1]
    return [float(v) for v in x[ok].mean(axis=0)]


class ViewState:
    """The view's state (see the module docstring), fed one payload at a time."""

    def __init__(self, run: str, agent_ids: list[str], n_bus: int | None = None) -> None:
        """``n_bus``: the network's buses (a BusResults of another width is rejected)."""
        self.run = run
        self.agent_ids = list(agent_ids)
        self.n_bus = n_bus
        self.at = BEFORE  # the furthest position taken (``position``)
        self.version = 0
        self.rejected = 0
        self.dso_alive: bool | None = None
        self.hours_cleared = 0
        self.episodes: dict[tuple[str, int], EpisodeRow] = {}  # by (split, episode)
        self._returns: dict[int, float] = {}
        self._begin(None, None, None, [], 24, None)

    def _begin(
        self,
        episode: int | None,
        attempt: int | None,
        split: str | None,
        days: list[int],
        horizon: int,
        groups: list[int] | None,
    ) -> None:
        e, a = len(days), len(self.agent_ids)
        self.episode, self.attempt, self.split = episode, attempt, split
        self.days, self.horizon = days, horizon
        self.starts = [0] if groups is None else [int(s) for s in np.cumsum([0, *groups[:-1]])]
        self.hour: int | None = None
        self.seen: set[tuple[int, int]] = set()  # (t, start) of the Signals taken
        self.last = {
            name: np.full((e, a), np.nan) for name in ("dlmp", "ci", "demand")
        }  # the last cleared values of each day
        self.cleared = np.zeros(e, dtype=bool)  # days whose last hour cleared
        self.imputed = np.zeros((e, a), dtype=bool)
        self.emission = np.zeros((e, a))
        self.v_pu_min: float | None = None
        self.bus_last: dict[str, np.ndarray] = {}  # [E, B] each, once a BusResults came
        self.bus_cleared = np.zeros(e, dtype=bool)
        self.bus_t: int | None = None

    def _grow(self, n_days: int) -> None:
        """Room for ``n_days`` days (a view that joined mid-episode learns E from the Signals)."""
        e = self.cleared.shape[0]
        if n_days <= e:
            return
        pad = n_days - e
        for arrays in (self.last, self.bus_last):
            for name, x in arrays.items():
                arrays[name] = np.vstack([x, np.full((pad, x.shape[1]), np.nan)])
        self.cleared = np.concatenate([self.cleared, np.zeros(pad, dtype=bool)])
        self.bus_cleared = np.concatenate([self.bus_cleared, np.zeros(pad, dtype=bool)])
        self.imputed = np.vstack([self.imputed, np.zeros((pad, self.imputed.shape[1]), bool)])
        self.emission = np.vstack([self.emission, np.zeros((pad, self.emission.shape[1]))])

    def _newer(self, episode: int, attempt: int) -> bool:
        return self.episode is None or (episode, attempt) > (self.episode, self.attempt or 0)

    def apply(self, key: str, payload: bytes) -> None:
        """Take one payload of ``dso/episode``, ``dso/signal`` or ``dso/buses`` (a
        recording's); one the codec rejects is counted and dropped."""
        try:
            msg = decode(key, payload)
        except SchemaError:
            self.rejected += 1
            self.version += 1
            return
        self.take(msg)

    def take(self, msg: Message) -> None:
        """Take one decoded message (the bus's, through ``bus_schema.inbox.Inbox``); anything
        but an EpisodeStart, a Signal or BusResults is counted as rejected."""
        if isinstance(msg, EpisodeStart | Signal | BusResults):
            self.at = max(self.at, position(msg))
        if isinstance(msg, EpisodeStart):
            if self._newer(msg.episode, msg.attempt):
                self._begin(
                    msg.episode, msg.attempt, msg.split, msg.days.tolist(), msg.horizon,
                    msg.group_sizes,
                )  # fmt: skip
        elif isinstance(msg, Signal):
            self._signal(msg)
        elif isinstance(msg, BusResults):
            self._buses(msg)
        else:
            self.rejected += 1
        self.version += 1

    def _signal(self, msg: Signal) -> None:
        if self._newer(msg.episode, msg.attempt):  # joined mid-episode: no EpisodeStart seen
            self._begin(msg.episode, msg.attempt, None, [], msg.horizon, None)
        if (msg.episode, msg.attempt) != (self.episode, self.attempt):
            return  # an older attempt's Signal
        if msg.agent_ids != self.agent_ids:
            self.rejected += 1
            return
        if (msg.t, msg.start) in self.seen:
            return  # a repeat
        self.seen.add((msg.t, msg.start))
        if msg.start not in self.starts:
            self.starts.append(msg.start)
        c = msg.cleared
        if c is not None:
            rows = slice(msg.start, msg.start + c.demand_mw.shape[0])
            self._grow(rows.stop)
            ok = ~c.not_cleared
            self.hours_cleared += 1
            self.hour = max(self.hour if self.hour is not None else -1, msg.t - 1)
            self.cleared[rows] = ok
            for name, x in (("dlmp", c.dlmp_usd_per_mwh), ("ci", c.ci_t_per_mwh)):
                self.last[name][rows] = x
            self.last["demand"][rows] = c.demand_mw
            self.imputed[rows] = c.imputed
            self.emission[rows] += np.where(ok[:, None], c.demand_mw * c.ci_t_per_mwh, 0.0)
            self.v_pu_min = float(c.v_pu_min[ok].min()) if ok.any() else None
        if msg.t == msg.horizon and all((msg.horizon, s) in self.seen for s in self.starts):
            assert self.episode is not None and self.attempt is not None
            self.episodes[(self.split or "train", self.episode)] = EpisodeRow(
                episode=self.episode,
                attempt=self.attempt,
                split=self.split or "train",
                void=msg.void,
                emission_t=float(self.emission.mean(axis=0).sum()) if self.cleared.size else 0.0,
                return_usd=self._returns.get(self.episode) if self.split != "eval" else None,
            )

    def _buses(self, msg: BusResults) -> None:
        if self._newer(msg.episode, msg.attempt):  # joined mid-episode
            self._begin(msg.episode, msg.attempt, None, [], 24, None)
        if (msg.episode, msg.attempt) != (self.episode, self.attempt):
            return  # an older attempt's
        n_bus = msg.vm_pu.shape[1]
        if self.n_bus is not None and n_bus != self.n_bus:
            self.rejected += 1  # another network's
            return
        rows = slice(msg.start, msg.start + msg.n_envs)
        self._grow(rows.stop)
        if not self.bus_last:
            e = self.cleared.shape[0]
            self.bus_last = {n: np.full((e, n_bus), np.nan) for n in ("vm", "dlmp", "ci")}
        for name, x in (("vm", msg.vm_pu), ("dlmp", msg.dlmp_usd_per_mwh),
                        ("ci", msg.ci_t_per_mwh)):  # fmt: skip
            self.bus_last[name][rows] = x
        self.bus_cleared[rows] = ~msg.not_cleared
        self.bus_t = max(self.bus_t if self.bus_t is not None else -1, msg.t)

    def new_phase(self, run: str) -> None:
        """Follow another phase's run (the evaluation after training: its episodes count from
        0 again); the finished episodes stay."""
        self.run = run
        self.dso_alive = None
        self.at = BEFORE
        self._begin(None, None, None, [], 24, None)
        self.version += 1

    def set_dso_alive(self, alive: bool) -> None:
        self.dso_alive = alive
        self.version += 1

    def set_returns(self, returns: dict[int, float]) -> None:
        """The team's return per training episode ($/day, the agents' metrics files)."""
        if returns == self._returns:
            return
        self._returns = dict(returns)
        for row in self.episodes.values():
            if row.split == "train":
                row.return_usd = self._returns.get(row.episode)
        self.version += 1

    def _bus_values(self) -> BusValues | None:
        if self.bus_t is None:
            return None
        assert self.episode is not None and self.attempt is not None
        b, ok = self.bus_last, self.bus_cleared
        return BusValues(
            episode=self.episode,
            attempt=self.attempt,
            t=self.bus_t,
            vm_pu=_mean_over_days(b["vm"], ok),
            dlmp_usd_per_mwh=_mean_over_days(b["dlmp"], ok),
            ci_t_per_mwh=_mean_over_days(b["ci"], ok),
        )

    def snapshot(self) -> Snapshot:
        last, ok = self.last, self.cleared
        return Snapshot(
            version=self.version,
            run=self.run,
            dso_alive=self.dso_alive,
            rejected=self.rejected,
            episode=self.episode,
            attempt=self.attempt,
            split=self.split,
            days=self.days,
            horizon=self.horizon,
            hour=self.hour,
            hours_cleared=self.hours_cleared,
            agent_ids=self.agent_ids,
            dlmp_usd_per_mwh=_mean_over_days(last["dlmp"], ok),
            ci_t_per_mwh=_mean_over_days(last["ci"], ok),
            demand_mw=_mean_over_days(last["demand"], ok),
            imputed=[bool(v) for v in self.imputed.any(axis=0)],
            emission_t=[float(v) for v in self.emission.mean(axis=0)]
            if ok.size
            else [0.0] * len(self.agent_ids),
            v_pu_min=self.v_pu_min,
            buses=self._bus_values(),
            episodes=[
                self.episodes[k]
                for k in sorted(self.episodes, key=lambda k: (k[0] != "train", k[1]))
            ],
        )
