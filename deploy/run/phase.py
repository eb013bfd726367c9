"""One phase of a local multi-process deployment: start, supervise and stop its processes.

One *phase* (training or evaluation) is: a router with an access-control policy for this
run, the DSO, the agent processes and optionally the recorder, each a spawned OS process
with only its own private file. The supervisor restarts a crashed process with backoff; the
phase ends when the DSO has run its episodes, then every process is stopped with SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

from bus_schema.files import atomic_write_text
from bus_schema.jsonlog import LogTail, read_log
from deploy.bus import acl
from deploy.bus.netns import PORT, ROUTER, Hosts
from deploy.bus.router import (
    RouterFiles,
    Transport,
    router_argv,
    wait_until_serving,
    write_router_files,
)
from deploy.faults.evidence import fault_counts
from deploy.faults.plan import FaultPlan
from deploy.faults.supervisor import FaultSchedule
from deploy.run.deployment import Deployment
from deploy.run.forkserver import ForkServer
from deploy.run.layout import Phase
from deploy.run.private_files import write_private_files
from deploy.run.spec import RunSpec, check_resumable
from deploy.run.supervised import Supervised
from deploy.run.usage import ProcessUsage, UsageMeter
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers

USAGE_EVERY_S = 5.0  # how often the supervisor samples every process's PSS and CPU time


class PhaseResult(BaseModel):
    ok: bool
    exit_codes: dict[str, list[int]]
    restarts: dict[str, int]
    usage: dict[str, ProcessUsage] = Field(
        default_factory=dict, description="per process (and the router): PSS and CPU time"
    )


def _stamped(message: str) -> None:
    """The launcher's own lines on stderr, each with its UTC time."""
    now = time.time()
    stamp = time.strftime("%H:%M:%S", time.gmtime(now)) + f".{int(now % 1 * 1000):03d}"
    print(f"{stamp} {message}", file=sys.stderr, flush=True)


def _python(*args: str) -> list[str]:
    return [sys.executable, *args]


def _process_argv(
    spec: RunSpec,
    phase: Phase,
    run: str,
    files: Mapping[str, Path],
    agents: list[str],
    record: Path | None,
) -> dict[str, list[str]]:
    """The command line of every process but the router, in start order: the recorder (to hear
    everything from the first message), the agents, then the DSO (the clock)."""
    argv: dict[str, list[str]] = {}
    if record is not None:
        argv["recorder"] = recorder_argv(phase, run, record, spec.scenario, spec.algo, spec.seed)
    for process in agents:
        argv[process] = _python("-m", "load_agent", "--config", str(files[process]))
    argv["dso"] = _python("-m", "dso_service", "--config", str(files["dso"]))
    return argv


def recorder_argv(
    phase: Phase, run: str, out: Path, scenario: str, algo: str, seed: int
) -> list[str]:
    """The recorder's command line for ``run`` of ``phase`` (its router's files, its log
    ``logs/recorder.jsonl``), recording into ``out`` (``wait_for_recorder``: until it does)."""
    return _python(
        "-m",
        "deploy.recording.recorder",
        "--zenoh-config",
        str(phase.dir / "zenoh" / "recorder.json5"),
        "--run",
        run,
        "--out",
        str(out),
        "--scenario",
        scenario,
        "--algo",
        algo,
        "--seed",
        str(seed),
        "--log",
        str(phase.logs / "recorder.jsonl"),
    )


def wait_for_recorder(phase: Phase, timeout_s: float = 20.0) -> None:
    """Wait until the recorder of ``phase`` has subscribed and opened its file."""
    wait_for_event(phase.logs / "recorder.jsonl", "recording", timeout_s)


@dataclass
class _Processes:
    """The supervised processes of one phase: the router, then the others in start order."""

    router: Supervised
    others: dict[str, Supervised]

    @property
    def everyone(self) -> dict[str, Supervised]:
        return {"router": self.router, **self.others}

    def pids(self) -> dict[str, int | None]:
        return {name: s.pid for name, s in self.everyone.items()}

    def start(self, rfiles: RouterFiles, phase: Phase) -> str:
        """Start the router, wait until it serves, then the others (the recorder until it
        records); returns the router's endpoint."""
        self.router.start()
        assert self.router.proc is not None
        endpoint = wait_until_serving(self.router.proc, rfiles, 20.0)
        for name, s in self.others.items():
            s.start()
            if name == "recorder":
                wait_for_recorder(phase)
        return endpoint

    def stop(self) -> None:
        """The clock first, so no episode runs on without its agents; then the rest all at once
        (stopped one by one, 50 agents took longer than their DSO grace); the router last."""
        self.others["dso"].stop()
        rest = [s for name, s in self.others.items() if name != "dso"]
        for s in rest:
            s.terminate()
        for s in rest:
            s.stop()
        self.router.stop()


@contextmanager
def _stop_on_signals() -> Iterator[list[int]]:
    """While inside, SIGINT and SIGTERM are appended to the yielded list instead of acting;
    the previous handlers are restored on leaving."""
    stop_requested: list[int] = []
    previous = {
        s: signal.signal(s, lambda signum, _f: stop_requested.append(signum))
        for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield stop_requested
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _supervise(
    procs: _Processes,
    dso_log: LogTail,
    deployment: Deployment,
    meter: UsageMeter,
    progress: Callable[[], str | None] | None,
    log: Callable[[str], None],
    stop_requested: list[int],
) -> int | None:
    """Poll every process (restarting a crashed one) until the DSO ends or a signal asks to
    stop; meanwhile sample usage every USAGE_EVERY_S, write deployment.json once the DSO has
    said who is live and after every restart, and log each new progress line. Returns the
    DSO's exit code, None when stopped by a signal."""
    live_seen = False  # the DSO has said who is live: deployment.json can be written
    last_progress = ""
    dso_code: int | None = None
    next_sample = 0.0
    while dso_code is None and not stop_requested:
        for name, s in procs.everyone.items():
            code = s.poll(log)
            if name == "dso" and code is not None:
                dso_code = code
        if time.monotonic() >= next_sample:
            meter.sample(procs.pids())
            next_sample = time.monotonic() + USAGE_EVERY_S
        live_seen = live_seen or any(e.get("event") == "agents live" for e in dso_log.new())
        now = procs.pids()
        if live_seen and now != deployment.pids and None not in now.values():
            meter.sample(now)  # written at first and after every restart: pids current
            deployment.write(now, meter)
        if progress is not None and (line := progress()) and line != last_progress:
            log(line)
            last_progress = line
        time.sleep(0.2)
    return dso_code


def run_phase(
    spec: RunSpec,
    phase: Phase,
    episodes: int,
    n_envs: int,
    record: Path | None = None,
    progress: Callable[[], str | None] | None = None,
    log: Callable[[str], None] = _stamped,
    plan: FaultPlan | None = None,
    hosts: Literal["local", "netns"] = "local",
    tensorboard: Path | None = None,
    transport: Transport = "tcp",
) -> PhaseResult:
    """Run one phase to the end of the DSO's episodes; stop everything on return or signal.

    The router is supervised like every other process: restarted on the same endpoint with
    the same credentials. With a fault ``plan``, the supervisor fires its process faults on
    the DSO's clock and the phase directory gets ``faults.json``: what was injected. With
    ``hosts="netns"`` every process runs in its own network namespace (``deploy.bus.netns``),
    removed when the phase ends however it ends. With ``tensorboard``, each process writes its
    TensorBoard scalars into ``tensorboard/<process>``. With ``transport="tls"`` every link is
    mutual TLS and the router knows each process by its certificate (``deploy.bus.tls``)."""
    scn = load_scenario(spec.scenario)
    run = spec.run if phase.split == "train" else f"{spec.run}-eval"
    procs_of = speakers(scn.agent_ids, spec.algo)
    names = ["dso", *procs_of, *(["recorder"] if record is not None else [])]
    netns = Hosts(run, names) if hosts == "netns" else None
    files = write_private_files(
        spec, scn, phase, episodes, n_envs, run, plan, netns is not None, tensorboard
    )
    check_resumable(phase, [files[process] for process in procs_of])
    if netns is None:
        rfiles = write_router_files(phase.dir, procs_of, scn.edges, run, transport=transport)
    else:
        rfiles = write_router_files(
            phase.dir,
            procs_of,
            scn.edges,
            run,
            port=PORT,
            host=netns.address[ROUTER],
            transport=transport,
        )

    def on_host(name: str, argv: list[str]) -> list[str]:
        return argv if netns is None else netns.wrap(name, argv)

    argv = _process_argv(spec, phase, run, files, list(procs_of), record)
    forks = ForkServer() if netns is None else None  # (a fork cannot enter a namespace)
    procs = _Processes(
        Supervised(
            "router",
            on_host("router", router_argv(rfiles.router_config)),
            phase.logs / "router.stderr",
        ),
        {
            name: Supervised(name, on_host(name, args), phase.logs / f"{name}.stderr", forks=forks)
            for name, args in argv.items()
        },
    )
    roles = acl.roles(procs_of, scn.edges, run)
    schedule = FaultSchedule(plan, phase.logs / "supervisor.jsonl", netns) if plan else None
    meter = UsageMeter()
    dso_code: int | None = None
    started = time.time()
    with _stop_on_signals() as stop_requested:
        try:
            if netns is not None:
                netns.create()
            endpoint = procs.start(rfiles, phase)
            deployment = Deployment(phase, run, endpoint, roles, scn.edges, netns)
            if schedule is not None:
                schedule.watch(phase.logs / "dso.jsonl", procs.everyone)
            dso_log = LogTail(phase.logs / "dso.jsonl")
            dso_code = _supervise(procs, dso_log, deployment, meter, progress, log, stop_requested)
            if stop_requested:
                log(f"stopping on signal {stop_requested[0]}")
            meter.sample(procs.pids())  # the DSO has ended: the others, at their peak, first
            if deployment.pids is not None:
                live = {name: pid for name, pid in procs.pids().items() if pid is not None}
                deployment.write({**deployment.pids, **live}, meter)
        finally:
            if schedule is not None:
                schedule.finish()
            procs.stop()
            if forks is not None:
                forks.close()
            if netns is not None:
                netns.remove()
            if plan is not None:
                counts = fault_counts(phase.logs)
                atomic_write_text(phase.dir / "faults.json", json.dumps(counts, indent=1))
    # a DSO stopped from outside (SIGTERM) exits 0 too, but without saying it is done
    done = [e for e in LogTail(phase.logs / "dso.jsonl").new() if e.get("event") == "dso done"]
    finished = any(e["time"] >= started for e in done)
    return PhaseResult(
        ok=dso_code == 0 and finished and not stop_requested,
        exit_codes={name: s.exit_codes for name, s in procs.everyone.items()},
        restarts={name: s.restarts for name, s in procs.everyone.items()},
        usage=meter.usage,
    )


def wait_for_event(log_file: Path, event: str, timeout_s: float) -> None:
    """Wait until a process's JSON-lines log holds ``event``; TimeoutError past ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log_file.exists() and any(e.get("event") == event for e in read_log(log_file)):
            return
        time.sleep(0.1)
    raise TimeoutError(f"{log_file.name}: no {event!r} within {timeout_s} s")
