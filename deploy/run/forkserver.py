"""A warm interpreter that forks a phase's Python processes with their imports already done.

An agent process spends about 2 s of CPU importing torch before it does anything, the DSO
about 1 s importing cvxpy; a phase starts six of them, and every restart after a crash pays it
again. The fork server imports those modules once (``PRELOAD``) and then forks one child per
request, each running ``python -m MODULE ARGS`` as its own OS process with its own pid, session,
stderr file and private config, as if exec'd: the child returns from :func:`serve`, runs the
module as ``__main__`` and exits with its status (:func:`main`).

Zenoh forbids a fork once a session is open; the server opens none (its children open their
own). The server is single-threaded (a fork copies only the forking thread, so a lock held by
another thread would be held forever in the child): it waits on its request pipe and on a
SIGCHLD wake-up pipe with ``select``, and reports each child's exit code (negative: the
signal, as ``subprocess``) on its stdout. Children cannot outlive it (``PR_SET_PDEATHSIG``),
and it cannot outlive the thread that started it (``bus_schema.children``), so a SIGKILLed
``lcdm up`` still leaves nothing behind.

The client side, :class:`ForkServer`, hands out :class:`Forked` handles with the part of
``subprocess.Popen``'s interface the supervisor uses (pid, poll, wait, send_signal, kill).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import os
import runpy
import select
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path

from pydantic import BaseModel, ConfigDict

from bus_schema import children

PRELOAD = ("load_agent.process", "dso_service.process")
"""What the server imports before its first fork: the agent's and the DSO's processes."""


class _Request(BaseModel):
    """One child to fork: ``python -m module *args`` with stderr appended to ``stderr``."""

    model_config = ConfigDict(extra="forbid")

    module: str
    args: list[str]
    stderr: Path


class _Report(BaseModel):
    """The server's answer: a child forked (``code`` None) or a child ended (its exit code)."""

    pid: int
    code: int | None = None


def _write(fd: int, report: _Report) -> None:
    os.write(fd, report.model_dump_json().encode() + b"\n")


def _become_child(req: _Request, server: int, wake: tuple[int, int]) -> None:
    """In the forked child: its own session, stdin/stdout on /dev/null, stderr to its file,
    killed with the server, then ``sys.argv`` as ``python -m`` would set it."""
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    for fd in wake:
        os.close(fd)
    os.setsid()
    children.die_with(server)
    null = os.open(os.devnull, os.O_RDWR)
    err = os.open(req.stderr, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    for fd, onto in ((null, 0), (null, 1), (err, 2)):
        os.dup2(fd, onto)
    os.close(null)
    os.close(err)
    sys.argv = [req.module, *req.args]


def serve(preload: tuple[str, ...] = PRELOAD) -> _Request:
    """Import ``preload``, then fork a child per request line on stdin until stdin closes
    (then exit). Returns only in a child: the request it is to run."""
    for module in preload:
        importlib.import_module(module)
    server = os.getpid()
    wake = os.pipe()
    os.set_blocking(wake[1], False)
    signal.set_wakeup_fd(wake[1])
    signal.signal(signal.SIGCHLD, lambda _s, _f: None)
    out, pending = sys.stdout.fileno(), b""
    while True:
        readable, _, _ = select.select([0, wake[0]], [], [])
        if wake[0] in readable:
            os.read(wake[0], 4096)
            while True:
                try:
                    pid, status = os.waitpid(-1, os.WNOHANG)
                except ChildProcessError:
                    break
                if pid == 0:
                    break
                _write(out, _Report(pid=pid, code=os.waitstatus_to_exitcode(status)))
        if 0 in readable:
            data = os.read(0, 65536)
            if not data:
                sys.exit(0)  # the client is gone: its children die with this process
            lines = (pending + data).split(b"\n")
            pending = lines.pop()
            for line in lines:
                req = _Request.model_validate_json(line)
                set_up = os.pipe()  # closed by the child once it is set up (or dead)
                pid = os.fork()
                if pid == 0:
                    os.close(set_up[0])
                    _become_child(req, server, wake)
                    os.close(set_up[1])
                    return req
                os.close(set_up[1])
                os.read(set_up[0], 1)
                os.close(set_up[0])
                _write(out, _Report(pid=pid))


class Forked:
    """A child of the fork server, handled like a ``subprocess.Popen``."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self._server = server
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        self.returncode = self._server.exit_code(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        code = self._server.exit_code(self.pid, timeout)
        if code is None:
            raise subprocess.TimeoutExpired([str(self.pid)], timeout or 0.0)
        self.returncode = code
        return code

    def send_signal(self, signum: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, signum)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The client: starts the server, asks it for children, collects their exit codes."""

    def __init__(self, preload: tuple[str, ...] = PRELOAD) -> None:
        self._proc = children.spawn(
            [sys.executable, "-m", "deploy.run.forkserver", *preload],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,
        )
        self._codes: dict[int, int] = {}
        self._forked: list[int] = []
        self._changed = threading.Condition()
        self._lock = threading.Lock()  # one request and its answer at a time
        self._reader = threading.Thread(target=self._read, name="forkserver", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            report = _Report.model_validate_json(line)
            with self._changed:
                if report.code is None:
                    self._forked.append(report.pid)
                else:
                    self._codes[report.pid] = report.code
                self._changed.notify_all()
        with self._changed:  # the server has ended, and its children with it
            self._changed.notify_all()

    def spawn(self, argv: list[str], stderr: Path) -> Forked:
        """Fork ``argv`` (``[python, -m, module, *args]``) with stderr appended to ``stderr``;
        returns once the child is in its own session with its stderr and death signal set."""
        if argv[:2] != [sys.executable, "-m"]:
            raise ValueError(f"argv: not a `python -m` command line: {argv}")
        req = _Request(module=argv[2], args=argv[3:], stderr=stderr)
        assert self._proc.stdin is not None
        with self._lock, self._changed:
            n = len(self._forked)
            self._proc.stdin.write(req.model_dump_json().encode() + b"\n")
            self._proc.stdin.flush()
            while len(self._forked) == n:
                if self._proc.poll() is not None:
                    raise RuntimeError(f"the fork server ended with {self._proc.returncode}")
                self._changed.wait(1.0)
            return Forked(self, self._forked[-1])

    def exit_code(self, pid: int, timeout: float | None = 0.0) -> int | None:
        """``pid``'s exit code once it has ended (waiting up to ``timeout``; None: forever)."""
        with self._changed:
            self._changed.wait_for(
                lambda: pid in self._codes or self._proc.poll() is not None, timeout
            )
            if pid not in self._codes and self._proc.poll() is not None:
                return -signal.SIGKILL  # the server is gone: its children were killed with it
            return self._codes.get(pid)

    def close(self) -> None:
        """End the server (its remaining children are SIGKILLed with it: stop them first)."""
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join()


def _exit_code(e: SystemExit) -> int:
    """The status ``sys.exit(e.code)`` gives (a message is printed, status 1)."""
    if e.code is None or isinstance(e.code, int):
        return e.code or 0
    print(e.code, file=sys.stderr)
    return 1


def main() -> None:
    """Serve; in a child, run its module as ``__main__`` and leave with its exit status after
    the atexit handlers (logging's flush among them) and a flush of the standard streams, but
    without the interpreter's finalization: with torch and cvxpy loaded it took 1-4 s, which a
    phase's stop waited for (every process closes its session and files in with-blocks)."""
    req = serve(tuple(sys.argv[1:]) or PRELOAD)
    code = 0
    try:
        runpy.run_module(req.module, run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = _exit_code(e)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(ValueError, OSError):  # closed by the module, or gone
                stream.flush()
        os._exit(code)


if __name__ == "__main__":
    main()
