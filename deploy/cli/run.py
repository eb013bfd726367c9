"""``lcdm up`` and ``lcdm eval``: train over a local deployment, evaluate its checkpoints."""

from __future__ import annotations

import argparse
import json
import secrets
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from deploy.cli.algo import add_algo
from deploy.cli.bus import add_transport, check_transport
from deploy.cli.faults import checked_plan
from dso_service.opf_paths import OPF_PATHS

if TYPE_CHECKING:
    from deploy.bus.router import Transport


def add_training_args(p: argparse.ArgumentParser, seed_help: str) -> None:
    """The arguments ``lcdm up`` and ``lcdm simulate`` share: what to train, and how to eval."""
    p.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    add_algo(p, "the learner of every agent process")
    p.add_argument("--episodes", type=int, default=150, help="training episodes (default 150)")
    p.add_argument(
        "--envs", dest="n_envs", type=int, default=8, help="parallel days per episode E (default 8)"
    )
    p.add_argument("--seed", type=int, default=0, help=seed_help)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a learner setting (a field of the learner's settings model: "
        "LearnerConfig for the built-in ones, e.g. kl_delta=0.05, or a plug-in's Settings); "
        "repeatable; VALUE is JSON or a plain string",
    )
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
    p.add_argument(
        "--eval-envs",
        dest="eval_n_envs",
        type=int,
        default=0,
        help="E of the evaluation (default: all test days)",
    )
    p.add_argument(
        "--opf",
        default="fast",
        choices=list(OPF_PATHS),
        help="the DSO's OPF path: fast (one small problem per day, the default) or reference "
        "(the cvxpy block of E days)",
    )
    p.add_argument(
        "--tensorboard",
        type=Path,
        default=None,
        metavar="DIR",
        help="write TensorBoard scalars of every training episode into DIR/<process> "
        "(needs the tensorboard extra)",
    )


def check_tensorboard(args: argparse.Namespace) -> None:
    """Fail before anything starts if ``--tensorboard`` is given without its package."""
    from bus_schema.scalars import require_tensorboard

    if args.tensorboard is not None:
        try:
            require_tensorboard()
        except ImportError as err:
            raise ValueError(str(err)) from err


def add_up(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    up = sub.add_parser(
        "up",
        help="start router, DSO and agents; train; then evaluate on the test days",
        description="Start the router, the DSO and the agent processes (and the recorder), "
        "supervise them, train for --episodes, then evaluate (unless --no-eval).",
    )
    add_training_args(up, seed_help="seed of the DSO and the learners")
    up.add_argument(
        "--clear-groups",
        type=int,
        default=1,
        help="groups of days the DSO clears apart each hour, overlapping the agents' bids "
        "(default 1)",
    )
    up.add_argument(
        "--run-dir", type=Path, default=None, help="default runs/<scenario>-<algo>-<time>"
    )
    up.add_argument("--record", type=Path, default=None, help="record all bus traffic to FILE")
    up.add_argument(
        "--faults",
        type=Path,
        default=None,
        metavar="PLAN",
        help="inject the faults of a TOML fault plan into training (see lcdm faults check)",
    )
    up.add_argument(
        "--hosts",
        default="local",
        choices=["local", "netns"],
        help="local: every process on loopback; netns: each in its own network namespace "
        "with its own address on a bridge (needs root and ip netns)",
    )
    add_transport(up)
    up.set_defaults(func=cmd_up)


def _run_dir(args: argparse.Namespace) -> Path:
    if args.run_dir is not None:
        return Path(args.run_dir)
    algo = args.algo.rpartition(":")[2]  # a plug-in by its class name
    return Path("runs") / f"{Path(args.scenario).stem}-{algo}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_up(args: argparse.Namespace) -> int:
    from bus_schema.files import atomic_write_text
    from bus_schema.jsonlog import read_log
    from deploy.run.layout import Phase
    from deploy.run.metrics import progress_line
    from deploy.run.phase import run_phase
    from deploy.run.spec import RunSpec, check_learner_overrides, load_run_spec, parse_settings
    from deploy.scenario.model import load_scenario

    n_agents = len(load_scenario(args.scenario).agents)  # fail early, naming the field
    check_tensorboard(args)
    check_transport(args)
    learner = parse_settings(args.set)
    check_learner_overrides(args.algo, learner)
    plan = None if args.faults is None else checked_plan(args.faults, args.scenario, args.algo)
    if args.hosts == "netns":
        from deploy.bus.netns import unavailable

        if (why := unavailable()) is not None:
            print(f"error: {why}", file=sys.stderr)
            return 2
    run_dir = _run_dir(args)
    run_dir.mkdir(parents=True, exist_ok=True)
    spec_path = run_dir / "run.json"
    if spec_path.exists():
        spec = load_run_spec(spec_path)
        print(f"resuming {run_dir} (run {spec.run})", file=sys.stderr)
        if args.set and learner != spec.learner:
            raise ValueError(f"--set: {run_dir} was started with {spec.learner}; keep them")
        spec = spec.model_copy(update={"episodes": args.episodes})
    else:
        spec = RunSpec(
            scenario=args.scenario,
            algo=args.algo,
            episodes=args.episodes,
            n_envs=args.n_envs,
            seed=args.seed,
            run=f"r{secrets.token_hex(4)}",
            clear_groups=args.clear_groups,
            opf=args.opf,
            learner=learner,
        )
    atomic_write_text(spec_path, spec.model_dump_json(indent=1))
    if plan is not None:
        atomic_write_text(run_dir / "fault_plan.json", plan.model_dump_json(indent=1))
    phase = Phase(run_dir, "train")
    print(
        f"lcdm up: {spec.scenario}, {spec.algo}, {spec.episodes} episodes x {spec.n_envs} days, "
        f"run dir {run_dir}",
        file=sys.stderr,
    )
    result = run_phase(
        spec,
        phase,
        spec.episodes,
        spec.n_envs,
        record=args.record,
        progress=lambda: progress_line(phase.metrics, spec.episodes, n_agents),
        plan=plan,
        hosts=args.hosts,
        tensorboard=args.tensorboard,
        transport=args.transport,
    )
    atomic_write_text(run_dir / "train_result.json", result.model_dump_json(indent=1))
    if not result.ok:
        dso_log = phase.logs / "dso.jsonl"
        entries = read_log(dso_log) if dso_log.exists() else []
        gave_up = [e["event"] for e in entries if e["event"].startswith("giving up")]
        why = f" (the DSO is {gave_up[-1]})" if gave_up else ""
        if not gave_up and result.exit_codes["dso"][-1:] == [0]:
            why = " (the DSO was stopped before its episodes were done)"
        print(f"training did not finish{why}: {result.exit_codes}", file=sys.stderr)
        return 1
    if args.no_eval:
        return 0
    return _evaluate(run_dir, args.eval_n_envs, args.transport)


def _evaluate(run_dir: Path, n_envs: int, transport: Transport) -> int:
    from bus_schema.files import atomic_write_text
    from deploy.run.layout import Phase
    from deploy.run.metrics import eval_table, summarize_eval
    from deploy.run.phase import run_phase
    from deploy.run.spec import load_run_spec
    from dso_service.days import eval_episodes
    from dso_service.profiles import load_profiles

    spec_path = run_dir / "run.json"
    if not spec_path.exists():
        print(f"error: --run-dir {run_dir}: no run.json (not a run directory)", file=sys.stderr)
        return 2
    spec = load_run_spec(spec_path)
    n_test = len(load_profiles().test_days)
    n_envs = n_envs or n_test
    episodes = eval_episodes(n_envs)
    phase = Phase(run_dir, "eval")
    stale = [phase.dso_results, *phase.agent_eval.glob("*.json"), *phase.dso_state.glob("*.json")]
    for path in stale:
        path.unlink(missing_ok=True)
    print(f"lcdm eval: {n_test} test days, {episodes} episode(s) x {n_envs}", file=sys.stderr)
    result = run_phase(spec, phase, episodes, n_envs, transport=transport)
    if not result.ok:
        print(f"evaluation did not finish: {result.exit_codes}", file=sys.stderr)
        return 1
    summary = summarize_eval(phase.agent_eval, phase.dso_results)
    summary["algo"], summary["scenario"] = spec.algo, spec.scenario
    atomic_write_text(run_dir / "eval.json", json.dumps(summary, indent=1))
    print(eval_table(summary))
    return 0


def add_eval(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ev = sub.add_parser(
        "eval",
        help="run the trained policies deterministically on the held-out days",
        description="Evaluate a run directory's checkpoints on the held-out test days over a "
        "fresh deployment; writes DIR/eval.json and prints the table.",
    )
    ev.add_argument("--run-dir", required=True, type=Path, help="a directory made by lcdm up")
    ev.add_argument(
        "--envs", dest="n_envs", type=int, default=0, help="days per episode (default: all)"
    )
    add_transport(ev)
    ev.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    check_transport(args)
    return _evaluate(Path(args.run_dir), args.n_envs, args.transport)


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    add_up(sub)
    add_eval(sub)
