"""Batches of ``lcdm up`` runs, each a child process in its own run directory.

``lcdm reproduce`` and ``lcdm faults matrix`` run many trainings the same way: one child
``python -m deploy.cli up ... --run-dir DIR`` per run (the same code path as a user's
``lcdm up``), up to ``jobs`` at once, its output kept in ``DIR/up.log`` and how long it ran and
how it ended in ``DIR/wall.json``: over every part (a run its batch was stopped in is marked
interrupted; the next batch resumes it and adds its time). A run past its time limit is
stopped with SIGTERM (the launcher then stops its deployment). Interrupting the batch stops
every running child.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from pydantic import BaseModel, Field

from bus_schema import children
from bus_schema.files import atomic_write_text

PROGRESS = re.compile(r"episode (\d+)/(\d+)")
"""The launcher's progress line: the last episode every agent has finished."""

STOP_GRACE_S = 90.0
"""After SIGTERM, how long a child may take to stop its deployment before it is killed."""


class Wall(BaseModel):
    """``DIR/wall.json``: a run's wall time over every ``lcdm up`` it took, and how the last
    one ended."""

    wall_s: float = Field(description="seconds over every part (a resumed run adds its own)")
    rc: int
    started_at: float = Field(description="when its first part started (epoch s)")
    ended_at: float
    timed_out: bool = False
    interrupted: bool = Field(
        False, description="stopped by its batch, not ended on its own: to be resumed"
    )
    parts: int = Field(1, description="lcdm up runs it took")


def earlier_wall(run_dir: Path) -> Wall | None:
    """What earlier parts of the run in ``run_dir`` took (None: none, or no readable record)."""
    path = run_dir / "wall.json"
    try:
        return Wall.model_validate_json(path.read_text())
    except (OSError, ValueError):
        return None


def fmt_s(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m{seconds % 60:02d}s"


class Batch:
    """Runs children up to ``jobs`` at a time and keeps the estimate of what is left, in
    units of work (episodes) out of ``total``."""

    def __init__(self, jobs: int, total: float, log: Callable[[str], None]) -> None:
        self.jobs = jobs
        self.total = total
        self.log = log
        self._done: dict[Hashable, float] = {}
        self._lock = threading.Lock()
        self._tic = time.monotonic()
        self._running: list[subprocess.Popen[str]] = []
        self._stopped: set[int] = set()  # pids of the children the batch stopped

    def report(self, head: str, line: str, key: Hashable, done: float) -> None:
        """Log ``head line`` with the elapsed time and the estimate left, ``key`` having
        done ``done`` units."""
        with self._lock:
            self._done[key] = done
            elapsed, units = time.monotonic() - self._tic, sum(self._done.values())
            left = elapsed / max(units, 1) * (self.total - units)
            self.log(f"{head} {line} | elapsed {fmt_s(elapsed)} | estimate left {fmt_s(left)}")

    def up(
        self,
        args: Sequence[str],
        run_dir: Path,
        head: str,
        key: Hashable,
        timeout_s: float | None = None,
    ) -> Wall:
        """``lcdm up ARGS --run-dir RUN_DIR`` to its end (or SIGTERM past ``timeout_s``),
        reporting each progress line; writes and returns ``RUN_DIR/wall.json``, adding the
        parts an earlier, interrupted batch left there."""
        run_dir.mkdir(parents=True, exist_ok=True)
        argv = [sys.executable, "-m", "deploy.cli", "up", *args, "--run-dir", str(run_dir)]
        earlier = earlier_wall(run_dir)
        start, started_at = time.monotonic(), time.time()
        timed_out = threading.Event()
        with (run_dir / "up.log").open("a", encoding="utf-8") as up_log:
            proc = children.spawn(argv, stderr=subprocess.PIPE, stdout=up_log, text=True)
            self._running.append(proc)
            timers = []
            if timeout_s is not None:

                def stop() -> None:
                    timed_out.set()
                    proc.terminate()

                # SIGKILL last: its deployment dies with it (bus_schema.children), unstopped
                timers = [
                    threading.Timer(timeout_s, stop),
                    threading.Timer(timeout_s + STOP_GRACE_S, proc.kill),
                ]
                for timer in timers:
                    timer.daemon = True
                    timer.start()
            assert proc.stderr is not None
            read_to_end = False  # its stderr closes a moment before it exits: that is no stop
            try:
                for line in proc.stderr:
                    up_log.write(line)
                    up_log.flush()
                    if m := PROGRESS.search(line):
                        self.report(head, line.strip(), key, int(m.group(1)))
                read_to_end = True
            finally:  # interrupted: stop the deployment too (it checkpoints; a rerun resumes)
                interrupted = not read_to_end and proc.poll() is None
                if interrupted:
                    proc.terminate()
                    for line in proc.stderr:
                        up_log.write(line)
                code = proc.wait()
                for timer in timers:
                    timer.cancel()
                wall = Wall(
                    wall_s=time.monotonic() - start + (earlier.wall_s if earlier else 0.0),
                    rc=code,
                    started_at=earlier.started_at if earlier else started_at,
                    ended_at=time.time(),
                    timed_out=timed_out.is_set(),
                    interrupted=interrupted or proc.pid in self._stopped,
                    parts=earlier.parts + 1 if earlier else 1,
                )
                atomic_write_text(run_dir / "wall.json", wall.model_dump_json())
        return wall

    def run(self, todo: Sequence[tuple], run_one: Callable[..., None]) -> None:
        """``run_one(*item)`` for every item, ``jobs`` at a time; the first exception (or
        SIGINT, SIGTERM) stops the rest and every running child, and is raised."""
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            with ThreadPoolExecutor(max_workers=self.jobs) as pool:
                futures = [pool.submit(run_one, *item) for item in todo]
                try:
                    for future in as_completed(futures):
                        future.result()
                except BaseException:
                    for f in futures:
                        f.cancel()
                    for proc in self._running:
                        if proc.poll() is None:
                            self._stopped.add(proc.pid)
                            proc.terminate()
                    raise
        finally:
            signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")
