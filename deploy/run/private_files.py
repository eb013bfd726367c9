"""A scenario split into one private config per process (mode 0600), each with only what that
process may know (docs/design.md#processes)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel

from bus_schema.fault_gates import FaultGates
from bus_schema.faults import MessageFaults
from bus_schema.files import atomic_write_text
from deploy.faults.plan import FaultPlan, message_faults
from deploy.run.layout import Phase
from deploy.run.spec import RunSpec
from deploy.scenario.model import Scenario
from deploy.scenario.processes import learner_spec, neighbours, speakers
from dso_service.config import DSOConfig
from dso_service.feeder import feeder_of
from dso_service.grid_changes import GridChanges
from dso_service.opf_paths import OPFPath
from load_agent.config import AgentConfig
from load_agent.consensus import weights_row
from load_agent.learner_kind import learner_kind


def dso_config(
    scn: Scenario,
    *,
    run: str,
    zenoh_config: Path,
    episodes: int,
    n_envs: int,
    split: Literal["train", "eval"],
    seed: int,
    clear_groups: int,
    state_dir: Path,
    results_file: Path,
    log_file: Path,
    tensorboard_dir: Path | None = None,
    faults: MessageFaults | None = None,
    fault_gates: FaultGates | None = None,
    grid_changes: GridChanges | None = None,
    opf: OPFPath = "fast",
) -> DSOConfig:
    """The DSO's private config: the scenario's network, agent ids (not their loads), timing
    and connection limits, and where this DSO keeps its files (``lcdm up``, and the fresh DSO
    of ``lcdm replay --into dso`` with its what-if ``grid_changes``)."""
    return DSOConfig(
        run=run,
        network=scn.network,
        zenoh_config=zenoh_config,
        agent_ids=scn.agent_ids,
        episodes=episodes,
        n_envs=n_envs,
        split=split,
        seed=seed,
        horizon=scn.horizon,
        agent_power_factor=scn.agent_power_factor,
        timing=scn.timing,
        clear_groups=clear_groups,
        opf=opf,
        state_dir=state_dir,
        results_file=results_file,
        log_file=log_file,
        tensorboard_dir=tensorboard_dir,
        connection_limit_mw={a.agent_id: a.connection_limit_mw for a in scn.agents},
        grid_changes=grid_changes,
        faults=faults,
        fault_gates=fault_gates,
    )


def write_private(path: Path, model: BaseModel) -> Path:
    """``model`` as JSON at ``path``, readable by its owner only."""
    atomic_write_text(path, model.model_dump_json(indent=1), mode=0o600)
    return path


def _fault_gates(plan: FaultPlan | None, phase: Phase) -> FaultGates | None:
    """The DSO's side of the plan's process faults (none without any)."""
    due = [(i, f.at_episode, f.at_hour) for i, f in plan.process_faults] if plan else []
    return FaultGates(supervisor_log=phase.logs / "supervisor.jsonl", due=due) if due else None


def private_configs(
    spec: RunSpec,
    scn: Scenario,
    phase: Phase,
    episodes: int,
    n_envs: int,
    run: str,
    plan: FaultPlan | None = None,
    links: bool = False,
    tensorboard: Path | None = None,
    zenoh_dir: Path | None = None,
) -> dict[str, DSOConfig | AgentConfig]:
    """Split the scenario: one private config per process, each with only what it may know
    (and, with a fault plan, the message faults it applies to what it receives; with
    ``tensorboard``, its own directory ``tensorboard/<process>`` of TensorBoard scalars), its
    files where ``phase`` lays them out (relative to the process's working directory when
    ``phase`` is: ``lcdm sites plan``), its client config in ``zenoh_dir`` (default the
    phase's ``zenoh/``; a sites bundle's phases share one)."""
    zenoh = zenoh_dir or phase.dir / "zenoh"
    procs_of = speakers(scn.agent_ids, spec.algo)

    def faults(process: str) -> MessageFaults | None:
        if plan is None:
            return None
        return message_faults(plan, process, run, spec.seed, procs_of, links)

    def scalars(process: str) -> Path | None:
        return None if tensorboard is None else tensorboard / process

    configs: dict[str, DSOConfig | AgentConfig] = {
        "dso": dso_config(
            scn,
            run=run,
            zenoh_config=zenoh / "dso.json5",
            episodes=episodes,
            n_envs=n_envs,
            split=phase.split,
            seed=spec.seed,
            clear_groups=spec.clear_groups,
            opf=spec.opf,
            state_dir=phase.dso_state,
            results_file=phase.dso_results,
            log_file=phase.logs / "dso.jsonl",
            tensorboard_dir=scalars("dso"),
            faults=faults("dso"),
            fault_gates=_fault_gates(plan, phase),
        )
    }
    n_res = len(feeder_of(scn.network).assets.res)
    by_id = {a.agent_id: a for a in scn.agents}
    graph = neighbours(scn.agent_ids, scn.edges)
    shares = learner_kind(spec.algo).shares_critic  # networked only: one load per process
    for k, (process, ids) in enumerate(procs_of.items()):
        specs = [by_id[a] for a in ids]
        own = ids[0]
        configs[process] = AgentConfig(
            run=run,
            process=process,
            zenoh_config=zenoh / f"{process}.json5",
            agent_ids=scn.agent_ids,
            loads=[s.model_dump(exclude={"profile", "connection_mw"}) for s in specs],
            uc_mw=[s.meter_mw().tolist() for s in specs],
            n_res=n_res,
            learner=learner_spec(spec.algo, spec.seed, k, spec.learner),
            neighbours=sorted(graph[own]) if shares else [],
            weights=weights_row(own, scn.agent_ids, scn.edges) if shares else {},
            timing=scn.timing,
            checkpoint_dir=phase.checkpoints(process),
            metrics_file=phase.metrics / f"{process}.csv",
            eval_file=phase.eval_file(process),
            log_file=phase.logs / f"{process}.jsonl",
            tensorboard_dir=scalars(process),
            faults=faults(process),
        )
    return configs


def write_private_files(
    spec: RunSpec,
    scn: Scenario,
    phase: Phase,
    episodes: int,
    n_envs: int,
    run: str,
    plan: FaultPlan | None = None,
    links: bool = False,
    tensorboard: Path | None = None,
) -> dict[str, Path]:
    """``private_configs`` written to ``phase.private/<process>.json`` (directory 0700)."""
    for d in (phase.private, phase.logs, phase.metrics):
        d.mkdir(parents=True, exist_ok=True)
    os.chmod(phase.private, 0o700)
    configs = private_configs(spec, scn, phase, episodes, n_envs, run, plan, links, tensorboard)
    return {p: write_private(phase.private / f"{p}.json", c) for p, c in configs.items()}
