"""The fork server: each child is its own OS process running ``python -m MODULE``, with its
exit code, signals, session and stderr as if exec'd, and none outlives the server."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.run.forkserver import ForkServer

SLEEPER = [sys.executable, "-m", "timeit", "-n", "1", "import time; time.sleep(60)"]


def _gone(pid: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def forks() -> Iterator[ForkServer]:
    server = ForkServer(preload=("json",))
    yield server
    server.close()


def test_a_child_runs_its_module_and_reports_its_exit_code(
    forks: ForkServer, tmp_path: Path
) -> None:
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text('{"a": 1}')
    bad.write_text("{not json")
    ok = forks.spawn([sys.executable, "-m", "json.tool", str(good)], tmp_path / "ok.stderr")
    fail = forks.spawn([sys.executable, "-m", "json.tool", str(bad)], tmp_path / "fail.stderr")
    assert ok.wait(20.0) == 0 and fail.wait(20.0) == 1
    assert "Expecting property name" in (tmp_path / "fail.stderr").read_text()
    assert ok.pid != fail.pid and os.getpid() not in (ok.pid, fail.pid)


def test_a_child_is_signalled_in_its_own_session(forks: ForkServer, tmp_path: Path) -> None:
    child = forks.spawn(SLEEPER, tmp_path / "sleeper.stderr")
    assert os.getsid(child.pid) == child.pid != os.getsid(0)
    child.send_signal(signal.SIGSTOP)
    deadline = time.monotonic() + 10.0
    while Path(f"/proc/{child.pid}/stat").read_text().split()[2] != "T":
        assert time.monotonic() < deadline, "not stopped"
        time.sleep(0.02)
    child.send_signal(signal.SIGCONT)
    assert child.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(0.2)
    child.kill()
    assert child.wait(10.0) == -signal.SIGKILL


def test_no_child_outlives_the_server(tmp_path: Path) -> None:
    server = ForkServer(preload=())
    child = server.spawn(SLEEPER, tmp_path / "sleeper.stderr")
    server.close()
    assert _gone(child.pid)
    assert child.poll() == -signal.SIGKILL


def test_only_python_module_command_lines_are_forked(forks: ForkServer, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="argv: not a `python -m` command line"):
        forks.spawn(["/bin/true"], tmp_path / "x.stderr")
