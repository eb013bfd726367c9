"""``lcdm``: run, evaluate and inspect local multi-process deployments."""

from __future__ import annotations

import argparse
import json
import secrets
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bus_schema.files import atomic_write_text
from bus_schema.jsonlog import read_log

if TYPE_CHECKING:
    from deploy.faults.plan import FaultPlan


def _run_dir(args: argparse.Namespace) -> Path:
    if args.run_dir is not None:
        return Path(args.run_dir)
    return Path("runs") / f"{Path(args.scenario).stem}-{args.algo}-{time.strftime('%Y%m%d-%H%M%S')}"


def _checked_plan(path: Path, scenario: str, algo: str) -> FaultPlan:
    """The fault plan at ``path`` checked against the deployment; ValueError naming the field."""
    from deploy.faults.plan import check_for, load_plan

    plan = load_plan(path)
    check_for(plan, scenario, algo, str(path))
    return plan


def cmd_up(args: argparse.Namespace) -> int:
    from deploy.launcher import (
        Phase,
        RunSpec,
        check_learner_overrides,
        load_run_spec,
        parse_settings,
        run_phase,
    )
    from deploy.metrics import progress_line
    from deploy.scenario import load_scenario

    n_agents = len(load_scenario(args.scenario).agents)  # fail early, naming the field
    learner = parse_settings(args.set)
    check_learner_overrides(args.algo, learner)
    plan = None if args.faults is None else _checked_plan(args.faults, args.scenario, args.algo)
    if args.hosts == "netns":
        from deploy.netns import unavailable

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
    )
    atomic_write_text(run_dir / "train_result.json", result.model_dump_json(indent=1))
    if not result.ok:
        dso_log = phase.logs / "dso.jsonl"
        entries = read_log(dso_log) if dso_log.exists() else []
        gave_up = [e["event"] for e in entries if e["event"].startswith("giving up")]
        why = f" (the DSO is {gave_up[-1]})" if gave_up else ""
        print(f"training did not finish{why}: {result.exit_codes}", file=sys.stderr)
        return 1
    if args.no_eval:
        return 0
    return _evaluate(run_dir, args.eval_n_envs)


def _evaluate(run_dir: Path, n_envs: int) -> int:
    from deploy.launcher import Phase, load_run_spec, run_phase
    from deploy.metrics import eval_table, summarize_eval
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
    result = run_phase(spec, phase, episodes, n_envs)
    if not result.ok:
        print(f"evaluation did not finish: {result.exit_codes}", file=sys.stderr)
        return 1
    summary = summarize_eval(phase.agent_eval, phase.dso_results)
    summary["algo"], summary["scenario"] = spec.algo, spec.scenario
    atomic_write_text(run_dir / "eval.json", json.dumps(summary, indent=1))
    print(eval_table(summary))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from deploy.launcher import check_learner_overrides, parse_settings
    from deploy.simulate import simulate

    overrides = parse_settings(args.set)
    check_learner_overrides(args.algo, overrides)

    def progress(row: dict) -> None:
        print(
            f"ep {row['episode']:4d} return {row['team_return']:8.1f} emission "
            f"{row['team_emission']:.3f} t violation {row['violation']:.3f} "
            f"cases {row['cases']} {row['seconds']:.0f}s",
            file=sys.stderr,
            flush=True,
        )

    out = simulate(
        args.scenario,
        args.algo,
        args.episodes,
        args.n_envs,
        args.seed,
        overrides,
        args.eval_n_envs or None,
        progress,
    )
    print(json.dumps(out["result"]))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(out))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    return _evaluate(Path(args.run_dir), args.n_envs)


def cmd_router(args: argparse.Namespace) -> int:
    from deploy.acl import speakers
    from deploy.router import run_router
    from deploy.scenario import load_scenario

    scn = load_scenario(args.scenario)
    run_router(
        scn.agent_ids,
        scn.edges,
        args.port,
        Path(args.run_dir),
        speakers=speakers(scn.agent_ids, args.algo),
        replay_run=args.replay_run,
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from deploy.faults.evidence import fault_report
    from deploy.figures import run_figures
    from deploy.metrics import episode_totals, eval_table

    if (args.dir is None) == (args.run_dir is None):
        raise ValueError("report: give the run directory once, as DIR or --run-dir")
    run_dir = Path(args.dir or args.run_dir)
    totals = episode_totals(run_dir / "metrics")
    if not totals and not (run_dir / "eval.json").exists():
        print(f"error: {run_dir}: no training metrics and no evaluation", file=sys.stderr)
        return 2
    print(f"{'episode':>7} {'return $/day':>13} {'emission t/day':>15} {'violation':>10}")
    for t in totals:
        print(
            f"{t['episode']:7d} {t['return']:13.2f} {t['emission_t']:15.3f} "
            f"{100 * t['violation']:9.1f}%"
        )
    for line in fault_report(run_dir):
        print(line)
    if (run_dir / "eval.json").exists():
        print(eval_table(json.loads((run_dir / "eval.json").read_text())))
    if not args.no_figures:
        for path in run_figures(run_dir):
            print(f"wrote {path}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from deploy.reproduce import reproduce

    if min(args.seeds, args.episodes, args.envs, args.jobs) < 1 or args.eval_envs < 0:
        raise ValueError(
            "reproduce: --seeds, --episodes, --envs and --jobs must be >= 1, --eval-envs >= 0"
        )
    out = args.out or Path("runs") / f"reproduce-{args.scenario}"
    md = reproduce(
        args.scenario, args.seeds, args.episodes, args.envs, out, args.eval_envs, args.jobs
    )
    print(md)
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from deploy.faults.plan import describe

    plan = _checked_plan(args.plan, args.scenario, args.algo)
    print("\n".join(describe(plan)))
    print(f"{args.plan}: valid for {args.scenario} ({args.algo})")
    return 0


def cmd_faults_matrix(args: argparse.Namespace) -> int:
    from deploy.faults.matrix import FAMILIES, Options, matrix
    from deploy.faults.plan import MESSAGE_KINDS

    if args.jobs < 1:
        raise ValueError("faults matrix: --jobs must be >= 1")
    opts = Options(
        scenario=args.scenario,
        episodes=args.episodes,
        envs=args.envs,
        seed=args.seed,
        delay_ms=args.delay_ms,
        timeout_s=args.timeout,
    )
    out = args.out or Path("runs") / f"faults-matrix-{Path(args.scenario).stem}"
    kinds, families = args.kinds or MESSAGE_KINDS, args.families or list(FAMILIES)
    print(matrix(opts, kinds, families, args.rates, out, args.jobs), end="")
    return 0


def cmd_bench_opf(args: argparse.Namespace) -> int:
    from dso_service.bench import bench, bench_table

    print(bench_table([bench(n, e, args.repeats) for n in args.networks for e in args.sizes]))
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    from deploy.bench import bench_train

    return bench_train(args.n_envs, args.episodes, args.scenario, tuple(args.groups), args.repeats)


def cmd_bench_scale(args: argparse.Namespace) -> int:
    from deploy.bench_scale import bench_scale

    counts = [int(x) for x in args.agents.split(",") if x.strip()]
    out = args.out or Path("runs") / f"bench-scale-{time.strftime('%Y%m%d-%H%M%S')}"
    return bench_scale(args.scenario, counts, args.episodes, args.n_envs, out)


def cmd_record(args: argparse.Namespace) -> int:
    from deploy.recording import export_json, recover

    src, dst = Path(args.file), Path(args.out)
    if src.resolve() == dst.resolve():
        raise ValueError(f"{dst}: the output must be another file than the input")
    if args.action == "recover":
        n = recover(src, dst)
        print(f"{dst}: {n} messages saved (indexed)")
    else:
        n = export_json(src, dst)
        print(f"{dst}: {n} messages as JSON")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import os
    import tempfile

    from bus_schema.jsonlog import setup_logging
    from bus_schema.session import Bus
    from deploy.acl import speakers
    from deploy.recording import RecordingReader
    from deploy.replay import ReplayOptions, replay
    from deploy.router import start_router_process
    from deploy.scenario import load_scenario

    opts = ReplayOptions(
        rate=args.rate,
        max_speed=args.max,
        keys=args.keys or [],
        start_offset_s=args.start_offset,
        loop=args.loop,
        run=args.run,
        wait_s=args.wait,
    )
    meta = RecordingReader(args.file).read_meta()
    target = args.run or meta.run
    logger = setup_logging("replay", args.log)
    router = None
    with tempfile.TemporaryDirectory() as tmp:
        if args.connect is not None:
            if args.run_dir is None:
                raise ValueError("--connect needs --run-dir: the router's DIR/zenoh/replay.json5")
            own = Path(args.run_dir) / "zenoh" / "replay.json5"
            if not own.exists():
                raise ValueError(
                    f"--run-dir {args.run_dir}: no zenoh/replay.json5 (start the "
                    "router with a replay role: lcdm router --replay-run RUN)"
                )
            cfg = json.loads(own.read_text())
            cfg["connect"]["endpoints"] = [args.connect]
            config = Path(tmp) / "replay.json5"
            fd = os.open(config, os.O_WRONLY | os.O_CREAT, 0o600)
            os.write(fd, json.dumps(cfg).encode())
            os.close(fd)
        else:
            scn = load_scenario(args.scenario or meta.scenario or "ieee33")
            run_dir = Path(
                args.run_dir or Path("runs") / f"replay-{time.strftime('%Y%m%d-%H%M%S')}"
            )
            router, _ = start_router_process(
                scn.agent_ids,
                scn.edges,
                run_dir,
                speakers=speakers(scn.agent_ids, meta.algo or None),
                run=target,
                replay_run=target,
            )
            config = run_dir / "zenoh" / "replay.json5"
        try:
            with Bus(config) as bus:
                n = replay(
                    args.file,
                    bus.session,
                    opts,
                    logger,
                    lambda m: print(m, file=sys.stderr, flush=True),
                )
        finally:
            if router is not None:
                router.terminate()
                router.wait(20)
    print(f"replayed {n} messages under run {target}", file=sys.stderr)
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from deploy.verify import verify

    report = verify(
        Path(args.file),
        args.scenario,
        args.tolerance,
        lambda m: print(m, file=sys.stderr, flush=True),
    )
    if args.json is not None:
        atomic_write_text(args.json, report.model_dump_json(indent=1))
    print(f"{'episode':>7} {'hour':>4} {'DLMP rel':>9} {'CI rel':>9} {'demand MW':>9}")
    for h in report.hours:
        print(f"{h.episode:7d} {h.t:4d} {h.dlmp_rel:9.1e} {h.ci_rel:9.1e} {h.demand_abs_mw:9.1e}")
    verdict = "ok" if report.ok else "FAILED"
    print(
        f"{len(report.hours)} hours re-cleared ({report.unmatched_hours} without their next "
        f"signal): worst DLMP {report.worst_dlmp_rel:.2e}, worst carbon intensity "
        f"{report.worst_ci_rel:.2e} relative (tolerance {report.tolerance:g}): {verdict}"
    )
    return 0 if report.ok else 1


def cmd_audit(args: argparse.Namespace) -> int:
    from deploy.audit import audit

    report = audit(Path(args.file), Path(args.run_dir))
    if args.json is not None:
        atomic_write_text(args.json, report.model_dump_json(indent=1))
    print(f"run {report.run}: {report.duration_s:.1f} s of traffic")
    print(f"{'sender':<16} {'messages':>8} {'msg/s':>8} {'bytes':>11} {'B/s':>9}  keys / types")
    for name, st in report.senders.items():
        print(
            f"{name:<16} {st.messages:8d} {st.messages_per_s:8.2f} {st.bytes:11d} "
            f"{st.bytes_per_s:9.0f}  {len(st.keys)} keys: {', '.join(st.keys[:4])}"
            f"{' ...' if len(st.keys) > 4 else ''}"
        )
        print(f"{'':<16} {'':>8}  types: {st.types}")
    for v in report.violations[: args.show]:
        print(f"VIOLATION {v}")
    if len(report.violations) > args.show:
        print(f"... and {len(report.violations) - args.show} more violations")
    print(f"audit: {'ok' if report.ok else f'FAILED ({len(report.violations)} violations)'}")
    return 0 if report.ok else 1


def _add_training_args(p: argparse.ArgumentParser, algos: list[str], seed_help: str) -> None:
    """The arguments ``lcdm up`` and ``lcdm simulate`` share: what to train, and how to eval."""
    p.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    p.add_argument("--algo", default="cmacpo", choices=algos, help="learner (default cmacpo)")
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
        help="override a learner setting (a LearnerConfig field, e.g. kl_delta=0.05); "
        "repeatable; VALUE is JSON or a plain string",
    )
    p.add_argument(
        "--eval-envs",
        dest="eval_n_envs",
        type=int,
        default=0,
        help="E of the evaluation (default: all test days)",
    )


def build_parser() -> argparse.ArgumentParser:
    from typing import get_args

    from dso_service.network_names import NetworkName
    from load_agent.algos import ALGOS

    algos = list(ALGOS)
    parser = argparse.ArgumentParser(
        prog="lcdm",
        description="Low-carbon demand management: a DSO and flexible-load agents that learn "
        "CMACPO, each its own process on a Zenoh bus.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser(
        "up",
        help="start router, DSO and agents; train; then evaluate on the test days",
        description="Start the router, the DSO and the agent processes (and the recorder), "
        "supervise them, train for --episodes, then evaluate (unless --no-eval).",
    )
    _add_training_args(up, algos, seed_help="seed of the DSO and the learners")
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
    up.add_argument("--no-eval", action="store_true", help="skip the evaluation after training")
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
    up.set_defaults(func=cmd_up)

    sm = sub.add_parser(
        "simulate",
        help="train and evaluate in one process, without the bus (quick experiments)",
        description="Train the learners of --algo against the DSO's real OPF in one process "
        "(no bus, no router), with the same days, meter data and learner seeds as lcdm up, "
        "then evaluate deterministically on every held-out test day. Prints one line per "
        "episode on stderr and the result as JSON on stdout.",
    )
    _add_training_args(sm, algos, seed_help="seed of the day draws and the learners")
    sm.add_argument("--out", type=Path, default=None, help="write result and history as JSON")
    sm.set_defaults(func=cmd_simulate)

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
    ev.set_defaults(func=cmd_eval)

    rt = sub.add_parser(
        "router",
        help="start the embedded router and write every process's client config",
        description="Start the embedded Zenoh router with authentication and the scenario's "
        "access-control policy; write DIR/zenoh/<process>.json5 (mode 0600) for every process.",
    )
    rt.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    rt.add_argument("--port", type=int, default=None, help="TCP port (default: a free one)")
    rt.add_argument("--run-dir", required=True, type=Path, help="where zenoh/ is written")
    rt.add_argument("--algo", default="cmacpo", choices=algos, help="decides the process set")
    rt.add_argument(
        "--replay-run",
        default=None,
        metavar="RUN",
        help="also write zenoh/replay.json5 for lcdm replay, allowed to publish under RUN only",
    )
    rt.set_defaults(func=cmd_router)

    rp = sub.add_parser(
        "report",
        help="print a run's training curve and evaluation, and draw its figures",
        description="Print per-episode team return, emission and violation, and eval.json; "
        "draw the run's figures (convergence, consensus, the sample test day, and with an "
        "evaluation trace the load/DLMP/intensity/voltage figures) into DIR/figures.",
    )
    rp.add_argument("dir", nargs="?", type=Path, default=None, help="the run directory")
    rp.add_argument("--run-dir", type=Path, default=None, help="the run directory (as DIR)")
    rp.add_argument("--no-figures", action="store_true", help="print only")
    rp.set_defaults(func=cmd_report)

    rpr = sub.add_parser(
        "reproduce",
        help="the paper's Tables III-V and Figs. 3-12 over the real deployment",
        description="Run each experiment of the scenario's tables (ieee33: Table III cmacpo, "
        "macpo, cpo, ppo-penalty, ppo-lag and Table IV cmacpo, case1, case2; ieee123: Table V "
        "cmacpo, macpo, cpo, ppo-penalty) for every seed as its own lcdm up in OUT/<algo>-s<seed> "
        "(finished runs are kept, interrupted ones resumed), evaluate each on every held-out "
        "day, compute the Case I and perfect-foresight references in-process, and write "
        "OUT/tables.md, OUT/tables.csv and OUT/figures/*.png.",
    )
    rpr.add_argument("--scenario", default="ieee33", choices=["ieee33", "ieee123"])
    rpr.add_argument("--seeds", type=int, default=1, help="seeds 0..K-1 per method (default 1)")
    rpr.add_argument("--episodes", type=int, default=150, help="training episodes (default 150)")
    rpr.add_argument("--envs", type=int, default=8, help="parallel days per episode (default 8)")
    rpr.add_argument(
        "--eval-envs",
        type=int,
        default=0,
        help="days per evaluation episode (default 0: all at once; ieee123 needs ~9 GB for "
        "52, use 13)",
    )
    rpr.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="deployments run at once (default 1; 2 uses both cores of a 2-core machine: the "
        "DSO's OPF and the agents' updates take turns within one deployment)",
    )
    rpr.add_argument("--out", type=Path, default=None, help="default runs/reproduce-<scenario>")
    rpr.set_defaults(func=cmd_reproduce)

    fl = sub.add_parser(
        "faults",
        help="fault plans: check one against a scenario; measure the message-fault matrix",
        description="Fault plans (TOML, see deploy/faults/): 'check' validates a plan against "
        "a scenario and an algorithm and prints what each fault will do; 'matrix' measures "
        "what each message fault costs a short training.",
    )
    fsub = fl.add_subparsers(dest="action", required=True, metavar="ACTION")
    fc = fsub.add_parser("check", help="validate a plan and print what each fault will do")
    fc.add_argument("plan", type=Path, help="the TOML fault plan")
    fc.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    fc.add_argument("--algo", default="cmacpo", choices=algos, help="decides the process set")
    fc.set_defaults(func=cmd_faults)
    fm = fsub.add_parser(
        "matrix",
        help="each message fault kind on each key family at each rate: a short training each",
        description="For every kind x key family x rate, one short cmacpo training (lcdm up "
        "--no-eval) with that one fault, and one without (OUT/clean, same seed), each in its "
        "own run directory under OUT (finished cells are kept on a re-run); then OUT/matrix.md, "
        "OUT/matrix.csv and OUT/matrix.json: median episode wall time against the clean run's, "
        "imputed agent-hours, void episodes, metrics rows per agent and whether every agent "
        "trained through every counted episode, exit status, and for duplicate and reorder "
        "whether the metrics equal the clean run's.",
    )
    fm.add_argument(
        "--kinds",
        nargs="+",
        default=None,
        metavar="KIND",
        help="message fault kinds (default all: drop delay duplicate reorder corrupt)",
    )
    fm.add_argument(
        "--families",
        nargs="+",
        default=None,
        metavar="FAMILY",
        help="key families (default all: bids signals critics episode liveliness)",
    )
    fm.add_argument(
        "--rates", nargs="+", type=float, default=[0.1, 0.3], help="probabilities (0.1 0.3)"
    )
    fm.add_argument("--episodes", type=int, default=5, help="training episodes (default 5)")
    fm.add_argument("--envs", type=int, default=2, help="parallel days per episode (default 2)")
    fm.add_argument("--seed", type=int, default=0, help="run and plan seed (default 0)")
    fm.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    fm.add_argument(
        "--delay-ms", type=float, default=500.0, help="the delay of delay cells (default 500)"
    )
    fm.add_argument(
        "--timeout", type=float, default=300.0, help="seconds before a cell is stopped (300)"
    )
    fm.add_argument("--jobs", type=int, default=1, help="cells run at once (default 1)")
    fm.add_argument("--out", type=Path, default=None, help="default runs/faults-matrix-<scenario>")
    fm.set_defaults(func=cmd_faults_matrix)

    bn = sub.add_parser(
        "bench",
        help="benchmarks: OPF throughput, training over the bus, its cost vs agents",
        description="opf: OPF time per instance vs Clarabel's own time; train: env-steps/s of "
        "a short training over the bus vs the DSO's bare OPF throughput at the same E, and "
        "every process's peak PSS; scale: the cost of training over the bus vs agents.",
    )
    what = bn.add_subparsers(dest="what", required=True, metavar="WHAT")
    bo = what.add_parser(
        "opf",
        help="OPF wall time per instance beside Clarabel's own solve time",
        description="Clear --repeats batches of E seeded synthetic hours per network and E; "
        "print the median whole and Clarabel milliseconds per instance.",
    )
    bo.add_argument(
        "--networks",
        nargs="+",
        default=["ieee33", "ieee123"],
        choices=list(get_args(NetworkName)),
        help="networks to clear (default both)",
    )
    bo.add_argument(
        "--sizes", nargs="+", type=int, default=[1, 16], help="batch sizes E (default 1 16)"
    )
    bo.add_argument("--repeats", type=int, default=20, help="batches per size (default 20)")
    bo.set_defaults(func=cmd_bench_opf)
    bt = what.add_parser(
        "train",
        help="env-steps/s of a short training over the bus vs the bare batched OPF",
        description="Train cmacpo on ieee33 for --episodes over a real deployment and compare "
        "its env-steps/s with the DSO's bare batched OPF at the same E.",
    )
    bt.add_argument("--envs", dest="n_envs", type=int, default=4, help="E (default 4)")
    bt.add_argument("--episodes", type=int, default=3, help="training episodes (default 3)")
    bt.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    bt.add_argument(
        "--groups",
        nargs="+",
        type=int,
        default=[1, 2],
        help="groups of days the DSO clears apart, one training each (default 1 2)",
    )
    bt.add_argument(
        "--repeats", type=int, default=3, help="trainings per --groups value (default 3)"
    )
    bt.set_defaults(func=cmd_bench_train)
    bs = what.add_parser(
        "scale",
        help="cost of a training over the bus vs the number of agents",
        description="Short cmacpo trainings over real deployments on --agents of the "
        "scenario's agents (spread evenly, a ring with chords over them): episode wall time, "
        "hour round (Signal to last bid), DSO OPF time, agent update and consensus round, "
        "peak PSS of every process and router CPU, as a table, OUT/scale.json and "
        "OUT/scale.png.",
    )
    bs.add_argument("--scenario", default="ieee123-50", help="default ieee123-50")
    bs.add_argument("--agents", default="5,10,20,50", help="agent counts (default 5,10,20,50)")
    bs.add_argument("--envs", dest="n_envs", type=int, default=4, help="E (default 4)")
    bs.add_argument("--episodes", type=int, default=3, help="episodes per count (default 3)")
    bs.add_argument(
        "--out", type=Path, default=None, help="output directory (default runs/bench-scale-<time>)"
    )
    bs.set_defaults(func=cmd_bench_scale)
    rc = sub.add_parser(
        "record",
        help="MCAP recordings: recover a cut file, export to JSON",
        description="recover IN OUT: rewrite a recording cut mid-write (e.g. a killed recorder) "
        "into an indexed MCAP file, keeping every complete chunk, and say how many messages were "
        "saved. export FILE --json OUT: the same recording with every payload decoded to JSON "
        "(message encoding json), for plotting DLMP, intensity and bids in Foxglove or Lichtblick.",
    )
    rsub = rc.add_subparsers(dest="action", required=True, metavar="ACTION")
    rv = rsub.add_parser("recover", help="rewrite a cut recording into an indexed one")
    rv.add_argument("file", type=Path, help="the cut recording (IN)")
    rv.add_argument("out", type=Path, help="the indexed recording to write (OUT)")
    ex = rsub.add_parser("export", help="the recording with payloads decoded to JSON")
    ex.add_argument("file", type=Path, help="a recording")
    ex.add_argument("--json", dest="out", type=Path, required=True, help="OUT.mcap to write")
    rc.set_defaults(func=cmd_record)

    pl = sub.add_parser(
        "replay",
        help="re-publish a recording through a router with its recorded timing",
        description="Re-publish the messages of a recording, byte for byte and in order, with "
        "their recorded timing (like ros2 bag play), through the router at --connect or through "
        "a router of its own (its client configs go to --run-dir, so a fresh DSO or agent can "
        "join). Liveliness tokens are replayed too. The replay has its own access-control role: "
        "it may publish only under the run id it replays to.",
    )
    pl.add_argument("file", type=Path, help="the recording")
    pl.add_argument(
        "--rate", type=float, default=1.0, help="time scale (default 1; 2 = twice as fast)"
    )
    pl.add_argument("--max", action="store_true", help="as fast as possible, order kept")
    pl.add_argument(
        "--keys",
        action="append",
        metavar="KEYEXPR",
        help="only keys matching this key expression under the run, e.g. 'agent/*/bid', "
        "'alive/agent/*', 'dso/**' (repeatable; default everything)",
    )
    pl.add_argument(
        "--start-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds of the recording",
    )
    pl.add_argument("--loop", action="store_true", help="play again and again until stopped")
    pl.add_argument(
        "--run",
        default=None,
        metavar="NEW",
        help="publish under run id NEW (keys and the payloads' run field)",
    )
    pl.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="a running router (tcp/HOST:PORT); needs --run-dir of its configs",
    )
    pl.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the router's run directory (default runs/replay-<time> for its own)",
    )
    pl.add_argument(
        "--scenario",
        default=None,
        help="for its own router: the scenario (default: the recording's)",
    )
    pl.add_argument(
        "--wait",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S seconds for subscribers before starting (default 5)",
    )
    pl.add_argument("--log", type=Path, default=None, help="JSON-lines log file")
    pl.set_defaults(func=cmd_replay)

    vf = sub.add_parser(
        "verify",
        help="re-clear every recorded hour and compare with the published prices",
        description="Re-clear every hour of a recording from its recorded bids with the DSO's "
        "own bid book (the imputation of missing bids) and clearing function, and report the "
        "largest difference of DLMP and carbon intensity from the recorded signals, per hour and "
        "overall. Exit code 1 past --tolerance (relative). It needs the DSO's private data "
        "(network, background load, renewable output, prices: the dso_service package), so it is "
        "run by whoever holds the DSO's data: the DSO itself or its regulator.",
    )
    vf.add_argument("file", type=Path, help="the recording")
    vf.add_argument("--scenario", required=True, help="the run's scenario (name or .toml)")
    vf.add_argument(
        "--tolerance", type=float, default=1e-6, help="largest relative difference (1e-6)"
    )
    vf.add_argument("--json", type=Path, default=None, help="also write the report here")
    vf.set_defaults(func=cmd_verify)

    au = sub.add_parser(
        "audit",
        help="per-sender traffic of a recording; fails on ACL, critic or privacy violations",
        description="Per sender: the keys, message types, counts, bytes and rates of a "
        "recording. Fails (exit 1) if a message is on a key no process of the run may publish "
        "under (by the run's generated access control, DIR/zenoh/router.json5), if a critic "
        "comes from anything but an agent, or if any private value of an agent (utility "
        "coefficients, allowance, load parameters, meter series, episode reward and cost) "
        "appears in any payload as the encoded number itself (msgpack float64/float32, numpy "
        "array bytes). Needs the run directory's private files: run it where the run was made.",
    )
    au.add_argument("file", type=Path, help="the recording")
    au.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    au.add_argument("--json", type=Path, default=None, help="also write the report here")
    au.add_argument("--show", type=int, default=20, help="violations to print (default 20)")
    au.set_defaults(func=cmd_audit)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
