"""Real deployments for the integration tests: ``lcdm`` as a user runs it, and its outputs.

``up`` runs ``lcdm up`` to the end; ``up_until`` stops it (SIGTERM to ``lcdm up``, the orderly
stop) as soon as the run shows what a test waits for, instead of running a fixed number of
episodes long enough for the slowest machine. ``fast_scenario`` is ieee33 (or another
scenario file) with short deadlines (``FAST``). The readers return what the processes wrote:
their JSON-lines logs and metrics. The session-scoped runs that several modules read are
fixtures in ``conftest.py``.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from bus_schema import children
from bus_schema.jsonlog import read_log


@dataclass(frozen=True)
class SharedRouter:
    """The session's router: clients connect with ``zenoh / f"{process}.json5"``."""

    run_dir: Path  # holds zenoh/ only: a test writes its own files under its tmp_path
    endpoint: str

    @property
    def zenoh(self) -> Path:
        return self.run_dir / "zenoh"


REPLAY_RUN = "rp-1"  # the one run the shared router's replay role may publish under


FAST = {
    "start_deadline_s": 60.0,
    "rejoin_deadline_s": 8.0,
    "bid_deadline_s": 3.0,
    "ready_deadline_s": 60.0,
    "consensus_deadline_s": 5.0,
    "dso_grace_s": 120.0,  # a DSO restart takes 10-45 s on a loaded machine
}


def lcdm(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """``lcdm ARGS`` in a subprocess, output captured."""
    return children.run(
        [sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def fast_scenario(
    tmp: Path, timing: dict[str, float] | None = None, template: Path | None = None
) -> Path:
    """ieee33 (or the scenario file ``template``, with the files beside it) with the FAST
    deadlines (and ``timing`` over them), written under ``tmp``."""
    if template is None:
        text = resources.files("deploy.scenario.builtin").joinpath("ieee33.toml").read_text()
        path = tmp / "ieee33.toml"
    else:
        text, path = template.read_text(), tmp / template.name
        for beside in template.parent.iterdir():  # its assets, relative to it
            if beside.is_file() and beside != template:
                shutil.copy(beside, tmp / beside.name)
    fields = {**FAST, **(timing or {})}
    table = "[timing]\n" + "".join(f"{k} = {v}\n" for k, v in fields.items())
    text, n = re.subn(r"\[timing\]\n(?:[a-z_]+ = [^\n]+\n)+", table, text)
    assert n == 1
    path.write_text(text)
    return path


def up_argv(
    tmp: Path,
    name: str,
    episodes: int,
    plan: str | None,
    seed: int = 5,
    groups: int = 1,
    timing: dict[str, float] | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """``lcdm up`` on the FAST scenario (``timing`` over it; E = ``groups``, each day its own
    group of clearing; no eval) into ``tmp/name``, with fault plan ``plan`` (TOML text) if
    given, and the further arguments ``extra``."""
    argv = [
        sys.executable, "-m", "deploy.cli", "up", "--scenario", str(fast_scenario(tmp, timing)),
        "--episodes", str(episodes), "--envs", str(groups), "--clear-groups", str(groups),
        "--seed", str(seed), "--run-dir", str(tmp / name), "--no-eval",
    ]  # fmt: skip
    if plan is not None:
        (tmp / f"{name}.toml").write_text(plan)
        argv += ["--faults", str(tmp / f"{name}.toml")]
    return [*argv, *extra]


def up(
    tmp: Path,
    name: str,
    episodes: int,
    plan: str | None,
    seed: int = 5,
    groups: int = 1,
    timing: dict[str, float] | None = None,
    extra: Sequence[str] = (),
) -> Path:
    """``up_argv``'s run to the end; it must succeed. The run directory."""
    argv = up_argv(tmp, name, episodes, plan, seed, groups, timing, extra)
    done = children.run(argv, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-4000:]
    return tmp / name


def up_until(
    argv: list[str], run_dir: Path, until: Callable[[Path], bool], timeout_s: float = 400
) -> None:
    """Run ``lcdm up`` (``argv``, into ``run_dir``) until ``until(run_dir)`` holds, then stop it
    with SIGTERM; fails if the condition never held. What SIGTERM to ``lcdm up`` must do is
    asserted here, on every run stopped so: it exits 1 (stopped before its episodes were done),
    every process it started has ended (the pids in deployment.json) and each exited 0."""
    proc = children.spawn(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pids: list[int] = []
    try:
        deadline = time.monotonic() + timeout_s
        met = False
        while not met and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
            met = until(run_dir)
        stopped = proc.poll() is None
        if stopped:
            info = json.loads((run_dir / "deployment.json").read_text())
            pids = [info["router"]["pid"], *(p["pid"] for p in info["processes"])]
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert met or until(run_dir), f"the run ended without meeting its condition: {err[-4000:]}"
    if stopped:
        assert proc.returncode == 1, err[-4000:]
    for pid in pids:
        assert ended(pid), f"pid {pid} still runs"
    result = json.loads((run_dir / "train_result.json").read_text())
    assert all(codes[-1] == 0 for codes in result["exit_codes"].values()), result


def ended(pid: int) -> bool:
    """Not running: gone, or a zombie (killed, not yet reaped by whoever adopted it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def log(run_dir: Path, process: str) -> list[dict]:
    """Every entry of ``process``'s log (absent: none yet)."""
    path = run_dir / "logs" / f"{process}.jsonl"
    return read_log(path) if path.exists() else []


def events(run_dir: Path, process: str, event: str) -> list[dict]:
    return [e for e in log(run_dir, process) if e["event"] == event]


def metrics(run_dir: Path, process: str) -> list[dict[str, str]]:
    with (run_dir / "metrics" / f"{process}.csv").open() as f:
        return list(csv.DictReader(f))


def trained_after(process: str, episode: int, n: int) -> Callable[[Path], bool]:
    """A condition for ``up_until``: ``process`` has trained ``n`` episodes after ``episode``
    and is in step with the DSO (its last one is at least the last the DSO has done: not an
    agent still working through episodes the DSO ran without it). Its metrics are written
    before it logs an episode done."""

    def met(run_dir: Path) -> bool:
        done = [
            e["episode"]
            for e in events(run_dir, process, "episode done")
            if e["split"] == "train" and e["episode"] > episode
        ]
        dso = [e["episode"] for e in events(run_dir, "dso", "episode done")]
        return len(done) >= n and max(done) >= max(dso, default=0)

    return met
