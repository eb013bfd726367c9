"""Thin helpers every bus process uses to talk to the router (docs/design.md#session-rules).

Zenoh rules these helpers encode (measured on eclipse-zenoh 1.10, see
docs/experiments.md#zenoh-behaviour):

- open the session from the client config written by ``lcdm router`` (client mode, scouting
  off, the process's own credentials); never fork after a session is open (spawn instead);
- close every session, or the interpreter hangs at exit: use ``Bus`` as a context manager, it
  also turns SIGTERM into a clean close (a main thread blocked in ``Subscriber.recv()`` is
  interrupted); join any thread reading a subscriber after the close, since a daemon thread
  still printing at interpreter shutdown aborts the process;
- publish reliably with congestion control BLOCK (DROP, the default, loses large messages in
  a burst), except what is re-sent until it is heard (critics);
- a put right after a remote subscriber appears can be lost: ``wait_for_subscriber`` first;
- if the router restarts, clients reconnect and re-declare on their own.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import zenoh


def open_session(config_path: Path) -> zenoh.Session:
    """Open a Zenoh session from a client config file (``.json5``); raises if it cannot connect."""
    return zenoh.open(zenoh.Config.from_file(str(config_path)))


class Bus:
    """One process's bus session as a context manager; SIGTERM closes it and exits 0.

    ``with Bus(path) as bus: ...`` opens ``bus.session``; leaving the block, an exception, or
    SIGTERM (raised as ``SystemExit`` in the main thread, so ``finally`` blocks still run)
    closes the session. Install it from the main thread.
    """

    def __init__(self, config_path: Path) -> None:
        self.config_path = Path(config_path)
        self._session: zenoh.Session | None = None
        self._previous: Callable[[int, FrameType | None], Any] | int | None = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Bus is not open: use it as a context manager")
        return self._session

    def __enter__(self) -> Bus:
        self._session = open_session(self.config_path)
        self._previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        signal.signal(signal.SIGTERM, self._previous)
        session, self._session = self._session, None
        if session is not None:
            session.close()


_STOPPING = threading.Event()


def raise_if_stopping() -> None:
    """Raise ``SystemExit(0)`` if SIGTERM arrived: called by every inbox read, so a stop whose
    exception some library swallowed (a handler runs inside native code that checks for
    signals) is still honoured at the process's next read."""
    if _STOPPING.is_set():
        raise SystemExit(0)


def stopping() -> bool:
    """Whether SIGTERM has arrived (the process is being stopped in order)."""
    return _STOPPING.is_set()


def _exit_on_sigterm(_signum: int, _frame: FrameType | None) -> None:
    # SIGTERM is how the launcher (or an operator) asks a process to stop: an orderly stop,
    # so exit 0 once the session is closed. State is never lost to it: every process writes
    # its checkpoints atomically at episode boundaries. The line on stderr (the process's
    # .stderr file under the launcher) says when it arrived, for a stop that took long.
    print(f"SIGTERM at {time.time():.3f}: closing the session", file=sys.stderr, flush=True)
    _STOPPING.set()
    raise SystemExit(0)


def declare_publisher(session: zenoh.Session, key: str, droppable: bool = False) -> zenoh.Publisher:
    """A publisher with reliable delivery and congestion control BLOCK (nothing is dropped), or
    DROP when ``droppable``: for payloads that are re-sent anyway (critics), so a receiver with
    a full queue (a cut link) never holds up the router's other traffic."""
    return session.declare_publisher(
        key,
        congestion_control=(
            zenoh.CongestionControl.DROP if droppable else zenoh.CongestionControl.BLOCK
        ),
        reliability=zenoh.Reliability.RELIABLE,
    )


def wait_for_subscriber(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until some subscriber matches ``publisher``; False if none did within ``timeout_s``.

    Only subscribers the router tells this process about count (``deploy.acl`` tells it of the
    subscriptions that may receive its own keys); a local subscriber counts too. True means
    some subscriber is known, not that a given one is: one declared a moment ago can still
    miss the next put.
    """
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def declare_subscriber(
    session: zenoh.Session, key: str, ring_capacity: int | None = None
) -> zenoh.Subscriber:
    """A subscriber with a channel handler, read with ``recv``/``try_recv``: FIFO by default
    (it blocks the sender when full; the recorder's), or a ring of ``ring_capacity`` samples
    keeping the newest (only the Zenoh behaviour tests use one). The DSO and agent processes
    use neither: every subscription of theirs, critics included, is a callback into
    ``bus_schema.inbox.Inbox``'s unbounded queue, and critics go out on droppable publishers.
    """
    handler = zenoh.handlers.RingChannel(ring_capacity) if ring_capacity else None
    return session.declare_subscriber(key, handler)


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Announce this process alive on ``key`` (e.g. ``keys.alive_agent_key``) until closed."""
    return session.liveliness().declare_token(key)


def declare_liveliness_subscriber(session: zenoh.Session, key: str) -> zenoh.Subscriber:
    """Watch liveliness tokens under ``key``: PUT samples when one appears (including the ones
    already alive), DELETE when it disappears."""
    return session.liveliness().declare_subscriber(key, history=True)


def live_tokens(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> set[str]:
    """The keys of the liveliness tokens alive under ``key`` right now (a liveliness query).

    Zenoh 1.10.2 quirk (measured): in a session that also holds a liveliness subscriber, this
    query intermittently returns no replies; such a process should track liveliness from its
    subscriber's PUT/DELETE samples instead.
    """
    replies = session.liveliness().get(key, timeout=timeout_s)
    return {str(r.ok.key_expr) for r in replies if r.ok is not None}
