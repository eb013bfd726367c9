"""The DSO process: the clock of every episode (docs/design.md#episode-protocol), wired to the bus.

Per attempt of an episode: publish EpisodeStart, then for t = 0..T and each group of days
publish Signal(t) (cleared results of hour t-1, forecast for hour t), collect the expected
agents' bids for the group's hour t, re-publishing the Signal to those still missing (a lost
bid or signal costs a short retry, not the deadline), impute what the deadline leaves missing,
and clear the group's days in one OPF call (``DSOConfig.opf``: by default the fast path, one
problem per day on ``opf_threads`` threads). After hour T-1 decide whether the attempt
counts (``Timing.void_imputed_share``), say so in the last Signal, and wait for the Ready of the
agents still in it. All the physics is in ``market``, who is waited for in ``attendance``; this
file only moves bytes and keeps time.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
import zenoh

from bus_schema import (
    ANY_AGENT,
    MAX_DEMAND_MW,
    Bid,
    BusResults,
    EpisodeStart,
    Forecast,
    Ready,
    Signal,
    SignalCleared,
    agent_of,
    alive_agent_key,
    alive_agent_of,
    alive_dso_key,
    bid_key,
    buses_key,
    encode,
    episode_key,
    ready_key,
    signal_key,
)
from bus_schema.fault_gates import Gatekeeper
from bus_schema.faults import Injector
from bus_schema.inbox import Inbox, Liveliness, Received
from bus_schema.jsonlog import log_event, setup_logging
from bus_schema.process_main import EXIT_GAVE_UP
from bus_schema.scalars import Scalars
from bus_schema.session import Bus, declare_publisher, declare_token, wait_for_subscriber
from bus_schema.timing import Deadline
from dso_service.attendance import Attendance
from dso_service.config import DSOConfig
from dso_service.days import draw_episode
from dso_service.grid import load_grid
from dso_service.grid_changes import changed_grid
from dso_service.market import (
    BidBook,
    HourInputs,
    MarketClearing,
    clear_hour,
    groups_of,
    hour_inputs,
    rows,
)
from dso_service.opf_choice import make_opf
from dso_service.profiles import load_profiles
from dso_service.results import hour_result, write_result
from dso_service.state import load_state, save_state

MAX_VOID_EPISODES = 3
"""The DSO gives up (exit ``EXIT_GAVE_UP``, not restarted) after this many void attempts in a
row in which some agent bid."""
MAX_EMPTY_ATTEMPTS = 5
"""... or after this many attempts in a row in which no agent bid at all (each after a rejoin
wait for every absent agent)."""
RETRY_MIN_S = 0.01
"""Shortest wait before a Signal is re-published to the agents whose bid is missing (a clean
slot's last bid comes 4-8 ms after its Signal on ieee33, E = 2; a needless repeat costs one
re-sent bid, which the book ignores)."""
RETRY_MAX_S = 0.5
"""Longest wait between two re-publications (they back off by doubling up to it)."""
LIVELINESS_REFRESH_S = 1.0
"""While the DSO waits for agents to be live, how often it asks for the alive tokens again (a
lost appearance cost the whole start deadline: 120 s with 30% of liveliness changes dropped)."""
READY_RETRY_S = 1.0
"""Wait between two re-publications of the last Signals to agents whose Ready is missing (an
agent learns for a while before it says Ready)."""


@dataclass
class Slot:
    """One open bid slot: hour ``t`` of the group of days beginning at ``signal.start``, the
    Signal that opened it (re-published with ``waiting_for`` while bids are missing)."""

    signal: Signal
    opened: float = field(default_factory=time.monotonic)


@dataclass
class Publishers:
    episode: zenoh.Publisher
    signal: zenoh.Publisher
    buses: zenoh.Publisher  # for whoever listens (view, recorder): never waited for


@dataclass
class Attempt:
    """What one attempt of an episode adds up while it runs."""

    start: EpisodeStart
    void_share: float  # Timing.void_imputed_share
    imputed: int = 0  # agent-hours imputed (per group of days)
    slots: int = 0  # agent-hours in all
    opf_s: float = 0.0  # time clearing
    bids_s: float = 0.0  # time waiting for each slot's last bid
    ready_s: float = 0.0  # time from the last Signals to the last Ready (agents learning)
    retries: int = 0  # signals re-published
    aborted: bool = False  # no agent left to wait for
    taken: set[tuple[str, int, int]] = field(default_factory=set)  # (agent, t, start) bid

    @property
    def void(self) -> bool:
        """Aborted, or more than ``void_share`` of its agent-hours (agents x hours x groups of
        days) imputed: run again, learnt from by nobody."""
        return self.aborted or self.imputed > self.void_share * self.slots


class DSOService:
    def __init__(self, cfg: DSOConfig) -> None:
        self.cfg = cfg
        self.logger = setup_logging("dso", cfg.log_file)
        self.scalars = Scalars(cfg.tensorboard_dir, self.logger)
        self.grid = changed_grid(load_grid(cfg.network), cfg.grid_changes)
        self.opf = make_opf(self.grid, cfg.opf, cfg.opf_threads)
        self.profiles = load_profiles()
        self.agent_bus = np.array([self.grid.bus_index(a) for a in cfg.agent_ids])
        self.state = load_state(cfg.state_dir, cfg.seed)
        self.rng = np.random.default_rng()
        self.gatekeeper = Gatekeeper(cfg.fault_gates) if cfg.fault_gates else None
        self.rng.bit_generator.state = self.state.rng
        self.book = BidBook(cfg.agent_ids, cfg.n_envs, cfg.horizon)
        if self.state.bid_book is not None:
            self.book.load_state(self.state.bid_book)
        self.attendance = Attendance(cfg.agent_ids)
        self.limit_mw = np.array(
            [cfg.connection_limit_mw.get(a, MAX_DEMAND_MW) for a in cfg.agent_ids]
        )
        self.groups = groups_of(cfg.n_envs, cfg.clear_groups)  # (start, size) of each
        self.bid_latency_s: float | None = None  # estimate of a slot's time to its last bid

    # --- bus plumbing -------------------------------------------------------------------
    def _handle(self, item: Received | Liveliness | None) -> Received | None:
        """Track liveliness; pass messages through."""
        if isinstance(item, Liveliness):
            agent_id = alive_agent_of(item.key)
            if agent_id in self.cfg.agent_ids:
                self.attendance.token(agent_id, item.alive)
                log_event(self.logger, "agent liveliness", agent=agent_id, alive=item.alive)
            return None
        return item

    def _next(self, inbox: Inbox, deadline: Deadline, until: float = math.inf) -> Received | None:
        """The next message before ``deadline`` (and the monotonic time ``until``), liveliness
        handled on the way."""
        timeout_s = min(deadline.at, until) - time.monotonic()
        return self._handle(inbox.next(deadline.waiting(timeout_s)))

    def _left(self, deadline: Deadline) -> float:
        """Seconds left before ``deadline``; a stall of this process (stopped) is logged."""
        left = deadline.left()
        if deadline.last_stall_s:
            stall = round(deadline.last_stall_s, 3)
            log_event(self.logger, "dso stalled", logging.WARNING, stalled_s=stall)
        return left

    def _wait_for_agents(self, inbox: Inbox, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` until every agent is live, except those that already cost a
        wait in their current absence; say who is live whenever someone was missing."""
        if not self.attendance.to_rejoin():
            return
        deadline = Deadline(timeout_s)
        refresh_at = time.monotonic() + LIVELINESS_REFRESH_S
        while self.attendance.to_rejoin() and self._left(deadline) > 0:
            self._next(inbox, deadline, refresh_at)
            if time.monotonic() >= refresh_at:  # a token's appearance may have been lost
                inbox.refresh_liveliness()
                refresh_at = time.monotonic() + LIVELINESS_REFRESH_S
        missing = sorted(self.attendance.to_rejoin())
        self.attendance.rejoin_waited(missing)
        log_event(
            self.logger,
            "agents live",
            level=logging.WARNING if missing else logging.INFO,
            live=sorted(self.attendance.live()),
            missing=missing,
        )

    def _await_return(self, inbox: Inbox, run: Attempt, t: int) -> None:
        """Every agent's token went at once: most likely this process's own link went (a
        router restart, this process stopped), and they come back together. Give them one
        bid deadline to return before the attempt goes on without them."""
        deadline = Deadline(self.cfg.timing.bid_deadline_s)
        log_event(self.logger, "every agent gone: waiting for them to return", t=t)
        while not self.attendance.live() and self._left(deadline) > 0:
            item = self._next(inbox, deadline, time.monotonic() + 0.5)
            if item is not None:
                self._take(item, run, t)

    def _retry_after(self, k: int) -> float:
        """Wait before the k-th re-publication of a slot's Signal (k = 0: the first): twice
        the usual time to a slot's last bid (before any slot is timed, RETRY_MAX_S / 4),
        doubling, within RETRY_MIN_S..RETRY_MAX_S."""
        usual = RETRY_MAX_S / 4 if self.bid_latency_s is None else self.bid_latency_s
        base = min(max(RETRY_MIN_S, 2.0 * usual), RETRY_MAX_S)
        return min(base * 2.0**k, RETRY_MAX_S)

    def _missing_bids(self, slot: Slot, agent_ids: set[str]) -> set[str]:
        return {a for a in agent_ids if not self.book.has(a, slot.signal.t, slot.signal.start)}

    def _collect_bids(self, inbox: Inbox, pubs: Publishers, run: Attempt, slot: Slot) -> None:
        """Take bids for ``slot`` until every expected agent has bid or the deadline passes;
        bids for the other open slots are taken on the way.

        While bids are missing the slot's Signal is re-published naming the missing agents
        (an agent that has bid re-sends its bid; one that lost the Signal steps it now), and
        at hour 0 the EpisodeStart with it. If every agent's token goes at once, they get one
        bid deadline to return. An agent that lets the deadline pass is late: not
        waited for again until it bids in time (a stopped agent costs one deadline, not one
        per hour), though the repeats still name it, so its lost bids are sent again while
        others are awaited. A bid above the agent's connection limit is cut to it (the excess
        logged). The usual time to a slot's last bid is learnt from the bids that came before
        the first repeat.
        """
        t, start = slot.signal.t, slot.signal.start
        deadline = Deadline(self.cfg.timing.bid_deadline_s)
        retries = 0
        next_retry = slot.opened + self._retry_after(0)
        last_fresh: float | None = None  # when the last bid came before any repeat
        awaited = False
        while True:
            if not self.attendance.live() and not awaited:
                awaited = True
                self._await_return(inbox, run, t)
                deadline.left()  # the return wait was no stall
            if not (missing := self._missing_bids(slot, self.attendance.expected())):
                break
            if self._left(deadline) <= 0:
                self.attendance.missed(missing)
                log_event(
                    self.logger,
                    "bid deadline passed",
                    logging.WARNING,
                    episode=run.start.episode,
                    attempt=run.start.attempt,
                    t=t,
                    start=start,
                    missing=sorted(missing),
                )
                break
            if (now := time.monotonic()) >= next_retry:
                if t == 0:
                    pubs.episode.put(encode(run.start))
                late = self._missing_bids(slot, self.attendance.late())
                repeat = slot.signal.model_copy(update={"waiting_for": sorted(missing | late)})
                pubs.signal.put(encode(repeat))
                run.retries += 1
                retries += 1
                next_retry = now + self._retry_after(retries)
            item = self._next(inbox, deadline, next_retry)
            if item is not None:
                before = len(missing)
                self._take(item, run, t)
                if retries == 0 and len(self._missing_bids(slot, missing)) < before:
                    last_fresh = time.monotonic() - slot.opened  # a bid before any repeat
        if retries == 0:
            last_fresh = time.monotonic() - slot.opened
        if last_fresh is not None:  # the first slot's time, then a running mean
            was = last_fresh if self.bid_latency_s is None else self.bid_latency_s
            self.bid_latency_s = was + 0.2 * (last_fresh - was)

    def _take(self, item: Received, run: Attempt, t: int) -> None:
        """A message while collecting bids or Ready: a bid is offered, a withdrawal noted."""
        agent_id = agent_of(item.key)
        if agent_id not in self.cfg.agent_ids:
            return
        msg = item.message
        current = (msg.episode, msg.attempt) == (run.start.episode, run.start.attempt)
        if isinstance(msg, Ready) and current and msg.withdrawn:
            self.attendance.withdrew(agent_id)
            log_event(self.logger, "agent withdrew", agent=agent_id, episode=msg.episode, t=t)
        elif isinstance(msg, Bid):
            self._take_bid(msg, agent_id, run, t)

    def _take_bid(self, bid: Bid, agent_id: str, run: Attempt, t: int) -> None:
        """Offer a bid to its open slot of the attempt (``t``: the hour being collected)."""
        episode, attempt = run.start.episode, run.start.attempt
        current = (bid.episode, bid.attempt) == (episode, attempt)
        if current:
            self.attendance.bid(agent_id, self.book.is_open(bid.t, bid.start), bid.t)
        if not current or not self.book.is_open(bid.t, bid.start):
            if current and (agent_id, bid.t, bid.start) in run.taken:
                why = "duplicate"  # a re-sent copy (answering a repeat) after its hour closed
            elif (bid.episode, bid.attempt, bid.t) < (episode, attempt, t):
                why = "late: its hour has closed"
            else:
                why = "early"
            log_event(
                self.logger,
                f"bid ignored ({why})",
                agent=agent_id,
                bid_episode=bid.episode,
                bid_attempt=bid.attempt,
                bid_t=bid.t,
                bid_start=bid.start,
                episode=episode,
                t=t,
            )
            return
        limit = float(self.limit_mw[self.cfg.agent_ids.index(agent_id)])
        demand = bid.demand_mw
        if demand.max() > limit:
            log_event(
                self.logger,
                "bid over the connection limit: excess rejected",
                logging.WARNING,
                agent=agent_id,
                episode=episode,
                t=t,
                bid_mw=float(demand.max()),
                limit_mw=limit,
            )
            demand = np.minimum(demand, limit)
        if self.book.offer(agent_id, demand, bid.t, bid.start):
            run.taken.add((agent_id, bid.t, bid.start))
        else:
            log_event(
                self.logger,
                "bid ignored (duplicate)",
                agent=agent_id,
                episode=episode,
                t=bid.t,
                start=bid.start,
            )

    def _wait_ready(
        self, inbox: Inbox, pubs: Publishers, run: Attempt, last: list[Signal]
    ) -> set[str]:
        """Ready from every agent still expected after the last hour; the last Signals are
        re-published every READY_RETRY_S to those missing (a lost Signal or Ready costs that).

        Waited for: the agents in the attempt (expected, or gone after they bid in it: a gone
        one is waited for again if it comes back, and a restarted process withdraws). One
        whose token disappears, or that withdraws, is dropped at once; if every token went at
        once, they get one bid deadline to return.
        """
        expected = self.attendance.expected() | self.attendance.gone(self.attendance.took_part)
        ready: set[str] = set()
        deadline = Deadline(self.cfg.timing.ready_deadline_s)
        next_retry = time.monotonic() + READY_RETRY_S
        awaited = False
        while True:
            missing = (expected & self.attendance.expected()) - ready
            if not missing and not awaited and not self.attendance.live():
                awaited = True
                self._await_return(inbox, run, self.cfg.horizon)
                deadline.left()  # the return wait was no stall
                missing = (expected & self.attendance.expected()) - ready
            if not missing:
                break
            if self._left(deadline) <= 0:
                log_event(
                    self.logger,
                    "ready deadline passed",
                    logging.WARNING,
                    episode=run.start.episode,
                    missing=sorted(missing),
                )
                break
            if (now := time.monotonic()) >= next_retry:
                for signal in last:
                    repeat = signal.model_copy(update={"waiting_for": sorted(missing)})
                    pubs.signal.put(encode(repeat))
                run.retries += 1
                next_retry = now + READY_RETRY_S
            item = self._next(inbox, deadline, next_retry)
            if item is None:
                continue
            msg = item.message
            if (
                isinstance(msg, Ready)
                and not msg.withdrawn
                and (msg.episode, msg.attempt) == (run.start.episode, run.start.attempt)
                and (agent_id := agent_of(item.key))
            ):
                ready.add(agent_id)
            else:
                self._take(item, run, self.cfg.horizon)
        return ready

    # --- the clock ----------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.cfg
        log_event(
            self.logger,
            "dso starting",
            run=cfg.run,
            network=self.grid.name,
            split=cfg.split,
            episodes=cfg.episodes,
            n_envs=cfg.n_envs,
            resume_episode=self.state.episode,
        )
        with Bus(cfg.zenoh_config) as bus, ExitStack() as wiring:
            session = bus.session
            wiring.enter_context(self.scalars)  # closed (flushed) however the process ends
            faults = Injector(cfg.faults, self.logger) if cfg.faults else None
            inbox = wiring.enter_context(
                Inbox(
                    session, self.logger, n_envs=cfg.n_envs, faults=faults, groups=dict(self.groups)
                )
            )
            inbox.subscribe(bid_key(cfg.run, ANY_AGENT))
            inbox.subscribe(ready_key(cfg.run, ANY_AGENT))
            inbox.watch_liveliness(alive_agent_key(cfg.run, ANY_AGENT))
            pubs = Publishers(
                episode=wiring.enter_context(declare_publisher(session, episode_key(cfg.run))),
                signal=wiring.enter_context(declare_publisher(session, signal_key(cfg.run))),
                buses=wiring.enter_context(declare_publisher(session, buses_key(cfg.run))),
            )
            wiring.enter_context(declare_token(session, alive_dso_key(cfg.run)))
            self._wait_for_agents(inbox, cfg.timing.start_deadline_s)
            for pub in (pubs.episode, pubs.signal):
                wait_for_subscriber(pub, cfg.timing.start_deadline_s)
            with cfg.results_file.open("a", encoding="utf-8") as results:
                code = self._episodes(inbox, pubs, results)
        log_event(
            self.logger,
            "dso done" if code == 0 else "dso gave up",
            logging.INFO if code == 0 else logging.ERROR,
            episodes=self.state.episode,
            rejected=sum(inbox.rejected.values()),
        )
        return code

    def _episodes(self, inbox: Inbox, pubs: Publishers, results: TextIO) -> int:
        """Every remaining episode, each attempt of it until one counts; 1 on giving up."""
        void = empty = 0  # void attempts in a row with some agent's bid / with none
        while self.state.episode < self.cfg.episodes:
            # a crashed agent being restarted joins at the next attempt's start
            self._wait_for_agents(inbox, self.cfg.timing.rejoin_deadline_s)
            run = self._run_attempt(inbox, pubs, results)
            if not run.void:
                void = empty = 0
                continue
            # the same days and seed again, as if it had not happened
            self.rng.bit_generator.state = self.state.rng
            if self.state.bid_book is not None:
                self.book.load_state(self.state.bid_book)
            if self.attendance.took_part:
                void += 1
            else:
                empty += 1
                self.attendance.waited.clear()  # wait for the absent again before the next
            if void >= MAX_VOID_EPISODES or empty >= MAX_EMPTY_ATTEMPTS:
                reason = (
                    f"{void} void attempts in a row although agents bid"
                    if void >= MAX_VOID_EPISODES
                    else f"{empty} attempts in a row in which no agent bid"
                )
                log_event(
                    self.logger,
                    f"giving up: {reason}",
                    logging.ERROR,
                    episode=self.state.episode,
                    void_attempts=void,
                    empty_attempts=empty,
                )
                return EXIT_GAVE_UP
        return 0

    def _begin_attempt(self, pubs: Publishers) -> Attempt:
        """Number and persist a new attempt of the current episode, then announce it."""
        cfg = self.cfg
        attempt = self.state.attempt
        self.state.attempt += 1  # a restarted DSO starts the next attempt, never this one
        save_state(cfg.state_dir, self.state)
        draw = draw_episode(cfg.split, cfg.n_envs, self.state.episode, self.rng)
        start = EpisodeStart(
            run=cfg.run,
            episode=self.state.episode,
            attempt=attempt,
            split=cfg.split,
            days=draw.days,
            seed=draw.seed,
            horizon=cfg.horizon,
            group_sizes=[n for _, n in self.groups] if len(self.groups) > 1 else None,
        )
        self.attendance.begin_attempt()
        pubs.episode.put(encode(start))
        return Attempt(start, cfg.timing.void_imputed_share)

    def _run_attempt(self, inbox: Inbox, pubs: Publishers, results: TextIO) -> Attempt:
        """One attempt of the current episode; counted unless void (then to be run again)."""
        cfg = self.cfg
        run = self._begin_attempt(pubs)
        started = time.monotonic()
        days = run.start.days
        inputs = hour_inputs(self.grid, self.profiles, days, 0)
        self._open_hour(run, 0)
        slots = [self._signal(pubs, run, 0, start, None, rows(inputs, start, size))
                 for start, size in self.groups]  # fmt: skip
        last: list[Signal] = []  # the last signals wait for the verdict on the whole attempt
        for t in range(cfg.horizon):
            following = (
                hour_inputs(self.grid, self.profiles, days, t + 1) if t + 1 < cfg.horizon else None
            )
            parts: list[tuple[MarketClearing, np.ndarray]] = []
            for g, (start, size) in enumerate(self.groups):
                if not self.attendance.expected():
                    run.aborted = True
                    break
                part, cleared = self._clear_slot(
                    inbox, pubs, run, slots[g], rows(inputs, start, size)
                )
                parts.append((part, cleared.imputed[0]))
                if following is None:
                    last.append(self._make_signal(run, cfg.horizon, start, cleared, None))
                else:
                    if g == 0:  # hour t + 1 opens with its first signal
                        self._open_hour(run, t + 1)
                    nxt = rows(following, start, size)
                    slots[g] = self._signal(pubs, run, t + 1, start, cleared, nxt)
                self._publish_buses(pubs, run, t, start, part, cleared)
            if run.aborted:
                break
            self._write_hour(results, run, t, parts)
            if following is not None:
                inputs = following
        results.flush()
        ready = self._conclude(inbox, pubs, run, last)
        self.attendance.end_attempt()
        self._log_attempt(run, ready, time.monotonic() - started)
        return run

    def _open_hour(self, run: Attempt, t: int) -> None:
        """Log that hour ``t`` opens (the supervisor's clock) and, under a fault plan, hold it
        until the process faults due by then have fired: they land on their hour."""
        log_event(self.logger, "hour open", episode=run.start.episode, t=t)
        self.attendance.open_hour(t)
        if self.gatekeeper is not None:
            for entry in self.gatekeeper.hold(run.start.episode, t):
                log_event(self.logger, "fault not confirmed", logging.WARNING, plan_entry=entry)

    def _clear_slot(
        self, inbox: Inbox, pubs: Publishers, run: Attempt, slot: Slot, inputs: HourInputs
    ) -> tuple[MarketClearing, SignalCleared]:
        """Collect the slot's bids, impute the missing ones and clear its days (OPF, CEF)."""
        t, start = slot.signal.t, slot.signal.start
        tic = time.perf_counter()
        self._collect_bids(inbox, pubs, run, slot)
        run.bids_s += time.perf_counter() - tic
        demand, imputed = self.book.close_hour(t, start)
        run.imputed += int(imputed[0].sum())
        run.slots += len(self.cfg.agent_ids)
        tic = time.perf_counter()
        part = clear_hour(
            self.opf, self.grid, inputs, self.agent_bus, demand, self.cfg.agent_power_factor
        )
        run.opf_s += time.perf_counter() - tic
        cleared = SignalCleared(
            dlmp_usd_per_mwh=part.dlmp_usd_per_mwh,
            ci_t_per_mwh=part.ci_t_per_mwh,
            demand_mw=demand,
            imputed=imputed,
            not_cleared=np.array([r.status != "optimal" for r in part.results]),
            shed_mw=part.shed_mw,
            v_pu_min=part.v_pu_min,
        )
        return part, cleared

    def _publish_buses(
        self,
        pubs: Publishers,
        run: Attempt,
        t: int,
        start: int,
        part: MarketClearing,
        cleared: SignalCleared,
    ) -> None:
        """The public per-bus results of the slot's hour, after its Signal (off the agents'
        path: no agent waits for them, and nobody is waited for to hear them)."""
        msg = BusResults(
            run=self.cfg.run,
            episode=run.start.episode,
            attempt=run.start.attempt,
            t=t,
            start=start,
            vm_pu=part.bus_vm_pu.astype(np.float32),
            dlmp_usd_per_mwh=part.bus_dlmp_usd_per_mwh.astype(np.float32),
            ci_t_per_mwh=part.bus_ci_t_per_mwh.astype(np.float32),
            not_cleared=cleared.not_cleared,
        )
        pubs.buses.put(encode(msg))

    def _write_hour(
        self, results: TextIO, run: Attempt, t: int, parts: list[tuple[MarketClearing, np.ndarray]]
    ) -> None:
        """The results line of hour t (every group's days), and a warning if it did not clear."""
        imputed = {a for _, mask in parts for a, out in zip(self.cfg.agent_ids, mask, strict=True)
                   if out}  # fmt: skip
        hour = MarketClearing.concat([part for part, _ in parts])
        row = hour_result(
            self.cfg.split, run.start.episode, t, run.start.days, hour, sorted(imputed)
        )
        write_result(results, row)
        if not hour.ok:
            log_event(
                self.logger,
                "opf not optimal",
                logging.WARNING,
                episode=run.start.episode,
                t=t,
                status=row.status,
            )

    def _conclude(
        self, inbox: Inbox, pubs: Publishers, run: Attempt, last: list[Signal]
    ) -> set[str]:
        """Count the attempt unless void (the state saved before anyone hears of it, so a DSO
        that dies in the Ready wait moves on), publish the verdict, wait for Ready."""
        if not run.void:
            self.state.episode += 1
            self.state.attempt = 0
            self.state.rng = self.rng.bit_generator.state
            self.state.bid_book = self.book.state()
            save_state(self.cfg.state_dir, self.state)
        if run.aborted:
            return set()
        last = [s.model_copy(update={"void": run.void}) for s in last]
        for signal in last:
            pubs.signal.put(encode(signal))
        if run.void:
            return set()
        tic = time.perf_counter()
        ready = self._wait_ready(inbox, pubs, run, last)
        run.ready_s = time.perf_counter() - tic
        return ready

    def _log_attempt(self, run: Attempt, ready: set[str], wall_s: float) -> None:
        """Log the attempt; a counted one's numbers also go to TensorBoard (step: episode)."""
        why = "no agent left to wait for" if run.aborted else "over half the agent-hours imputed"
        numbers = {
            "imputed_hours": run.imputed,
            "retries": run.retries,
            "opf_s": round(run.opf_s, 3),
            "bids_s": round(run.bids_s, 3),
            "wall_s": round(wall_s, 3),
        }
        log_event(
            self.logger,
            f"episode void: {why}" if run.void else "episode done",
            logging.WARNING if run.void else logging.INFO,
            episode=run.start.episode,
            attempt=run.start.attempt,
            split=self.cfg.split,
            days=run.start.days.tolist(),
            took_part=sorted(self.attendance.took_part),
            ready=sorted(ready),
            ready_s=round(run.ready_s, 3),
            **numbers,
        )
        if not run.void:
            self.scalars.write(run.start.episode, numbers)

    def _signal(
        self,
        pubs: Publishers,
        run: Attempt,
        t: int,
        start: int,
        cleared: SignalCleared | None,
        inputs: HourInputs,
    ) -> Slot:
        """Open slot (t, start) for bids, then publish its Signal (the results of the group's
        hour t-1, the forecast of its hour t), so that no bid answering it comes before it."""
        size = inputs.price_usd_per_mwh.shape[0]
        self.book.open_hour(t, start, size)
        forecast = Forecast(
            hour_of_day=t % 24,
            price_usd_per_mwh=inputs.price_usd_per_mwh,
            grid_ci_t_per_mwh=inputs.grid_ci_t_per_mwh,
            res_avail_mw=inputs.res_avail_mw,
        )
        signal = self._make_signal(run, t, start, cleared, forecast)
        slot = Slot(signal)
        pubs.signal.put(encode(signal))
        return slot

    def _make_signal(
        self,
        run: Attempt,
        t: int,
        start: int,
        cleared: SignalCleared | None,
        forecast: Forecast | None,
    ) -> Signal:
        return Signal(
            run=self.cfg.run,
            episode=run.start.episode,
            attempt=run.start.attempt,
            t=t,
            horizon=self.cfg.horizon,
            start=start,
            agent_ids=self.cfg.agent_ids,
            cleared=cleared,
            forecast=forecast,
        )
