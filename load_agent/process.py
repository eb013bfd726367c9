"""The agent process: acts for E days each hour, settles privately, learns, runs consensus.

The episode protocol (docs/design.md#episode-protocol) from the agent's side. On EpisodeStart
it begins E days of its own meter data; on Signal(t) of a group of days it settles the group's
hour t-1 from the cleared DLMP and carbon intensity at its bus, then bids for the group's hour
t (docs/design.md#overlapped-clearing); after hour T-1 of every group it updates its learner,
averages its critic with the neighbours heard from before a deadline (53), checkpoints
atomically and says Ready.
Everything private (rewards, costs, parameters) stays in this process and its run files.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import zenoh

from bus_schema import (
    Bid,
    Critic,
    EpisodeStart,
    Ready,
    Signal,
    SignalCleared,
    agent_of,
    alive_agent_key,
    alive_agent_of,
    alive_dso_key,
    bid_key,
    critic_key,
    encode,
    episode_key,
    ready_key,
    signal_key,
)
from bus_schema.faults import Injector
from bus_schema.inbox import Inbox, Liveliness, Received
from bus_schema.jsonlog import log_event, setup_logging
from bus_schema.session import Bus, declare_publisher, declare_token, wait_for_subscriber
from load_agent.checkpoint import Checkpoint, load_checkpoint, save_checkpoint, state_digest
from load_agent.config import AgentConfig
from load_agent.consensus import consensus_distance, mix
from load_agent.eval_log import append_eval
from load_agent.learners import Learner
from load_agent.metrics_log import append_metrics
from load_agent.observation import ObservedClearing, public_inputs

CRITIC_REPEAT_S = 1.0


def _observed(cleared: SignalCleared) -> ObservedClearing:
    """What an agent observes of a cleared hour at every agent bus (its inputs and reward head)."""
    return ObservedClearing(cleared.dlmp_usd_per_mwh, cleared.ci_t_per_mwh, cleared.demand_mw)


@dataclass
class OutgoingCritic:
    """This episode's critic, re-published every CRITIC_REPEAT_S until the consensus deadline.

    A neighbour that missed one put (a lost sample, a late subscription) still hears it while
    this process waits for the next episode; receivers keep one vector per sender and episode.
    """

    publisher: zenoh.Publisher
    payload: bytes
    until: float
    last_put: float = -math.inf

    def put_due(self) -> None:
        now = time.monotonic()
        if now < self.until and now - self.last_put >= CRITIC_REPEAT_S:
            self.publisher.put(self.payload)
            self.last_put = now


@dataclass
class Publishers:
    """The publishers of one agent id this process speaks for; ``bid_matched`` once a
    subscriber (the DSO) has matched its bid publisher."""

    bid: zenoh.Publisher
    ready: zenoh.Publisher
    critic: zenoh.Publisher
    bid_matched: bool = False


class AgentProcess:
    def __init__(self, cfg: AgentConfig) -> None:
        torch.set_num_threads(1)
        self.cfg = cfg
        self.logger = setup_logging(cfg.process, cfg.log_file)
        self.own = cfg.own_ids
        self.cols = np.array([cfg.agent_ids.index(a) for a in self.own])
        self.uc_mw = np.asarray(cfg.uc_mw, dtype=float)  # [n_loads, 365, 24]
        self.learner = Learner(cfg.learner, cfg.loads, len(cfg.agent_ids), cfg.n_res)
        self.episodes_done = 0
        if (ckpt := load_checkpoint(cfg.checkpoint_dir)) is not None:
            self.learner.load_state_dict(ckpt.learner)
            self.episodes_done = ckpt.episodes_done
            log_event(
                self.logger,
                "checkpoint loaded",
                episodes_done=self.episodes_done,
                digest=state_digest(self.learner.state_dict()),
            )
        self.episode: EpisodeStart | None = None
        self.next_t: dict[int, int] = {}  # group start -> its next hour
        self.rewards: dict[int, list[np.ndarray]] = {}  # group start -> hourly [n, own]
        self.costs: dict[int, list[np.ndarray]] = {}
        self.imputed_hours = 0
        self.dso_gone_since: float | None = None
        self.dso_epoch = 0  # times the DSO's token went away: a re-run episode follows
        self.started: tuple[int, int] | None = None  # (episode, dso_epoch) last begun
        self.pending: dict[tuple[int, int, int], Signal] = {}  # (episode, t, start)
        self.outgoing_critic: OutgoingCritic | None = None
        # neighbours whose token is up: consensus waits for these only (a dead one is skipped)
        self.neighbours_live: set[str] = set()
        self.absent: set[str] = set()  # agents whose bids the DSO imputed in the last hour

    # --- episode steps ------------------------------------------------------------------
    def _begin(self, start: EpisodeStart) -> None:
        uc = self.uc_mw[:, start.days, : start.horizon]  # [n_loads, E, T]
        self.learner.begin_episode(
            np.transpose(uc, (1, 2, 0)),
            train=start.split == "train",
            seed=start.seed,
            group_sizes=[n for _, n in start.groups],
        )
        self.episode = start
        self.next_t = {g: 0 for g, _ in start.groups}
        self.started = (start.episode, self.dso_epoch)
        self.outgoing_critic = None  # a new episode: the last one's critic is of no use now
        self.rewards = {g: [] for g, _ in start.groups}
        self.costs = {g: [] for g, _ in start.groups}
        self.imputed_hours = 0
        log_event(
            self.logger,
            "episode begins",
            episode=start.episode,
            split=start.split,
            n_envs=start.n_envs,
        )

    def _group(self, signal: Signal) -> int:
        assert self.episode is not None
        return [g for g, _ in self.episode.groups].index(signal.start)

    def _settle(self, signal: Signal) -> None:
        cleared = signal.cleared
        assert cleared is not None
        # an imputed bid, or a day the OPF did not clear, stays out of learning
        valid = ~cleared.imputed[:, self.cols] & ~cleared.not_cleared[:, None]
        # who did not bid in this hour, for consensus (such a neighbour is not waited for)
        self.absent = {a for j, a in enumerate(signal.agent_ids) if cleared.imputed[:, j].all()}
        reward, cost = self.learner.settle(
            cleared.dlmp_usd_per_mwh[:, self.cols],
            cleared.ci_t_per_mwh[:, self.cols],
            valid,
            _observed(cleared),
            group=self._group(signal),
        )
        self.rewards[signal.start].append(reward)
        self.costs[signal.start].append(cost)
        self.imputed_hours += int((~valid).any(axis=0).sum())

    def _act(self, signal: Signal, pubs: dict[str, Publishers]) -> None:
        fc = signal.forecast
        assert fc is not None
        last = None if signal.cleared is None else _observed(signal.cleared)
        inputs = public_inputs(
            fc.hour_of_day,
            fc.price_usd_per_mwh,
            fc.grid_ci_t_per_mwh,
            fc.res_avail_mw,
            last,
            len(signal.agent_ids),
        )
        assert self.episode is not None
        demand = self.learner.act(
            inputs, deterministic=self.episode.split == "eval", group=self._group(signal)
        )
        for i, agent_id in enumerate(self.own):
            pub = pubs[agent_id]
            if not pub.bid_matched:
                pub.bid_matched = wait_for_subscriber(pub.bid, 10.0)
            bid = Bid(
                run=self.cfg.run,
                episode=signal.episode,
                t=signal.t,
                start=signal.start,
                demand_mw=demand[:, i],
            )
            pub.bid.put(encode(bid))

    def _finish(self, pubs: dict[str, Publishers], critics: Inbox) -> None:
        """After hour T-1: learn (train) or record (eval), then Ready."""
        start = self.episode
        assert start is not None

        def total(hourly: dict[int, list[np.ndarray]]) -> np.ndarray:  # [E, own] over hours
            return np.concatenate(
                [np.sum(hourly[g], axis=0) if hourly[g] else np.zeros((n, len(self.own)))
                 for g, n in start.groups]
            )  # fmt: skip

        ret, cost = total(self.rewards), total(self.costs)
        timing: dict[str, float] = {}  # seconds learning and in the consensus round (train)
        if start.split == "train":
            tic = time.perf_counter()
            diag = self.learner.update()
            timing["update_s"] = round(time.perf_counter() - tic, 3)
            distance, heard = self._consensus(start.episode, pubs, critics)
            timing["consensus_s"] = round(time.perf_counter() - tic - timing["update_s"], 3)
            self.episodes_done = start.episode + 1
            state = self.learner.state_dict()
            save_checkpoint(self.cfg.checkpoint_dir, Checkpoint(state, self.episodes_done))
            log_event(
                self.logger,
                "checkpoint saved",
                episodes_done=self.episodes_done,
                digest=state_digest(state),
            )
            append_metrics(
                self.cfg.metrics_file,
                start.episode,
                self.cfg.loads,
                ret,
                cost,
                diag,
                distance,
                heard,
                self.imputed_hours,
            )
        else:
            append_eval(
                self.cfg.eval_file,
                self.cfg.loads,
                start.days.tolist(),
                ret,
                cost,
                self.learner.episode_loads(),
            )
        self._say_ready(start.episode, pubs)
        log_event(
            self.logger,
            "episode done",
            episode=start.episode,
            split=start.split,
            mean_return=float(ret.mean()),
            mean_cost_t=float(cost.mean()),
            **timing,
        )
        self.episode = None

    def _consensus(
        self, episode: int, pubs: dict[str, Publishers], critics: Inbox
    ) -> tuple[float, int]:
        """Average the shared critic with the neighbours heard from before the deadline (53).

        Waits only for live neighbours that bid in the episode's last hour; a critic that
        arrives from another one in time is still mixed in."""
        if not (self.learner.shares_critic and self.cfg.neighbours):
            return math.nan, 0
        own_id = self.own[0]
        own = self.learner.critic_vector()
        pub = pubs[own_id].critic
        wait_for_subscriber(pub, self.cfg.timing.consensus_deadline_s)
        deadline = time.monotonic() + self.cfg.timing.consensus_deadline_s
        self.outgoing_critic = OutgoingCritic(
            pub, encode(Critic(run=self.cfg.run, episode=episode, round=0, params=own)), deadline
        )
        received: dict[str, np.ndarray] = {}

        def absorb(item: Received | Liveliness | None) -> None:
            if isinstance(item, Liveliness):
                if (neighbour := alive_agent_of(item.key)) is not None:
                    live = self.neighbours_live
                    (live.add if item.alive else live.discard)(neighbour)
            elif isinstance(item, Received) and isinstance(item.message, Critic):
                sender = agent_of(item.key)
                if (
                    item.message.episode == episode
                    and sender in self.cfg.neighbours
                    and item.message.params.shape == own.shape
                ):
                    received[sender] = item.message.params

        while (item := critics.next(0.0)) is not None:  # what arrived while learning
            absorb(item)
        # a live neighbour that did not bid in the last hour is stopped or dropped the episode
        while self.neighbours_live - self.absent - set(received) and time.monotonic() < deadline:
            self.outgoing_critic.put_due()
            absorb(critics.next(min(CRITIC_REPEAT_S, max(0.0, deadline - time.monotonic()))))
        if len(received) < len(self.cfg.neighbours):
            log_event(
                self.logger,
                "consensus partial",
                logging.WARNING,
                episode=episode,
                heard=sorted(received),
                missing=sorted(set(self.cfg.neighbours) - set(received)),
            )
        mixed = mix(own_id, own, received, self.cfg.weights)
        self.learner.load_critic_vector(mixed.astype(np.float32))
        distance = consensus_distance([own, *received.values()]) if received else 0.0
        return float(distance), len(received)

    # --- the loop ------------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.cfg
        log_event(
            self.logger,
            "agent starting",
            run=cfg.run,
            loads=self.own,
            algo=cfg.learner.algo,
            resume_episodes_done=self.episodes_done,
        )
        with Bus(cfg.zenoh_config) as bus:
            session = bus.session
            # one injector for both inboxes: one seed, one view of the current episode
            faults = Injector(cfg.faults, self.logger) if cfg.faults else None
            inbox = Inbox(session, self.logger, faults=faults)
            inbox.subscribe(episode_key(cfg.run))
            inbox.subscribe(signal_key(cfg.run))
            inbox.watch_liveliness(alive_dso_key(cfg.run))
            critics = Inbox(session, self.logger, faults=faults)
            for neighbour in cfg.neighbours:
                critics.subscribe(critic_key(cfg.run, neighbour))
                critics.watch_liveliness(alive_agent_key(cfg.run, neighbour))
            pubs = {
                a: Publishers(
                    bid=declare_publisher(session, bid_key(cfg.run, a)),
                    ready=declare_publisher(session, ready_key(cfg.run, a)),
                    critic=declare_publisher(session, critic_key(cfg.run, a)),
                )
                for a in self.own
            }
            tokens = [declare_token(session, alive_agent_key(cfg.run, a)) for a in self.own]
            try:
                return self._loop(inbox, critics, pubs)
            finally:
                for token in tokens:
                    token.undeclare()
                inbox.close()
                critics.close()

    def _loop(self, inbox: Inbox, critics: Inbox, pubs: dict[str, Publishers]) -> int:
        dso_key = alive_dso_key(self.cfg.run)
        while True:
            if self.outgoing_critic is not None:
                self.outgoing_critic.put_due()
            item = inbox.next(CRITIC_REPEAT_S / 2)
            if isinstance(item, Liveliness):
                if item.key == dso_key:
                    self._dso_liveliness(item.alive)
                continue
            if item is None:
                gone = self.dso_gone_since
                if gone is not None and time.monotonic() - gone > self.cfg.timing.dso_grace_s:
                    log_event(
                        self.logger,
                        "dso gone too long, exiting",
                        logging.ERROR,
                        episodes_done=self.episodes_done,
                        gone_s=round(time.monotonic() - gone, 1),
                    )
                    return 1  # not a clean end: the supervisor restarts this process
                continue
            msg = item.message
            if isinstance(msg, EpisodeStart):
                if self._seen(msg):
                    log_event(
                        self.logger, "episode start ignored (already begun)", episode=msg.episode
                    )
                    continue
                self._begin(msg)
            elif isinstance(msg, Signal):
                self.pending[(msg.episode, msg.t, msg.start)] = msg
            self._drain(pubs, critics)

    def _dso_liveliness(self, alive: bool) -> None:
        """The DSO's token: when it goes, the episode in progress is abandoned (the DSO runs
        it again, from its start, when it is back), so no half episode is learnt from."""
        if alive:
            if self.dso_gone_since is not None:
                gone_s = round(time.monotonic() - self.dso_gone_since, 3)
                log_event(self.logger, "dso back", gone_s=gone_s)
            self.dso_gone_since = None
            return
        self.dso_gone_since = time.monotonic()
        self.dso_epoch += 1
        log_event(self.logger, "dso gone", logging.WARNING, episodes_done=self.episodes_done)
        if self.episode is not None:
            log_event(
                self.logger,
                "episode abandoned: the DSO went away",
                logging.WARNING,
                episode=self.episode.episode,
                t=min(self.next_t.values()),
            )
            self.episode = None

    def _seen(self, start: EpisodeStart) -> bool:
        """An EpisodeStart already begun (a duplicate) or older than that; the same episode
        after the DSO went away and came back is a re-run, not a duplicate."""
        if self.started is None:
            return False
        episode, epoch = self.started
        return start.episode < episode or (start.episode == episode and self.dso_epoch == epoch)

    def _drain(self, pubs: dict[str, Publishers], critics: Inbox) -> None:
        """Step through buffered signals in hour order, each group of days on its own.

        Signals and EpisodeStart come from different publishers, so a Signal may arrive
        before its EpisodeStart; it waits here. An episode this process cannot follow (it
        joined late, or an hour's signal was lost) is abandoned when a last signal arrives
        that it cannot step, with a Ready so the DSO does not wait for it.
        """
        stepped = True
        while stepped and self.episode is not None:
            stepped = False
            for g, t in list(self.next_t.items()):
                key = (self.episode.episode, t, g)
                if self.episode is not None and key in self.pending:
                    self._step(self.pending.pop(key), pubs, critics)
                    stepped = True
        current = self.episode.episode if self.episode is not None else None
        for (episode, t, _), signal in sorted(self.pending.items()):
            if t != signal.horizon:
                continue
            if episode == current:
                log_event(
                    self.logger,
                    "episode abandoned: a signal was lost",
                    logging.WARNING,
                    episode=episode,
                    expected_t=min(self.next_t.values()),
                )
                self.episode = None
            elif self.started is None or episode > self.started[0]:
                log_event(
                    self.logger,
                    "episode skipped: its start was not seen",
                    logging.WARNING,
                    episode=episode,
                )
            self._say_ready(episode, pubs)
            self.pending = {k: v for k, v in self.pending.items() if k[0] > episode}
        if current is not None:
            self.pending = {k: v for k, v in self.pending.items() if k[0] >= current}

    def _say_ready(self, episode: int, pubs: dict[str, Publishers]) -> None:
        for agent_id in self.own:
            pubs[agent_id].ready.put(encode(Ready(run=self.cfg.run, episode=episode)))

    def _step(self, signal: Signal, pubs: dict[str, Publishers], critics: Inbox) -> None:
        assert self.episode is not None
        if signal.n_envs != dict(self.episode.groups)[signal.start]:
            log_event(
                self.logger,
                "episode abandoned: signal E differs from EpisodeStart",
                logging.WARNING,
                episode=signal.episode,
                t=signal.t,
                start=signal.start,
            )
            self.episode = None
            return
        self.next_t[signal.start] += 1
        if signal.cleared is not None:
            self._settle(signal)
        if signal.forecast is not None:
            self._act(signal, pubs)
        elif all(t > signal.horizon for t in self.next_t.values()):
            self._finish(pubs, critics)
