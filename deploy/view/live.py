"""``lcdm view --run-dir DIR``: follow a running deployment over the bus, as the ``view`` role.

The view connects with the run directory's ``zenoh/view.json5`` (its own Zenoh user, allowed
to receive ``dso/**`` and to watch the DSO's token, nothing else: ``deploy.bus.acl``),
subscribes through a ``bus_schema.inbox.Inbox`` and hands every EpisodeStart, Signal and
BusResults to the ``ViewState``. The team's return per episode is read from the agents'
metrics files (``deploy.run.metrics.episode_totals``) once a second.

It survives what a deployment does: it waits for the run directory and its router
(``router.serving.json``); a router restarted by the supervisor is reconnected to by Zenoh
itself; whenever the serving file changes (a restarted router, a resumed run with new
credentials) the session is opened again; when the evaluation phase's router serves
(``DIR/eval``) it follows that run; when the deployment ends the page keeps the last state.
The DSO counts as alive only while a session sees its token.

``lcdm view --zenoh-config FILE --run RUN --network NET --agents ...`` (a sites bundle's view
folder, ``Remote``) follows one run through a router elsewhere: no run directory, no serving
file (it opens its session until the router answers), no metrics, no allowances.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from bus_schema import keys
from bus_schema.inbox import Inbox, Liveliness, Received
from bus_schema.session import open_session
from deploy.bus import acl
from deploy.bus.router import SERVING_FILE
from deploy.run.layout import Phase
from deploy.run.metrics import episode_totals
from deploy.scenario.model import load_scenario
from deploy.view.document import Document
from deploy.view.feeder import Feeder, feeder_of, network_feeder
from deploy.view.server import Hub
from deploy.view.state import ViewState

POLL_S = 0.25
"""How often the follower looks at the run directory while it waits, and reads the bus."""
METRICS_EVERY_S = 1.0


@dataclass(frozen=True)
class Remote:
    """A run served by a router elsewhere: the view's client config, the run, the network
    (a built-in name) and the agents' ids (a sites bundle's view folder)."""

    config: Path
    run: str
    network: str
    agent_ids: list[str]


@dataclass(frozen=True)
class _Phase:
    run: str
    split: str
    config: Path
    serving: Path | None = None
    """The router's serving file (a run directory's); None: a router elsewhere."""


def _phases(run_dir: Path, run: str) -> list[_Phase]:
    """The training phase and the evaluation phase after it (run id ``<run>-eval``)."""
    train, evaluation = (
        Phase(run_dir, "train").dir / "zenoh",
        Phase(run_dir, "eval").dir / "zenoh",
    )
    return [
        _Phase(run, "train", train / f"{acl.VIEW}.json5", train / SERVING_FILE),
        _Phase(f"{run}-eval", "eval", evaluation / f"{acl.VIEW}.json5", evaluation / SERVING_FILE),
    ]


def _serving_now(phases: list[_Phase]) -> tuple[_Phase, str] | None:
    """The latest phase whose router has served, and its serving file's text ("" for a
    router elsewhere: it serves as far as the view can tell)."""
    for phase in reversed(phases):
        if phase.serving is None:
            return phase, ""
        try:
            return phase, phase.serving.read_text()
        except OSError:
            continue
    return None


class Follower:
    """Follows the run in ``source`` (a run directory, or a ``Remote`` run) until ``stop`` is
    set, publishing to ``hub``."""

    def __init__(
        self, source: Path | Remote, hub: Hub, stop: threading.Event, logger: logging.Logger
    ):
        self.source, self.hub, self.stop, self.logger = source, hub, stop, logger
        self.feeder: Feeder | None = None
        self.state: ViewState | None = None

    def publish(self, status: str) -> None:
        doc = Document(
            source="live",
            status=status,
            feeder=self.feeder,
            state=self.state.snapshot() if self.state is not None else None,
        )
        self.hub.publish(doc.encode())

    def _phases(self) -> list[_Phase] | None:
        """The feeder, the state and the phases to follow (None: stopped while waiting)."""
        if isinstance(self.source, Remote):
            r = self.source
            self.feeder = network_feeder(r.network, r.agent_ids)
            self.state = ViewState(r.run, r.agent_ids, len(self.feeder.bus_names))
            split = "eval" if r.run.endswith("-eval") else "train"
            return [_Phase(r.run, split, r.config)]
        spec_path = self.source / "run.json"
        self.publish(f"waiting for {spec_path}")
        while not spec_path.exists():
            if self.stop.wait(POLL_S):
                return None
        spec = json.loads(spec_path.read_text())
        scenario = load_scenario(spec["scenario"])
        self.feeder = feeder_of(scenario)
        self.state = ViewState(spec["run"], scenario.agent_ids, len(self.feeder.bus_names))
        return _phases(self.source, spec["run"])

    def run(self) -> None:
        phases = self._phases()
        if phases is None:
            return
        assert self.state is not None
        while not self.stop.is_set():
            now = _serving_now(phases)
            if now is None:
                self.publish(f"waiting for the router of run {phases[0].run}")
                self.stop.wait(POLL_S)
                continue
            phase, serving = now
            if phase.run != self.state.run:
                self.state.new_phase(phase.run)
            if not phase.config.exists():
                self.publish(
                    f"{phase.config} is missing: the run's router files predate lcdm view "
                    "(a run started again with lcdm up --run-dir writes them)"
                )
                self.stop.wait(1.0)
                continue
            try:
                session = open_session(phase.config)
            except zenoh.ZError as err:
                self.publish(f"waiting for the router of run {phase.run}: {err}")
                self.stop.wait(POLL_S)
                continue
            try:
                self._follow(session, phase, serving, phases)
            finally:
                session.close()
                # Without a session the DSO's token cannot be seen: its deletion may have been
                # on the way when the router went. The next session's history says it again.
                if self.state.dso_alive:
                    self.state.set_dso_alive(False)
        self.publish("stopped")

    def _follow(
        self, session: zenoh.Session, phase: _Phase, serving: str, phases: list[_Phase]
    ) -> None:
        """Read the bus until stopped or until another router (or phase) serves."""
        assert self.state is not None
        status = f"following run {phase.run} ({phase.split})"
        with Inbox(session, self.logger) as inbox:
            inbox.subscribe(keys.dso_messages(phase.run))
            inbox.watch_liveliness(keys.alive_dso_key(phase.run))
            self.publish(status)
            next_check = 0.0
            while not self.stop.is_set():
                item = inbox.next(POLL_S)
                if isinstance(item, Received):
                    self.state.take(item.message)
                elif isinstance(item, Liveliness):
                    self.state.set_dso_alive(item.alive)
                if item is not None:
                    self.publish(status)
                if time.monotonic() >= next_check:
                    next_check = time.monotonic() + METRICS_EVERY_S
                    version = self.state.version
                    self._read_returns()
                    if self.state.version != version:
                        self.publish(status)
                    if _serving_now(phases) != (phase, serving):
                        return

    def _read_returns(self) -> None:
        assert self.state is not None
        if isinstance(self.source, Remote):
            return  # the agents' metrics are theirs, on their machines
        try:
            totals = episode_totals(Phase(self.source, "train").metrics)
        except (OSError, ValueError, KeyError) as err:  # a row being written: next time
            self.logger.debug("metrics not read: %s", err)
            return
        self.state.set_returns({int(t["episode"]): float(t["return"]) for t in totals})
