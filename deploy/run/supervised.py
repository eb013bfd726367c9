"""One supervised OS process of a phase: spawned with its own stderr file, restarted with
exponential backoff when it crashes, signalled by faults, stopped with SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from bus_schema import children
from bus_schema.process_main import FINAL_EXIT_CODES
from deploy.run.forkserver import Forked, ForkServer


@dataclass
class Supervised:
    """One supervised OS process: restarted with exponential backoff when it crashes."""

    name: str
    argv: list[str]
    stderr_path: Path
    max_restarts: int = 5
    forks: ForkServer | None = None  # fork it from this warm interpreter instead of exec
    proc: subprocess.Popen | Forked | None = None
    restarts: int = 0
    restart_at: float | None = None
    stopping: bool = False
    exit_codes: list[int] = field(default_factory=list)
    next_delay_s: float | None = None  # a planned kill's restart delay instead of the backoff

    def start(self) -> None:
        self.stderr_path.parent.mkdir(parents=True, exist_ok=True)
        if self.forks is not None:
            self.proc = self.forks.spawn(self.argv, self.stderr_path)
            return
        with self.stderr_path.open("ab") as err:
            self.proc = children.spawn(
                self.argv, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
            )

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def poll(self, log: Callable[[str], None]) -> int | None:
        """Exit code once it has ended for good (clean exit or out of restarts), else None."""
        if self.proc is None:
            if self.restart_at is not None and time.monotonic() >= self.restart_at:
                self.restart_at = None
                self.start()
                log(f"{self.name}: restarted (restart {self.restarts})")
            return None
        code = self.proc.poll()
        if code is None:
            return None
        self.exit_codes.append(code)
        self.proc = None
        if code in FINAL_EXIT_CODES or self.stopping or self.restarts >= self.max_restarts:
            return code
        self.restarts += 1
        delay = min(30.0, 2.0 ** (self.restarts - 1))
        if self.next_delay_s is not None:
            delay, self.next_delay_s = self.next_delay_s, None
        self.restart_at = time.monotonic() + delay
        log(f"{self.name}: exited with {code}; restarting in {delay:.0f} s")
        return None

    def send(self, signum: int) -> bool:
        """Send a signal (a fault: SIGSTOP, SIGCONT); False if the process is not running."""
        if self.proc is None or self.proc.poll() is not None:
            return False
        self.proc.send_signal(signum)
        return True

    def kill(self, restart_in_s: float | None = None) -> bool:
        """SIGKILL (a fault); restarted like any crash, after ``restart_in_s`` if given."""
        self.next_delay_s = restart_in_s
        return self.send(signal.SIGKILL)

    def terminate(self) -> None:
        """Ask it to stop (SIGTERM) without waiting; ``stop`` then waits for it."""
        self.stopping = True
        self.restart_at = None
        if self.proc is not None and self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float = 20.0) -> int | None:
        if not self.stopping:
            self.terminate()
        if self.proc is None:
            return self.exit_codes[-1] if self.exit_codes else None
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self.exit_codes.append(code)
        self.proc = None
        return code
