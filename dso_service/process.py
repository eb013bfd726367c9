"""The DSO process: the clock of every episode (docs/design.md#episode-protocol), wired to the bus.

Per episode: publish EpisodeStart, then for t = 0..T and each group of days publish
Signal(t) (cleared results of hour t-1, forecast for hour t), collect the live agents' bids
for the group's hour t until a deadline, impute the missing ones, clear the group's days in
one batched OPF; the next group's bids arrive meanwhile (docs/design.md#overlapped-clearing).
After hour T-1, wait for every live agent's Ready, then checkpoint. All the physics is in
``market``; this file only moves bytes and keeps time.
"""

from __future__ import annotations

import logging
import time
from typing import TextIO

import numpy as np
import zenoh

from bus_schema import (
    ANY_AGENT,
    MAX_DEMAND_MW,
    Bid,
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
    encode,
    episode_key,
    ready_key,
    signal_key,
)
from bus_schema.faults import Injector
from bus_schema.inbox import Inbox, Liveliness, Received
from bus_schema.jsonlog import log_event, setup_logging
from bus_schema.session import Bus, declare_publisher, declare_token, wait_for_subscriber
from dso_service.config import DSOConfig
from dso_service.days import draw_episode
from dso_service.grid import load_grid
from dso_service.market import (
    BidBook,
    HourInputs,
    MarketClearing,
    clear_hour,
    groups_of,
    hour_inputs,
    rows,
)
from dso_service.opf import OPF
from dso_service.profiles import load_profiles
from dso_service.results import hour_result, write_result
from dso_service.state import load_state, save_state

MAX_VOID_EPISODES = 3
"""The DSO gives up (exit 1) after this many episodes in a row in which no agent took part."""


class DSOService:
    def __init__(self, cfg: DSOConfig) -> None:
        self.cfg = cfg
        self.logger = setup_logging("dso", cfg.log_file)
        self.grid = load_grid(cfg.network)
        self.opf = OPF(self.grid)
        self.profiles = load_profiles()
        self.agent_bus = np.array([self.grid.bus_index(a) for a in cfg.agent_ids])
        self.state = load_state(cfg.state_dir, cfg.seed)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = self.state.rng
        self.book = BidBook(cfg.agent_ids, cfg.n_envs, cfg.horizon)
        if self.state.bid_book is not None:
            self.book.load_state(self.state.bid_book)
        self.live: set[str] = set()
        # agents that already cost a full wait (a bid deadline or a rejoin wait) during their
        # current absence: not waited for again until they are back
        self.waited: set[str] = set()
        self.late: set[str] = set()  # let a bid deadline pass and has not bid in time since
        self.returned: set[str] = set()  # token came back since: not late from the next episode
        self.limit_mw = np.array(
            [cfg.connection_limit_mw.get(a, MAX_DEMAND_MW) for a in cfg.agent_ids]
        )
        self.announced = False
        self.groups = groups_of(cfg.n_envs, cfg.clear_groups)  # (start, size) of each

    # --- bus plumbing -------------------------------------------------------------------
    def _handle(self, item: Received | Liveliness | None) -> Received | None:
        """Track liveliness; pass messages through."""
        if isinstance(item, Liveliness):
            agent_id = alive_agent_of(item.key)
            if agent_id in self.cfg.agent_ids:
                (self.live.add if item.alive else self.live.discard)(agent_id)
                if item.alive:  # back: waited for again, for bids from the next episode on
                    self.waited.discard(agent_id)
                    self.returned.add(agent_id)
                log_event(self.logger, "agent liveliness", agent=agent_id, alive=item.alive)
            return None
        return item

    def _wait_for_agents(self, inbox: Inbox, timeout_s: float) -> None:
        """Wait until every agent is live (its token is up), at most ``timeout_s``; say who is
        live the first time and whenever someone was missing. An agent that already cost a
        full wait in its current absence is not waited for again."""
        if self.announced and set(self.cfg.agent_ids) <= self.live:
            return
        self.announced = True
        deadline = time.monotonic() + timeout_s
        while set(self.cfg.agent_ids) - self.live - self.waited and time.monotonic() < deadline:
            item = self._handle(inbox.next(min(0.5, max(0.0, deadline - time.monotonic()))))
            if item is not None and isinstance(item.message, Bid):  # of an episode gone by
                self._take_bid(item.message, agent_of(item.key), self.state.episode, -1)
        missing = sorted(set(self.cfg.agent_ids) - self.live)
        self.waited |= set(missing)
        log_event(
            self.logger,
            "agents live",
            level=logging.WARNING if missing else logging.INFO,
            live=sorted(self.live),
            missing=missing,
        )

    def _collect_bids(self, inbox: Inbox, episode: int, t: int, start: int) -> None:
        """Take bids for slot (t, start) of the episode until every live agent has bid or the
        deadline passes; bids for the other open slots are taken on the way.

        An agent that lets the deadline pass is not waited for again (for bids or Ready) until
        it bids in time or rejoins (its bids are still taken while others are awaited): a
        stopped agent costs one deadline, not one per hour. A bid above the agent's connection
        limit is cut to it (the excess logged).
        """
        deadline = time.monotonic() + self.cfg.timing.bid_deadline_s
        while any(not self.book.has(a, t, start) for a in self.live - self.late):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                missed = sorted(a for a in self.live - self.late if not self.book.has(a, t, start))
                self.late |= set(missed)
                self.waited |= set(missed)
                log_event(
                    self.logger,
                    "bid deadline passed",
                    logging.WARNING,
                    episode=episode,
                    t=t,
                    start=start,
                    missing=missed,
                )
                break
            item = self._handle(inbox.next(remaining))
            if item is None or not isinstance(item.message, Bid):
                continue
            self._take_bid(item.message, agent_of(item.key), episode, t)

    def _take_bid(self, bid: Bid, agent_id: str | None, episode: int, t: int) -> None:
        """Offer a bid to its open slot of ``episode`` (``t``: the hour being collected)."""
        if agent_id is None or agent_id not in self.cfg.agent_ids:
            return
        if bid.episode != episode or not self.book.is_open(bid.t, bid.start):
            why = "late: its hour has closed" if (bid.episode, bid.t) < (episode, t) else "early"
            log_event(
                self.logger,
                f"bid ignored ({why})",
                agent=agent_id,
                bid_episode=bid.episode,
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
        if not self.book.offer(agent_id, demand, bid.t, bid.start):
            log_event(
                self.logger,
                "bid ignored (duplicate)",
                agent=agent_id,
                episode=episode,
                t=bid.t,
                start=bid.start,
            )
            return
        self.late.discard(agent_id)

    def _wait_ready(self, inbox: Inbox, episode: int) -> set[str]:
        """Ready from every agent live when the episode's last signal went out and not late.

        An agent that (re)joins after that never saw the episode end and is not waited for;
        one whose token disappears is dropped at once.
        """
        expected = self.live - self.late
        ready: set[str] = set()
        deadline = time.monotonic() + self.cfg.timing.ready_deadline_s
        while (expected & self.live) - ready:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log_event(
                    self.logger,
                    "ready deadline passed",
                    logging.WARNING,
                    episode=episode,
                    missing=sorted((expected & self.live) - ready),
                )
                break
            item = self._handle(inbox.next(remaining))
            if item is not None and isinstance(item.message, Bid):
                self._take_bid(item.message, agent_of(item.key), episode, self.cfg.horizon)
            elif (
                item is not None
                and isinstance(item.message, Ready)
                and item.message.episode == episode
                and (agent_id := agent_of(item.key))
            ):
                ready.add(agent_id)
        return ready

    # --- the clock ----------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.cfg
        log_event(
            self.logger,
            "dso starting",
            run=cfg.run,
            network=cfg.network,
            split=cfg.split,
            episodes=cfg.episodes,
            n_envs=cfg.n_envs,
            resume_episode=self.state.episode,
        )
        with Bus(cfg.zenoh_config) as bus:
            session = bus.session
            faults = Injector(cfg.faults, self.logger) if cfg.faults else None
            inbox = Inbox(
                session,
                self.logger,
                n_envs=cfg.n_envs,
                faults=faults,
                groups=dict(self.groups),
            )
            inbox.subscribe(bid_key(cfg.run, ANY_AGENT))
            inbox.subscribe(ready_key(cfg.run, ANY_AGENT))
            inbox.watch_liveliness(alive_agent_key(cfg.run, ANY_AGENT))
            pub_episode = declare_publisher(session, episode_key(cfg.run))
            pub_signal = declare_publisher(session, signal_key(cfg.run))
            token = declare_token(session, alive_dso_key(cfg.run))
            try:
                self._wait_for_agents(inbox, cfg.timing.start_deadline_s)
                for pub in (pub_episode, pub_signal):
                    wait_for_subscriber(pub, cfg.timing.start_deadline_s)
                with cfg.results_file.open("a", encoding="utf-8") as results:
                    void = 0
                    while self.state.episode < cfg.episodes:
                        # a crashed agent being restarted joins at the next episode start
                        self._wait_for_agents(inbox, cfg.timing.rejoin_deadline_s)
                        if not self._run_episode(inbox, pub_episode, pub_signal, results):
                            # the same days and seed again, as if it had not happened
                            self.rng.bit_generator.state = self.state.rng
                            if self.state.bid_book is not None:
                                self.book.load_state(self.state.bid_book)
                            void += 1
                            if void >= MAX_VOID_EPISODES:
                                log_event(
                                    self.logger,
                                    "no agent took part in the last episodes: giving up",
                                    logging.ERROR,
                                    episode=self.state.episode,
                                    void_episodes=void,
                                )
                                return 1
                            continue
                        void = 0
                        self.state.episode += 1
                        self.state.rng = self.rng.bit_generator.state
                        self.state.bid_book = self.book.state()
                        save_state(cfg.state_dir, self.state)
            finally:
                token.undeclare()
                inbox.close()
        log_event(
            self.logger,
            "dso done",
            episodes=self.state.episode,
            rejected=sum(inbox.rejected.values()),
        )
        return 0

    def _run_episode(
        self,
        inbox: Inbox,
        pub_episode: zenoh.Publisher,
        pub_signal: zenoh.Publisher,
        results: TextIO,
    ) -> bool:
        """One episode; False (void: to be run again) when no agent bid in every hour."""
        cfg = self.cfg
        episode = self.state.episode
        draw = draw_episode(cfg.split, cfg.n_envs, episode, self.rng)
        days, seed = draw.days, draw.seed
        started = time.monotonic()
        pub_episode.put(
            encode(
                EpisodeStart(
                    run=cfg.run,
                    episode=episode,
                    split=cfg.split,
                    days=days,
                    seed=seed,
                    horizon=cfg.horizon,
                    group_sizes=[n for _, n in self.groups] if len(self.groups) > 1 else None,
                )
            )
        )
        n_imputed = 0
        took_part = np.ones(len(cfg.agent_ids), dtype=bool)
        self.late -= self.returned
        self.returned.clear()
        opf_s = bids_s = 0.0  # time clearing; time waiting for each slot's last bid
        inputs = hour_inputs(self.grid, self.profiles, days, 0)
        for start, size in self.groups:
            self._signal(pub_signal, episode, 0, start, None, rows(inputs, start, size))
        for t in range(cfg.horizon):
            log_event(self.logger, "hour open", episode=episode, t=t)
            following = (
                hour_inputs(self.grid, self.profiles, days, t + 1) if t + 1 < cfg.horizon else None
            )
            parts: list[MarketClearing] = []
            imputed_agents: set[str] = set()
            for start, size in self.groups:
                tic = time.perf_counter()
                self._collect_bids(inbox, episode, t, start)
                bids_s += time.perf_counter() - tic
                demand, imputed = self.book.close_hour(t, start)
                n_imputed += int(imputed[0].sum())
                took_part &= ~imputed[0]
                imputed_agents |= {cfg.agent_ids[a] for a in np.flatnonzero(imputed[0])}
                tic = time.perf_counter()
                part = clear_hour(
                    self.opf,
                    self.grid,
                    rows(inputs, start, size),
                    self.agent_bus,
                    demand,
                    cfg.agent_power_factor,
                )
                opf_s += time.perf_counter() - tic
                parts.append(part)
                cleared = SignalCleared(
                    dlmp_usd_per_mwh=part.dlmp_usd_per_mwh,
                    ci_t_per_mwh=part.ci_t_per_mwh,
                    demand_mw=demand,
                    imputed=imputed,
                    not_cleared=np.array([r.status != "optimal" for r in part.results]),
                    shed_mw=part.shed_mw,
                    v_pu_min=part.v_pu_min,
                )
                nxt = None if following is None else rows(following, start, size)
                self._signal(pub_signal, episode, t + 1, start, cleared, nxt)
            hour = MarketClearing.concat(parts)
            row = hour_result(cfg.split, episode, t, days, hour, sorted(imputed_agents))
            write_result(results, row)
            if not hour.ok:
                log_event(
                    self.logger,
                    "opf not optimal",
                    logging.WARNING,
                    episode=episode,
                    t=t,
                    status=row.status,
                )
            if following is not None:
                inputs = following
        results.flush()
        ready = self._wait_ready(inbox, episode)
        counted = bool(took_part.any())
        log_event(
            self.logger,
            "episode done" if counted else "episode void: no agent took part in every hour",
            logging.INFO if counted else logging.WARNING,
            episode=episode,
            split=cfg.split,
            days=days.tolist(),
            imputed_hours=n_imputed,
            ready=sorted(ready),
            opf_s=round(opf_s, 3),
            bids_s=round(bids_s, 3),
            wall_s=round(time.monotonic() - started, 3),
        )
        return counted

    def _signal(
        self,
        pub_signal: zenoh.Publisher,
        episode: int,
        t: int,
        start: int,
        cleared: SignalCleared | None,
        inputs: HourInputs | None,
    ) -> None:
        """Publish Signal(t) of the group that begins at ``start`` (the results of its hour
        t-1, the forecast of its hour t) and open its hour t for bids first, so that no bid
        answering it comes before its slot."""
        if inputs is not None:
            size = inputs.price_usd_per_mwh.shape[0]
            self.book.open_hour(t, start, size)
        forecast = (
            None
            if inputs is None
            else Forecast(
                hour_of_day=t % 24,
                price_usd_per_mwh=inputs.price_usd_per_mwh,
                grid_ci_t_per_mwh=inputs.grid_ci_t_per_mwh,
                res_avail_mw=inputs.res_avail_mw,
            )
        )
        signal = Signal(
            run=self.cfg.run,
            episode=episode,
            t=t,
            horizon=self.cfg.horizon,
            start=start,
            agent_ids=self.cfg.agent_ids,
            cleared=cleared,
            forecast=forecast,
        )
        pub_signal.put(encode(signal))
