"""Re-clear a recorded run and compare with the prices it published (``lcdm verify``).

Every hour of the recording is cleared again from the recorded bids, with the DSO's own code:
``dso_service.market.BidBook`` for the bids it takes and the imputation of missing ones, and
``clear_hour`` for the OPF, DLMP and carbon intensity; the DSO's private inputs come from
its own data (the network and profiles in ``dso_service``), so this is run by whoever holds
the DSO's data. The result of hour t is compared with what ``Signal(t + 1).cleared`` carried.

Which bids the DSO took is read off the recording the way the DSO takes them: the bids of
(episode, attempt, t) that arrived after ``Signal(t)`` and before ``Signal(t + 1)`` of the same
group of days (``start``; one group of all E days unless the DSO clears in groups), the first
valid one of each agent, cut to the agent's connection limit as the DSO cuts it. Repeats of a
Signal or an EpisodeStart (the DSO re-publishes them while bids are missing) are read once. A
DSO that runs an episode again (a new attempt: restarted mid-episode, or a void attempt) runs
it from the bid book of its last checkpoint, so a new attempt restores the book as it was when
the episode's first attempt started. Differences are relative to the largest magnitude of
the recorded or re-cleared values that hour (``deploy.recording.compare.difference``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from bus_schema import Bid, EpisodeStart, SchemaError, Signal, decode, parse_key
from bus_schema.keys import ParsedKey
from deploy.recording.compare import difference
from deploy.recording.format import RecordingReader
from deploy.scenario.model import load_scenario
from dso_service.grid import Grid, load_grid
from dso_service.market import BidBook, clear_hour, hour_inputs
from dso_service.opf import OPFSolver
from dso_service.opf_choice import make_opf
from dso_service.opf_paths import OPFPath
from dso_service.profiles import Profiles, load_profiles

TOLERANCE = 1e-6


class HourCheck(BaseModel):
    """One re-cleared hour against the recorded signal."""

    episode: int
    t: int
    start: int = Field(0, description="first day of the group of days cleared (0: all E)")
    dlmp_rel: float = Field(description="max |DLMP difference| / max |DLMP| of either")
    ci_rel: float = Field(description="max |intensity difference| / max |intensity| of either")
    demand_abs_mw: float = Field(description="max |demand taken - recorded cleared demand|")
    imputed_differs: int = Field(description="(day, agent) cells whose imputed flag differs")


class VerifyReport(BaseModel):
    file: str
    scenario: str
    tolerance: float
    hours: list[HourCheck]
    unmatched_hours: int = Field(description="hours whose next signal is not in the file")

    @property
    def worst_dlmp_rel(self) -> float:
        return max((h.dlmp_rel for h in self.hours), default=0.0)

    @property
    def worst_ci_rel(self) -> float:
        return max((h.ci_rel for h in self.hours), default=0.0)

    @property
    def ok(self) -> bool:
        return bool(self.hours) and max(self.worst_dlmp_rel, self.worst_ci_rel) <= self.tolerance


Slot = tuple[int, int, int, int]
"""(episode, attempt, t, start)."""


def _decoded(path: Path, kinds: tuple[str, ...]) -> Iterator[tuple[str, ParsedKey, Any]]:
    """Every put of ``kinds`` (key kinds, "episode" among them) that decodes, with the array
    shapes of the recording's first EpisodeStart (what the DSO rejects is skipped)."""
    n_envs: int | None = None
    groups: dict[int, int] | None = None
    for sample in RecordingReader(path):
        parsed = parse_key(sample.key)
        if sample.kind != "put" or parsed is None or parsed.kind not in kinds:
            continue
        try:
            msg = decode(sample.key, sample.payload, n_envs=n_envs, groups=groups)
        except SchemaError:
            continue  # the DSO rejects it too
        if isinstance(msg, EpisodeStart) and n_envs is None:
            n_envs, groups = msg.n_envs, dict(msg.groups)
        yield sample.key, parsed, msg


def _recorded_bids(path: Path, limit_mw: dict[str, float]) -> dict[Slot, dict[str, np.ndarray]]:
    """Each agent's first recorded bid per slot, cut to its connection limit as the DSO cuts
    it, wherever it lies in the recording."""
    bids: dict[Slot, dict[str, np.ndarray]] = {}
    for _, parsed, msg in _decoded(path, ("episode", "bid")):
        if isinstance(msg, Bid) and parsed.agent_id in limit_mw:
            hour = bids.setdefault((msg.episode, msg.attempt, msg.t, msg.start), {})
            if parsed.agent_id not in hour:
                hour[parsed.agent_id] = np.minimum(msg.demand_mw, limit_mw[parsed.agent_id])
    return bids


def verify(
    path: Path,
    scenario: str,
    tolerance: float = TOLERANCE,
    progress: Callable[[str], None] = lambda _m: None,
    opf_path: OPFPath = "fast",
) -> VerifyReport:
    """Re-clear every recorded hour of ``path`` (a run of ``scenario``) on the OPF path the
    DSO cleared it on."""
    scn = load_scenario(scenario)
    grid = load_grid(scn.network)
    opf = make_opf(grid, opf_path)
    profiles = load_profiles()
    agent_bus = np.array([grid.bus_index(a) for a in scn.agent_ids])
    limit_mw = {a.agent_id: a.connection_limit_mw for a in scn.agents}
    all_bids = _recorded_bids(path, limit_mw)
    days: dict[tuple[int, int], np.ndarray] = {}  # (episode, attempt) -> its days
    starts: dict[int, dict] = {}  # episode -> the bid book at its first attempt's start
    seen: set[Slot] = set()  # signals read: (episode, attempt, t, start)
    pending: set[Slot] = set()  # slots signalled, not yet cleared
    book: BidBook | None = None
    groups: dict[int, int] | None = None
    checks: list[HourCheck] = []
    unmatched = 0
    for key, _, msg in _decoded(path, ("episode", "signal")):
        if isinstance(msg, EpisodeStart):
            run = (msg.episode, msg.attempt)
            if run in days:
                continue  # a repeat
            if book is None:
                groups = dict(msg.groups)
                book = BidBook(scn.agent_ids, msg.n_envs, msg.horizon)
            if msg.episode in starts:
                book.load_state(starts[msg.episode])
            else:
                starts[msg.episode] = book.state()
            days[run] = msg.days
            unmatched += len([k for k in pending if k[0] == msg.episode])
            pending = {k for k in pending if k[0] != msg.episode}
        elif isinstance(msg, Signal) and book is not None and (msg.episode, msg.attempt) in days:
            run = (msg.episode, msg.attempt)
            if (*run, msg.t, msg.start) in seen:
                continue  # a repeat
            seen.add((*run, msg.t, msg.start))
            if msg.agent_ids != scn.agent_ids:
                raise ValueError(
                    f"{key}: agent_ids {msg.agent_ids} differ from scenario "
                    f"{scenario}'s {scn.agent_ids}"
                )
            slot = (*run, msg.t - 1, msg.start)
            if msg.t > 0 and slot in pending and msg.cleared is not None:
                pending.discard(slot)
                # the bids the DSO took, by its own verdict (the recorder may write a bid it
                # took after the signal that cleared it: they come from different publishers)
                taken = ~msg.cleared.imputed.any(axis=0)
                offered = all_bids.get(slot, {})
                bids = {a: offered[a] for a, ok in zip(scn.agent_ids, taken, strict=True)
                        if ok and a in offered}  # fmt: skip
                checks.append(
                    _check(opf, grid, profiles, agent_bus, scn.agent_power_factor, book,
                           days[run], msg, bids)
                )  # fmt: skip
                if msg.t == msg.horizon and groups and msg.start == max(groups):
                    h = [c for c in checks if c.episode == msg.episode]
                    progress(
                        f"episode {msg.episode}: {len(h)} hours, worst DLMP "
                        f"{max(c.dlmp_rel for c in h):.2e}, intensity "
                        f"{max(c.ci_rel for c in h):.2e} (relative)"
                    )
            if msg.t < msg.horizon:
                pending.add((*run, msg.t, msg.start))
    unmatched += len(pending)
    return VerifyReport(
        file=str(path),
        scenario=scenario,
        tolerance=tolerance,
        hours=checks,
        unmatched_hours=unmatched,
    )


def _check(
    opf: OPFSolver,
    grid: Grid,
    profiles: Profiles,
    agent_bus: np.ndarray,
    power_factor: float,
    book: BidBook,
    days: np.ndarray,
    signal: Signal,
    bids: dict[str, np.ndarray],
) -> HourCheck:
    """Clear hour ``signal.t - 1`` of the signal's group of days from ``bids`` as the DSO did
    and compare with ``signal``."""
    t, start = signal.t - 1, signal.start
    size = signal.n_envs
    book.open_hour(t, start, size)
    for agent_id, demand_mw in bids.items():
        book.offer(agent_id, demand_mw, t, start)
    demand, imputed = book.close_hour(t, start)
    inputs = hour_inputs(grid, profiles, days[start : start + size], t)
    cleared = clear_hour(opf, grid, inputs, agent_bus, demand, power_factor)
    rec = signal.cleared
    assert rec is not None
    return HourCheck(
        episode=signal.episode,
        t=t,
        start=start,
        dlmp_rel=difference(cleared.dlmp_usd_per_mwh, rec.dlmp_usd_per_mwh).rel,
        ci_rel=difference(cleared.ci_t_per_mwh, rec.ci_t_per_mwh).rel,
        demand_abs_mw=float(np.max(np.abs(demand - rec.demand_mw))),
        imputed_differs=int(np.sum(imputed != rec.imputed)),
    )
