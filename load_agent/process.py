"""The agent process: acts for E days each hour, settles privately, learns, runs consensus.

The episode protocol (docs/design.md#episode-protocol) from the agent's side. On EpisodeStart
of a new attempt it begins E days of its own meter data (dropping any attempt it was in); on
Signal(t) of a group of days it settles the group's hour t-1 from the cleared DLMP and carbon
intensity at its bus, then bids for the group's hour t (docs/design.md#overlapped-clearing);
a repeated Signal that names it gets its bid again. After hour T-1 of every group it updates
its learner, averages its critic with the neighbours heard from before a deadline (53),
checkpoints atomically and says Ready; from a void attempt it learns nothing at all. An
attempt it cannot follow it withdraws from (``Ready.withdrawn``).
Everything private (rewards, costs, parameters) stays in this process and its run files.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import ExitStack
from dataclasses import dataclass, field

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
from bus_schema.scalars import Scalars
from bus_schema.session import Bus, declare_publisher, declare_token, wait_for_subscriber
from load_agent.checkpoint import Checkpoint, load_checkpoint, save_checkpoint, state_digest
from load_agent.config import AgentConfig
from load_agent.consensus import consensus_distance, mix
from load_agent.eval_log import append_eval
from load_agent.learner_interface import checked_demand
from load_agent.learner_kind import learner_kind, make_learner
from load_agent.metrics_log import append_metrics, metric_scalars, metrics_rows
from load_agent.observation import ObservedClearing, public_inputs

CRITIC_REPEAT_S = 0.25
"""An agent re-puts its critic this often until the consensus deadline (critics are droppable)."""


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


AttemptKey = tuple[int, int]
"""(episode, attempt): attempts are ordered by it; a higher one replaces a lower one."""


@dataclass
class EpisodeRun:
    """The attempt this process follows: all of its per-episode state, dropped as a whole when
    the next attempt begins."""

    start: EpisodeStart
    next_t: dict[int, int]  # group start -> its next hour to step
    rewards: dict[int, list[np.ndarray]]  # group start -> hourly [n, own]
    costs: dict[int, list[np.ndarray]]
    bids: dict[tuple[int, int], list[bytes]] = field(default_factory=dict)  # (t, start) -> puts
    imputed_hours: int = 0
    absent_slots: int = 0  # (hour, group, own load) whose bid the DSO imputed
    void: bool = False  # a last signal said so
    finished: bool = False  # over: every group's last hour settled, or left
    left: bool = False  # dropped before its end (withdrawn, or replaced by a newer attempt)

    @classmethod
    def begin(cls, start: EpisodeStart) -> EpisodeRun:
        groups = [g for g, _ in start.groups]
        return cls(
            start,
            next_t=dict.fromkeys(groups, 0),
            rewards={g: [] for g in groups},
            costs={g: [] for g in groups},
        )

    @property
    def key(self) -> AttemptKey:
        return (self.start.episode, self.start.attempt)

    def stepped(self, signal: Signal) -> bool:
        """This signal's hour was stepped already (the signal is a repeat or a duplicate)."""
        return signal.t < self.next_t[signal.start]


class AgentProcess:
    def __init__(self, cfg: AgentConfig) -> None:
        torch.set_num_threads(1)
        self.cfg = cfg
        self.logger = setup_logging(cfg.process, cfg.log_file)
        self.own = cfg.own_ids
        self.cols = np.array([cfg.agent_ids.index(a) for a in self.own])
        self.uc_mw = np.asarray(cfg.uc_mw, dtype=float)  # [n_loads, 365, 24]
        self.kind = learner_kind(cfg.learner.algo)  # built-in or plug-in: one code path
        self.learner = make_learner(cfg.learner, cfg.loads, len(cfg.agent_ids), cfg.n_res)
        self.scalars = Scalars(cfg.tensorboard_dir, self.logger)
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
        self.episode_run: EpisodeRun | None = None  # the attempt followed (kept to answer repeats)
        self.latest: AttemptKey | None = None  # the latest attempt begun or withdrawn from
        self.pending: dict[tuple[AttemptKey, int, int], Signal] = {}  # (key, t, start)
        self.dso_gone_since: float | None = None
        self.outgoing_critic: OutgoingCritic | None = None
        # neighbours whose token is up: consensus waits for these only (a dead one is skipped)
        self.neighbours_gone: set[str] = set()  # their token went (and has not come back)
        self.absent: set[str] = set()  # agents whose bids the DSO imputed in the last hour
        self.pubs: dict[str, Publishers] = {}
        self.critics: Inbox | None = None

    @property
    def following(self) -> EpisodeRun | None:
        """The attempt in progress (begun, not finished)."""
        return (
            self.episode_run
            if self.episode_run is not None and not self.episode_run.finished
            else None
        )

    # --- episode steps ------------------------------------------------------------------
    def _begin(self, start: EpisodeStart) -> None:
        if (run := self.following) is not None:
            self._drop(run, f"superseded by attempt {start.attempt} of episode {start.episode}")
        uc = self.uc_mw[:, start.days, : start.horizon]  # [n_loads, E, T]
        self.learner.begin_episode(
            np.transpose(uc, (1, 2, 0)),
            train=start.split == "train",
            seed=start.seed,
            group_sizes=[n for _, n in start.groups],
        )
        self.episode_run = EpisodeRun.begin(start)
        self.latest = self.episode_run.key
        self.outgoing_critic = None  # a new episode: the last one's critic is of no use now
        log_event(
            self.logger,
            "episode begins",
            episode=start.episode,
            attempt=start.attempt,
            split=start.split,
            n_envs=start.n_envs,
        )

    def _drop(self, run: EpisodeRun, why: str) -> None:
        """Leave the attempt in progress: the learner forgets it (nothing learnt, no metrics,
        no checkpoint, sampling as before it)."""
        self.learner.discard_episode()
        run.finished = run.left = True
        log_event(
            self.logger,
            f"episode dropped: {why}",
            logging.WARNING,
            episode=run.start.episode,
            attempt=run.start.attempt,
            t=min(run.next_t.values()),
        )

    def _withdraw(self, key: AttemptKey, why: str) -> None:
        """Tell the DSO this process cannot follow attempt ``key`` (not to be waited for)."""
        if (run := self.following) is not None and run.key == key:
            self._drop(run, why)
        if self.latest is None or key > self.latest:
            self.latest = key
        log_event(self.logger, "withdrawn", episode=key[0], attempt=key[1], why=why)
        self._say_ready(key, withdrawn=True)

    def _group(self, run: EpisodeRun, signal: Signal) -> int:
        return [g for g, _ in run.start.groups].index(signal.start)

    def _settle(self, run: EpisodeRun, signal: Signal) -> None:
        cleared = signal.cleared
        assert cleared is not None
        # an imputed bid, or a day the OPF did not clear, stays out of learning; a day not
        # cleared has no prices, so it stays out of the return and the cost too
        cleared_days = ~cleared.not_cleared[:, None]
        valid = ~cleared.imputed[:, self.cols] & cleared_days
        # who did not bid in this hour, for consensus (such a neighbour is not waited for)
        self.absent = {a for j, a in enumerate(signal.agent_ids) if cleared.imputed[:, j].all()}
        reward, cost = self.learner.settle(
            cleared.dlmp_usd_per_mwh[:, self.cols],
            cleared.ci_t_per_mwh[:, self.cols],
            valid,
            group=self._group(run, signal),
        )
        run.rewards[signal.start].append(np.where(cleared_days, reward, 0.0))
        run.costs[signal.start].append(np.where(cleared_days, cost, 0.0))
        run.imputed_hours += int((~valid).any(axis=0).sum())
        run.absent_slots += int(cleared.imputed[:, self.cols].any(axis=0).sum())

    def _act(self, run: EpisodeRun, signal: Signal) -> None:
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
        demand = checked_demand(
            self.cfg.learner.algo,
            self.learner.act(
                inputs, deterministic=run.start.split == "eval", group=self._group(run, signal)
            ),
            signal.n_envs,
            len(self.own),
        )
        payloads = [
            encode(
                Bid(
                    run=self.cfg.run,
                    episode=signal.episode,
                    attempt=signal.attempt,
                    t=signal.t,
                    start=signal.start,
                    demand_mw=demand[:, i],
                )
            )
            for i in range(len(self.own))
        ]
        run.bids[(signal.t, signal.start)] = payloads
        self._put_bids(payloads)

    def _put_bids(self, payloads: list[bytes]) -> None:
        for agent_id, payload in zip(self.own, payloads, strict=True):
            pub = self.pubs[agent_id]
            if not pub.bid_matched:
                pub.bid_matched = wait_for_subscriber(pub.bid, 10.0)
            pub.bid.put(payload)

    def _finish(self, run: EpisodeRun) -> None:
        """After hour T-1 of every group: learn (train) or record (eval), then Ready; from a
        void attempt nothing at all."""
        start = run.start
        run.finished = True
        if run.void:
            self.learner.discard_episode()
            log_event(
                self.logger,
                "episode void: nothing learnt",
                episode=start.episode,
                attempt=start.attempt,
                digest=state_digest(self.learner.state_dict()),  # as at its last checkpoint
            )
            return
        slots = start.horizon * len(start.groups) * len(self.own)
        if start.split == "train" and run.absent_slots > self.cfg.timing.void_imputed_share * slots:
            # the DSO's void rule for this process alone: it took no part in most of the
            # episode (stopped or cut off while the DSO went on, then read the backlog)
            self._drop(run, f"its bids were imputed in {run.absent_slots} of {slots} hours")
            self._say_ready(run.key, withdrawn=True)
            return

        def total(hourly: dict[int, list[np.ndarray]]) -> np.ndarray:  # [E, own] over hours
            return np.concatenate(
                [np.sum(hourly[g], axis=0) if hourly[g] else np.zeros((n, len(self.own)))
                 for g, n in start.groups]
            )  # fmt: skip

        ret, cost = total(run.rewards), total(run.costs)
        timing: dict[str, float] = {}  # seconds learning and in the consensus round (train)
        if start.split == "train":
            tic = time.perf_counter()
            diag = self.learner.update()
            timing["update_s"] = round(time.perf_counter() - tic, 3)
            distance, heard = self._consensus(start.episode)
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
            rows = metrics_rows(
                start.episode, self.cfg.loads, ret, cost, diag, distance, heard,
                run.imputed_hours, self.kind.metric_names,
            )  # fmt: skip
            append_metrics(self.cfg.metrics_file, rows)
            self.scalars.write(start.episode, metric_scalars(rows))
        else:
            append_eval(
                self.cfg.eval_file,
                self.cfg.loads,
                start.days.tolist(),
                ret,
                cost,
                self.learner.episode_loads(),
            )
        self._say_ready(run.key)
        log_event(
            self.logger,
            "episode done",
            episode=start.episode,
            attempt=start.attempt,
            split=start.split,
            mean_return=float(ret.mean()),
            mean_cost_t=float(cost.mean()),
            **timing,
        )

    def _consensus(self, episode: int) -> tuple[float, int]:
        """Average the shared critic with the neighbours heard from before the deadline (53).

        Waits for the neighbours that bid in the episode's last hour (proof of life: a lost
        token appearance costs nothing) unless their token went since; a critic that arrives
        from another one in time is still mixed in."""
        if not (self.learner.shares_critic and self.cfg.neighbours):
            return math.nan, 0
        assert self.critics is not None
        own_id = self.own[0]
        own = self.learner.critic_vector()
        pub = self.pubs[own_id].critic
        wait_for_subscriber(pub, self.cfg.timing.consensus_deadline_s)
        deadline = time.monotonic() + self.cfg.timing.consensus_deadline_s
        self.outgoing_critic = OutgoingCritic(
            pub, encode(Critic(run=self.cfg.run, episode=episode, round=0, params=own)), deadline
        )
        received: dict[str, np.ndarray] = {}

        def absorb(item: Received | Liveliness | None) -> None:
            if isinstance(item, Liveliness):
                if (neighbour := alive_agent_of(item.key)) is not None:
                    gone = self.neighbours_gone
                    (gone.discard if item.alive else gone.add)(neighbour)
            elif isinstance(item, Received) and isinstance(item.message, Critic):
                sender = agent_of(item.key)
                if (
                    item.message.episode == episode
                    and sender in self.cfg.neighbours
                    and item.message.params.shape == own.shape
                ):
                    received[sender] = item.message.params

        while (item := self.critics.next(0.0)) is not None:  # what arrived while learning
            absorb(item)
        # a neighbour that did not bid in the last hour is stopped or dropped the episode
        awaited = set(self.cfg.neighbours) - self.absent - self.neighbours_gone
        while awaited - set(received) and time.monotonic() < deadline:
            self.outgoing_critic.put_due()
            absorb(self.critics.next(min(CRITIC_REPEAT_S, max(0.0, deadline - time.monotonic()))))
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
        with Bus(cfg.zenoh_config) as bus, ExitStack() as wiring:
            session = bus.session
            wiring.enter_context(self.scalars)  # closed (flushed) however the process ends
            # one injector for both inboxes: one seed, one view of the current episode
            faults = Injector(cfg.faults, self.logger) if cfg.faults else None
            inbox = wiring.enter_context(Inbox(session, self.logger, faults=faults))
            inbox.subscribe(episode_key(cfg.run))
            inbox.subscribe(signal_key(cfg.run))
            inbox.watch_liveliness(alive_dso_key(cfg.run))
            self.critics = wiring.enter_context(Inbox(session, self.logger, faults=faults))
            for neighbour in cfg.neighbours:
                self.critics.subscribe(critic_key(cfg.run, neighbour))
                self.critics.watch_liveliness(alive_agent_key(cfg.run, neighbour))

            def publisher(key: str, droppable: bool = False) -> zenoh.Publisher:
                return wiring.enter_context(declare_publisher(session, key, droppable))

            self.pubs = {
                a: Publishers(
                    bid=publisher(bid_key(cfg.run, a)),
                    ready=publisher(ready_key(cfg.run, a)),
                    critic=publisher(critic_key(cfg.run, a), droppable=True),
                )
                for a in self.own
            }
            for a in self.own:
                wiring.enter_context(declare_token(session, alive_agent_key(cfg.run, a)))
            return self._loop(inbox)

    def _loop(self, inbox: Inbox) -> int:
        while True:
            if self.outgoing_critic is not None:
                self.outgoing_critic.put_due()
            item = inbox.next(CRITIC_REPEAT_S / 2)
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
            # everything that has arrived is read before an hour is stepped: a backlog (this
            # process was stopped or cut off) skips to the newest attempt instead of stepping
            # and learning the stale ones it took no part in
            while item is not None:
                self._receive(item)
                item = inbox.next(0.0)
            self._drain()

    def _receive(self, item: Received | Liveliness) -> None:
        if isinstance(item, Liveliness):
            if item.key == alive_dso_key(self.cfg.run):
                self._dso_liveliness(item.alive)
            return
        msg = item.message
        if self.dso_gone_since is not None:  # heard from: its token's return was lost
            self._dso_liveliness(alive=True)
        if isinstance(msg, EpisodeStart):
            if self.latest is not None and (msg.episode, msg.attempt) <= self.latest:
                log_event(
                    self.logger, "episode start ignored (already seen)", episode=msg.episode,
                    attempt=msg.attempt,
                )  # fmt: skip
                return
            self._begin(msg)
        elif isinstance(msg, Signal):
            self._on_signal(msg)

    def _dso_liveliness(self, alive: bool) -> None:
        """The DSO's token. While it is gone the attempt in progress is kept: a DSO that was
        only cut off or stopped continues it, a restarted one begins a new attempt, which
        replaces it."""
        if alive:
            if self.dso_gone_since is not None:
                gone_s = round(time.monotonic() - self.dso_gone_since, 3)
                log_event(self.logger, "dso back", gone_s=gone_s)
            self.dso_gone_since = None
            return
        self.dso_gone_since = time.monotonic()
        log_event(self.logger, "dso gone", logging.WARNING, episodes_done=self.episodes_done)

    def _on_signal(self, signal: Signal) -> None:
        """Buffer a signal to be stepped in hour order, or answer it if it is a repeat that
        names this process: with the bid it already sent, its Ready, or its withdrawal."""
        key = (signal.episode, signal.attempt)
        asked = not set(self.own).isdisjoint(signal.waiting_for)
        run = self.episode_run
        if run is not None and run.key == key:
            if run.finished or run.stepped(signal):
                if asked:
                    self._answer(run, signal)
                return
        elif self.latest is not None and key <= self.latest:
            if asked:  # an attempt this process left or never began: it is not in it
                self._withdraw(key, "not in this attempt")
            return
        elif signal.t > 0:  # a newer attempt whose start this process missed
            self._withdraw(key, "its start was not seen")
            return
        self.pending[(key, signal.t, signal.start)] = signal

    def _answer(self, run: EpisodeRun, signal: Signal) -> None:
        """A repeated signal names this process: what it sent was lost (or is still on its
        way). The DSO waits for no Ready of a void attempt."""
        if run.left:
            self._withdraw(run.key, "not in this attempt")
        elif signal.t < signal.horizon:
            self._put_bids(run.bids[(signal.t, signal.start)])
        elif run.finished and not run.void:
            self._say_ready(run.key)

    def _drain(self) -> None:
        """Step the buffered signals of the attempt followed in hour order, each group of days
        on its own. Signals and EpisodeStart come from different publishers, so a Signal may
        arrive before its EpisodeStart; it waits here. A signal past the next hour means the
        DSO closed that hour without this process: it cannot follow the attempt and withdraws.
        """
        stepped = True
        while stepped and (run := self.following) is not None:
            stepped = False
            for g, t in list(run.next_t.items()):
                signal = self.pending.pop((run.key, t, g), None)
                if signal is not None and self.following is run:
                    self._step(run, signal)
                    stepped = True
        if (run := self.following) is not None and any(
            key == run.key and t > run.next_t[g] for key, t, g in self.pending
        ):
            self._withdraw(run.key, "a signal was lost")
        self.pending = {
            k: v for k, v in self.pending.items() if self.latest is None or k[0] >= self.latest
        }

    def _say_ready(self, key: AttemptKey, withdrawn: bool = False) -> None:
        episode, attempt = key
        payload = encode(
            Ready(run=self.cfg.run, episode=episode, attempt=attempt, withdrawn=withdrawn)
        )
        for agent_id in self.own:
            self.pubs[agent_id].ready.put(payload)

    def _step(self, run: EpisodeRun, signal: Signal) -> None:
        if signal.n_envs != dict(run.start.groups)[signal.start]:
            self._withdraw(run.key, "signal E differs from EpisodeStart")
            return
        run.next_t[signal.start] += 1
        if signal.cleared is not None:
            self._settle(run, signal)
        if signal.forecast is not None:
            self._act(run, signal)
            return
        run.void |= signal.void
        if all(t > signal.horizon for t in run.next_t.values()):
            self._finish(run)
