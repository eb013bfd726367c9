"""The local multi-process deployment: split a scenario, start and supervise the processes.

One *phase* (training or evaluation) is: a router with an access-control policy for this
run, the DSO, the agent processes and optionally the recorder, each a spawned OS process
with only its own private file. The supervisor restarts a crashed process with backoff; the
phase ends when the DSO has run its episodes, then every process is stopped with SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from bus_schema import children, keys
from bus_schema.faults import MessageFaults
from bus_schema.files import atomic_write_text
from bus_schema.jsonlog import LogTail, read_log
from bus_schema.process_main import FINAL_EXIT_CODES
from deploy import acl
from deploy.faults.evidence import fault_counts
from deploy.faults.plan import FaultPlan, message_faults
from deploy.faults.supervisor import FaultSchedule
from deploy.netns import PORT, ROUTER, Hosts
from deploy.router import router_argv, wait_until_serving, write_router_files
from deploy.scenario import Scenario, load_scenario
from deploy.usage import ProcessUsage, UsageMeter
from dso_service.assets import load_assets
from dso_service.config import DSOConfig
from dso_service.state import STATE_FILE, DSOState
from load_agent.algos import ALGOS, Algo
from load_agent.config import AgentConfig
from load_agent.consensus import weights_row
from load_agent.learner_config import LearnerConfig

USAGE_EVERY_S = 5.0  # how often the supervisor samples every process's PSS and CPU time


class RunSpec(BaseModel):
    """What ``lcdm up`` was asked for; saved as DIR/run.json so ``lcdm eval`` can follow."""

    model_config = ConfigDict(extra="forbid")

    scenario: str
    algo: Algo
    episodes: int = Field(ge=0)
    n_envs: int = Field(ge=1, le=365)
    seed: int = Field(ge=0)
    run: str
    learner: dict[str, Any] = Field(
        default_factory=dict, description="LearnerConfig fields set with --set KEY=VALUE"
    )
    clear_groups: int = Field(
        1, ge=1, le=365, description="groups of days the DSO clears apart each hour (overlap)"
    )

    @field_validator("learner")
    @classmethod
    def _learner_fields(cls, learner: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        if "algo" in info.data:  # else the algo's own error is the one to show
            check_learner_overrides(info.data["algo"], learner)
        return learner


NEW_RUN_DIR = "written by another version of lcdm or with other settings: use a new --run-dir"


def _field_errors(err: ValidationError, what: str) -> list[str]:
    """Each error of ``err`` as ``"<field>: <why>"``, ``what`` naming the model."""

    def line(e: Any) -> str:
        field = ".".join(str(p) for p in e["loc"]) or "(the file)"
        why = f"not a {what} field" if e["type"] == "extra_forbidden" else e["msg"]
        return f"{field}: {why.removeprefix('Value error, ')}"

    return [line(e) for e in err.errors()]


def load_run_spec(path: Path) -> RunSpec:
    """``DIR/run.json``; ValueError naming the file, the field and why it does not fit."""
    try:
        return RunSpec.model_validate_json(path.read_text())
    except ValidationError as err:
        why = "; ".join(_field_errors(err, "run.json"))
        raise ValueError(f"{path}: {why} ({NEW_RUN_DIR})") from None


def check_resumable(phase: Phase, agent_configs: Sequence[Path]) -> None:
    """ValueError naming the file, the field and why, unless every agent checkpoint (and the
    DSO's state) in the run directory loads into the process about to be started on it: else
    each would crash at start and be restarted in vain."""
    try:
        for path in agent_configs:
            cfg = AgentConfig.model_validate_json(path.read_text())
            if cfg.checkpoint_dir.is_dir() and any(cfg.checkpoint_dir.iterdir()):
                from load_agent.checkpoint import check_checkpoint  # loads torch: resumes only

                check_checkpoint(cfg)
        dso_state = phase.dso_state / STATE_FILE
        if dso_state.exists():
            try:
                DSOState.model_validate_json(dso_state.read_text())
            except ValidationError as err:
                why = "; ".join(_field_errors(err, "DSO state"))
                raise ValueError(f"{dso_state}: {why}") from None
    except ValueError as err:
        raise ValueError(f"{err} ({NEW_RUN_DIR})") from None


def learner_config(algo: Algo, seed: int, k: int, overrides: Mapping[str, Any]) -> LearnerConfig:
    """The learner settings of the k-th process of ``speakers``: LearnerConfig's defaults with
    ``overrides``, seeded ``seed * 1000 + k`` (the one seed rule of the launcher and the
    in-process simulator)."""
    return LearnerConfig(algo=algo, seed=seed * 1000 + k, **overrides)


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (``--set``) as a dict; VALUE is read as JSON when it parses
    (``0.05``, ``false``, ``[64, 64]``), else kept as a string (``cmacpo``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def check_learner_overrides(algo: Algo, overrides: Mapping[str, Any]) -> None:
    """Raise ValueError naming the field unless ``overrides`` are valid LearnerConfig fields
    (``algo`` and ``seed`` come from --algo and --seed, not --set)."""
    if fixed := sorted({"algo", "seed"} & set(overrides)):
        raise ValueError(f"--set {fixed[0]}: set by --{fixed[0]}, not --set")
    try:
        LearnerConfig(algo=algo, **overrides)
    except ValidationError as err:
        raise ValueError(f"--set {_field_errors(err, 'LearnerConfig')[0]}") from None


@dataclass(frozen=True)
class Phase:
    """Directory layout of one phase under the run directory."""

    run_dir: Path
    split: Literal["train", "eval"]

    @property
    def dir(self) -> Path:
        return self.run_dir if self.split == "train" else self.run_dir / "eval"

    @property
    def private(self) -> Path:
        return self.dir / "private"

    @property
    def logs(self) -> Path:
        return self.dir / "logs"

    @property
    def metrics(self) -> Path:
        return self.run_dir / "metrics"

    def checkpoints(self, process: str) -> Path:
        return self.run_dir / "checkpoints" / process

    @property
    def dso_state(self) -> Path:
        """The DSO's resumable state: kept with the run's checkpoints when training, private to
        the phase when evaluating (an evaluation starts from episode 0 every time)."""
        return self.checkpoints("dso") if self.split == "train" else self.dir / "dso"

    @property
    def dso_results(self) -> Path:
        return self.dir / "dso_results.jsonl"

    @property
    def agent_eval(self) -> Path:
        """Where each agent writes its own per-day evaluation results."""
        return self.dir / "agent_eval"

    def eval_file(self, process: str) -> Path:
        return self.agent_eval / f"{process}.json"


def _write_private(path: Path, model: BaseModel) -> Path:
    atomic_write_text(path, model.model_dump_json(indent=1), mode=0o600)
    return path


def write_private_files(
    spec: RunSpec,
    scn: Scenario,
    phase: Phase,
    episodes: int,
    n_envs: int,
    run: str,
    plan: FaultPlan | None = None,
    links: bool = False,
) -> dict[str, Path]:
    """Split the scenario: one private config per process, each with only what it may know
    (and, with a fault plan, the message faults it applies to what it receives)."""
    for d in (phase.private, phase.logs, phase.metrics):
        d.mkdir(parents=True, exist_ok=True)
    os.chmod(phase.private, 0o700)
    zenoh = phase.dir / "zenoh"
    procs_of = acl.speakers(scn.agent_ids, spec.algo)

    def faults(process: str) -> MessageFaults | None:
        if plan is None:
            return None
        return message_faults(plan, process, run, spec.seed, procs_of, links)

    files = {
        "dso": _write_private(
            phase.private / "dso.json",
            DSOConfig(
                run=run,
                network=scn.network,
                zenoh_config=zenoh / "dso.json5",
                agent_ids=scn.agent_ids,
                episodes=episodes,
                n_envs=n_envs,
                split=phase.split,
                seed=spec.seed,
                horizon=scn.horizon,
                agent_power_factor=scn.agent_power_factor,
                timing=scn.timing,
                clear_groups=spec.clear_groups,
                state_dir=phase.dso_state,
                results_file=phase.dso_results,
                log_file=phase.logs / "dso.jsonl",
                connection_limit_mw={a.agent_id: a.connection_limit_mw for a in scn.agents},
                faults=faults("dso"),
            ),
        )
    }
    n_res = len(load_assets(scn.network).res)
    by_id = {a.agent_id: a for a in scn.agents}
    graph = acl.neighbours(scn.agent_ids, scn.edges)
    shares = ALGOS[spec.algo].shares_critic  # networked learners only: one load per process
    for k, (process, ids) in enumerate(procs_of.items()):
        specs = [by_id[a] for a in ids]
        own = ids[0]
        files[process] = _write_private(
            phase.private / f"{process}.json",
            AgentConfig(
                run=run,
                process=process,
                zenoh_config=zenoh / f"{process}.json5",
                agent_ids=scn.agent_ids,
                loads=[s.model_dump(exclude={"profile", "connection_mw"}) for s in specs],
                uc_mw=[s.meter_mw().tolist() for s in specs],
                n_res=n_res,
                learner=learner_config(spec.algo, spec.seed, k, spec.learner),
                neighbours=sorted(graph[own]) if shares else [],
                weights=weights_row(own, scn.agent_ids, scn.edges) if shares else {},
                timing=scn.timing,
                checkpoint_dir=phase.checkpoints(process),
                metrics_file=phase.metrics / f"{process}.csv",
                eval_file=phase.eval_file(process),
                log_file=phase.logs / f"{process}.jsonl",
                faults=faults(process),
            ),
        )
    return files


@dataclass
class Supervised:
    """One supervised OS process: restarted with exponential backoff when it crashes."""

    name: str
    argv: list[str]
    stderr_path: Path
    max_restarts: int = 5
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None
    stopping: bool = False
    exit_codes: list[int] = field(default_factory=list)
    next_delay_s: float | None = None  # a planned kill's restart delay instead of the backoff

    def start(self) -> None:
        self.stderr_path.parent.mkdir(parents=True, exist_ok=True)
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


def _python(*args: str) -> list[str]:
    return [sys.executable, *args]


def _logged(log_file: Path, event: str) -> bool:
    """Whether a process's JSON-lines log holds ``event`` yet."""
    return log_file.exists() and any(e.get("event") == event for e in read_log(log_file))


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
) -> PhaseResult:
    """Run one phase to the end of the DSO's episodes; stop everything on return or signal.

    The router is supervised like every other process: restarted on the same endpoint with
    the same credentials. With a fault ``plan``, the supervisor fires its process faults on
    the DSO's clock and the phase directory gets ``faults.json``: what was injected. With
    ``hosts="netns"`` every process runs in its own network namespace (``deploy.netns``),
    removed when the phase ends however it ends."""
    scn = load_scenario(spec.scenario)
    run = spec.run if phase.split == "train" else f"{spec.run}-eval"
    procs_of = acl.speakers(scn.agent_ids, spec.algo)
    roles = acl.roles(procs_of, scn.edges, run)
    names = ["dso", *procs_of, *(["recorder"] if record is not None else [])]
    netns = Hosts(run, names) if hosts == "netns" else None
    files = write_private_files(spec, scn, phase, episodes, n_envs, run, plan, netns is not None)
    check_resumable(phase, [files[process] for process in procs_of])
    if netns is None:
        rfiles = write_router_files(phase.dir, procs_of, scn.edges, run)
    else:
        rfiles = write_router_files(
            phase.dir, procs_of, scn.edges, run, port=PORT, host=netns.address[ROUTER]
        )

    def on_host(name: str, argv: list[str]) -> list[str]:
        return argv if netns is None else netns.wrap(name, argv)

    router = Supervised(
        "router", on_host("router", router_argv(rfiles.router_config)), phase.logs / "router.stderr"
    )
    zdir = phase.dir / "zenoh"
    argv: dict[str, list[str]] = {}
    if record is not None:
        argv["recorder"] = _python(
            "-m",
            "deploy.recorder",
            "--zenoh-config",
            str(zdir / "recorder.json5"),
            "--run",
            run,
            "--out",
            str(record),
            "--scenario",
            spec.scenario,
            "--algo",
            spec.algo,
            "--log",
            str(phase.logs / "recorder.jsonl"),
        )
    for process in procs_of:
        argv[process] = _python("-m", "load_agent", "--config", str(files[process]))
    argv["dso"] = _python("-m", "dso_service", "--config", str(files["dso"]))
    sup = {
        name: Supervised(name, on_host(name, args), phase.logs / f"{name}.stderr")
        for name, args in argv.items()
    }
    everyone = {"router": router, **sup}
    schedule = FaultSchedule(plan, phase.logs / "supervisor.jsonl", netns) if plan else None
    dso_log = LogTail(phase.logs / "dso.jsonl")

    stop_requested: list[int] = []
    previous = {
        s: signal.signal(s, lambda signum, _f: stop_requested.append(signum))
        for s in (signal.SIGINT, signal.SIGTERM)
    }
    live_seen = False  # the DSO has said who is live: deployment.json can be written
    deployed: dict[str, int | None] | None = None  # pids as last written to deployment.json
    last_progress = ""
    dso_code: int | None = None
    meter = UsageMeter()
    next_sample = 0.0

    def pids() -> dict[str, int | None]:
        return {name: s.pid for name, s in everyone.items()}

    try:
        if netns is not None:
            netns.create()
        router.start()
        assert router.proc is not None
        endpoint = wait_until_serving(router.proc, rfiles, 20.0)
        for name, s in sup.items():
            s.start()
            if name == "recorder":
                _wait_for_event(phase.logs / "recorder.jsonl", "recording", 20.0)
        if schedule is not None:
            schedule.watch(phase.logs / "dso.jsonl", everyone)
        while dso_code is None and not stop_requested:
            for name, s in everyone.items():
                code = s.poll(log)
                if name == "dso" and code is not None:
                    dso_code = code
            if time.monotonic() >= next_sample:
                meter.sample(pids())
                next_sample = time.monotonic() + USAGE_EVERY_S
            live_seen = live_seen or any(e.get("event") == "agents live" for e in dso_log.new())
            now = pids()
            if live_seen and now != deployed and None not in now.values():
                meter.sample(now)  # written at first and after every restart: pids current
                _write_deployment(phase, run, endpoint, now, scn, roles, meter, netns)
                deployed = now
            if progress is not None and (line := progress()) and line != last_progress:
                log(line)
                last_progress = line
            time.sleep(0.2)
        if stop_requested:
            log(f"stopping on signal {stop_requested[0]}")
        meter.sample(pids())  # the DSO has ended: the others, at their peak, before they stop
        if deployed is not None:
            live = {name: pid for name, pid in pids().items() if pid is not None}
            _write_deployment(phase, run, endpoint, {**deployed, **live}, scn, roles, meter, netns)
    finally:
        if schedule is not None:
            schedule.finish()
        # the clock first, so no episode runs on without its agents; the router last
        sup["dso"].stop()
        # the rest all at once: stopped one by one, 50 agents took longer than their DSO grace
        for name, s in sup.items():
            if name != "dso":
                s.terminate()
        for name, s in sup.items():
            if name != "dso":
                s.stop()
        router.stop()
        if netns is not None:
            netns.remove()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if plan is not None:
            counts = fault_counts(phase.logs)
            atomic_write_text(phase.dir / "faults.json", json.dumps(counts, indent=1))
    return PhaseResult(
        ok=dso_code == 0 and not stop_requested,
        exit_codes={name: s.exit_codes for name, s in everyone.items()},
        restarts={name: s.restarts for name, s in everyone.items()},
        usage=meter.usage,
    )


def _wait_for_event(log_file: Path, event: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _logged(log_file, event):
            return
        time.sleep(0.1)
    raise TimeoutError(f"{log_file.name}: no {event!r} within {timeout_s} s")


def _write_deployment(
    phase: Phase,
    run: str,
    endpoint: str,
    pids: dict[str, int | None],
    scn: Scenario,
    roles: dict[str, acl.Role],
    meter: UsageMeter,
    netns: Hosts | None = None,
) -> None:
    """deployment.json: who runs where (the run id, each process's pid and the key expressions
    it publishes and announces), with every process's PSS and CPU time as last sampled
    (rewritten when the DSO has ended, so the peaks then cover the whole phase)."""
    usage = {name: u.model_dump() for name, u in meter.usage.items()}
    if netns is not None:  # where each process runs: its namespace and address
        for name in pids:
            host = {"namespace": netns.namespace(name), "address": netns.address[name]}
            usage[name] = {**usage.get(name, {}), **host}
    info = {
        "run": run,
        "key_prefix": keys.run_prefix(run),
        "router": {"endpoint": endpoint, "pid": pids["router"], **usage.get("router", {})},
        "processes": [
            {
                "name": name,
                "pid": pid,
                "publishes": roles[name].publishes,
                "tokens": roles[name].tokens,
                **usage.get(name, {}),
            }
            for name, pid in pids.items()
            if name != "router"
        ],
        "pss_total_peak_kib": meter.total_peak_kib(),
        "comm_edges": [list(e) for e in scn.edges],
        "split": phase.split,
    }
    atomic_write_text(phase.dir / "deployment.json", json.dumps(info, indent=1))
