"""A bus client process driven by JSON lines on stdin, for the router/ACL tests.

Run as ``python tests/bus_procs.py CONFIG``: opens a session with ``bus_schema.session.Bus``
(exit code 3 and an ``open_failed`` event if it cannot connect), then executes commands:

- ``{"op": "sub", "key": K, "ring": N|null, "raw": bool}``: subscribe, report every sample
  received (``raw``: the whole payload as hex);
- ``{"op": "watch", "key": K}``: liveliness subscriber, report tokens appearing/disappearing;
- ``{"op": "token", "key": K}``: declare a liveliness token;
- ``{"op": "alive", "key": K}``: query the liveliness tokens alive under K;
- ``{"op": "pub", "key": K, "payload": S, "wait": T, "repeat": R, "count": N}``: wait up to
  T s for a matching subscriber (reports whether one matched), then put S (or the bytes of
  ``"hex": H`` instead of ``"payload"``) repeated R times
  (default 1), N times (default 1; with N > 1 each put gets the suffix ``#<i>``);
- ``{"op": "exit"}``: close the session and exit 0.

Every command is acknowledged with ``{"event": "ack", ...}``; samples are reported as
``{"event": "sample", "sub": K, "key": ..., "kind": ..., "payload": ...}``; a payload
longer than 256 bytes is reported as ``digest(payload)``.
``Client`` is the test side: it spawns one such process and collects its events.
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from bus_schema import children
from bus_schema import session as bus

_out = threading.Lock()


def emit(**event: Any) -> None:
    with _out:
        print(json.dumps(event), flush=True)


def digest(payload: bytes) -> str:
    """How a large payload is reported: its length and SHA-256."""
    return f"{len(payload)}:sha256:{hashlib.sha256(payload).hexdigest()}"


def _pump(sub: zenoh.Subscriber, key: str, raw: bool = False) -> None:
    """Report every sample of ``sub`` until its session closes (``raw``: as hex, in full)."""
    try:
        while True:
            s = sub.recv()
            data = s.payload.to_bytes()
            if raw:
                text = data.hex()
            else:
                text = data.decode(errors="replace") if len(data) <= 256 else digest(data)
            emit(event="sample", sub=key, key=str(s.key_expr), kind=str(s.kind), payload=text)
    except Exception:  # the channel is closed when the session closes
        return


def _stdin_lines(poll_s: float = 0.2) -> Iterator[str]:
    """stdin's lines until its end, back in the interpreter every ``poll_s`` while waiting:
    the kernel may hand a SIGTERM to one of Zenoh's threads, and a main thread asleep in
    read() would then never run its Python handler (the likeliest reason why, in one suite
    run at load 3, a client blocked in ``for line in sys.stdin`` had not exited 10 s after its
    SIGTERM)."""
    rest = b""
    while True:
        if not select.select([sys.stdin.fileno()], [], [], poll_s)[0]:
            continue
        chunk = os.read(sys.stdin.fileno(), 1 << 16)
        if not chunk:
            return
        *lines, rest = (rest + chunk).split(b"\n")
        yield from (line.decode() for line in lines)


def serve(session: zenoh.Session, pumps: list[threading.Thread]) -> None:
    """Execute commands from stdin until ``exit`` or end of input; subscriber threads are
    appended to ``pumps`` (they end when the session closes)."""
    entities: list[Any] = []
    publishers: dict[str, zenoh.Publisher] = {}
    for line in _stdin_lines():
        cmd = json.loads(line)
        op, key = cmd["op"], cmd.get("key")
        result: dict[str, Any] = {}
        if op == "exit":
            return
        if op in ("sub", "watch"):
            if op == "sub":
                sub = bus.declare_subscriber(session, key, cmd.get("ring"))
            else:
                sub = bus.declare_liveliness_subscriber(session, key)
            entities.append(sub)
            pumps.append(threading.Thread(target=_pump, args=(sub, key, cmd.get("raw", False))))
            pumps[-1].start()
        elif op == "alive":
            result["alive"] = sorted(bus.live_tokens(session, key))
        elif op == "token":
            entities.append(bus.declare_token(session, key))
        elif op == "pub":
            if key not in publishers:
                publishers[key] = bus.declare_publisher(session, key)
            result["matched"] = bus.wait_for_subscriber(publishers[key], cmd.get("wait", 0.0))
            body = bytes.fromhex(cmd["hex"]) if "hex" in cmd else cmd["payload"].encode()
            data, count = body * cmd.get("repeat", 1), cmd.get("count", 1)
            for i in range(count):
                publishers[key].put(data + f"#{i}".encode() if count > 1 else data)
        else:
            raise ValueError(f"unknown op {op!r}")
        emit(event="ack", op=op, key=key, **result)


def run(config: Path) -> int:
    """Serve commands on a session opened from ``config``; 3 if the session cannot open."""
    opened = False
    pumps: list[threading.Thread] = []
    try:
        with bus.Bus(config) as b:
            opened = True
            emit(event="open")
            serve(b.session, pumps)
    except zenoh.ZError as exc:
        if opened:
            raise
        emit(event="open_failed", error=str(exc))
        return 3
    finally:
        # Join before exit: a thread printing during interpreter shutdown aborts the process.
        for t in pumps:
            t.join()
    return 0


Event = dict[str, Any]


class Client:
    """Test-side handle of one bus client process (spawned, never forked)."""

    def __init__(self, config: Path) -> None:
        self.config = config
        self.proc = children.spawn(
            [sys.executable, __file__, str(config)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.events: list[Event] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.events.append(json.loads(line))
                self._cv.notify_all()

    def wait_for(
        self, pred: Callable[[Event], bool], timeout_s: float, since: int = 0
    ) -> Event | None:
        """The first event from index ``since`` on satisfying ``pred``, waiting up to
        ``timeout_s``; None if none came."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                found = next((e for e in self.events[since:] if pred(e)), None)
                left = deadline - time.monotonic()
                if found is not None or left <= 0:
                    return found
                self._cv.wait(left)

    def opened(self, timeout_s: float = 30.0) -> bool:
        """Whether the process connected (False if the router refused it); a client process
        importing zenoh took over 10 s to get there at load average 12 here."""
        e = self.wait_for(lambda e: e["event"] in ("open", "open_failed"), timeout_s)
        if e is None:
            raise TimeoutError(f"{self.config.name}: neither open nor open_failed")
        return e["event"] == "open"

    def call(self, op: str, timeout_s: float = 10.0, **args: Any) -> Event:
        """Send one command and wait for its acknowledgement."""
        assert self.proc.stdin is not None
        with self._cv:
            n = len(self.events)
        self.proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
        self.proc.stdin.flush()
        key = args.get("key")
        ack = self.wait_for(
            lambda e: e["event"] == "ack" and e["op"] == op and e["key"] == key, timeout_s, n
        )
        if ack is None:
            raise TimeoutError(f"{self.config.name}: no ack for {op} {key}")
        return ack

    def samples(self, **match: str) -> list[Event]:
        """Samples received so far whose fields equal ``match``."""
        with self._cv:
            return [
                e
                for e in self.events
                if e["event"] == "sample" and all(e.get(k) == v for k, v in match.items())
            ]

    def close(self, timeout_s: float = 10.0) -> int:
        """Ask the process to exit; kill it if it does not; return its exit code."""
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps({"op": "exit"}) + "\n")
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


class Listener:
    """A live subscriber in the test's own process: every sample with its arrival time."""

    def __init__(self, config: Path, key: str) -> None:
        self.session = bus.open_session(config)
        self.got: list[tuple[str, bytes, float]] = []
        self.lock = threading.Lock()

        def on(s) -> None:  # noqa: ANN001
            with self.lock:
                self.got.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic()))

        self.sub = self.session.declare_subscriber(key, on)

    def wait(self, n: int, timeout_s: float) -> list[tuple[str, bytes, float]]:
        deadline = time.monotonic() + timeout_s
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # nothing more should come
        with self.lock:
            return list(self.got)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1])))
