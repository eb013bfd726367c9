"""``lcdm simulate``, ``lcdm report``, ``lcdm reproduce`` and ``lcdm bench``: the experiments
(in-process training, a run's curves and figures, the paper's tables, benchmarks)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from deploy.cli.run import add_training_args, check_tensorboard


def add_simulate(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    sm = sub.add_parser(
        "simulate",
        help="train and evaluate in one process, without the bus (quick experiments)",
        description="Train the learners of --algo against the DSO's real OPF in one process "
        "(no bus, no router), with the same days, meter data and learner seeds as lcdm up, "
        "then evaluate deterministically on every held-out test day (unless --no-eval). "
        "Prints one line per episode on stderr and the result as JSON on stdout.",
    )
    add_training_args(sm, seed_help="seed of the day draws and the learners")
    sm.add_argument(
        "--validate-every",
        type=int,
        default=10,
        metavar="K",
        help="after every K-th training episode, a deterministic run on the 52 validation days "
        "of the training year (never test days), in the metrics and history (default 10; "
        "0: never; it changes nothing of the training)",
    )
    sm.add_argument("--out", type=Path, default=None, help="write result and history as JSON")
    sm.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from bus_schema.files import atomic_write_text
    from deploy.experiments.simulate import simulate
    from deploy.run.spec import check_learner_overrides, parse_settings

    overrides = parse_settings(args.set)
    check_learner_overrides(args.algo, overrides)
    check_tensorboard(args)

    if args.validate_every < 0:
        raise ValueError("--validate-every: must be >= 0 (0: never)")

    def progress(row: dict) -> None:
        val = row["validation"]
        seen = "" if val is None else (
            f" | validation return {val['return']:8.1f} emission {val['emission']:.3f} t"
        )  # fmt: skip
        print(
            f"ep {row['episode']:4d} return {row['team_return']:8.1f} emission "
            f"{row['team_emission']:.3f} t violation (paper) {100 * row['violation_rate']:.1f}% "
            f"mean daily excess {100 * row['mean_daily_excess']:.1f}% "
            f"cases {row['cases']} {row['seconds']:.0f}s{seen}",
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
        args.tensorboard,
        args.opf,
        evaluate=not args.no_eval,
        validate_every=args.validate_every,
    )
    print(json.dumps(out["result"]))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(out))
    return 0


def add_curves(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cv = sub.add_parser(
        "curves",
        help="draw validation learning curves (Figs. 3/4) of lcdm simulate --out files",
        description="Draw the team return and emission on the validation days against the "
        "training episode (the paper's Figs. 3 and 4) from the JSON files of lcdm simulate "
        "--validate-every K --out FILE: one curve per method (the files' algo and --set "
        "settings), the mean "
        "over its files (seeds) and the 95%% t-interval of that mean.",
    )
    cv.add_argument("files", nargs="+", type=Path, help="lcdm simulate --out files")
    cv.add_argument("--out", type=Path, default=Path("."), help="directory of the PNGs")
    cv.set_defaults(func=cmd_curves)


def cmd_curves(args: argparse.Namespace) -> int:
    from deploy.experiments.figures import validation_curves
    from deploy.scenario.model import load_scenario

    runs: dict[str, list[list[dict]]] = {}
    scenarios = set()
    for path in args.files:
        out = json.loads(path.read_text())
        if not any(row.get("validation") for row in out["history"]):
            raise ValueError(f"{path}: no validation rows (run with --validate-every K)")
        result = out["result"]
        settings = ", ".join(f"{k}={v}" for k, v in sorted(result.get("overrides", {}).items()))
        method = result["algo"] + (f" [{settings}]" if settings else "")
        runs.setdefault(method, []).append(out["history"])
        scenarios.add(out["result"].get("scenario", "ieee33"))
    if len(scenarios) > 1:
        raise ValueError(f"files: runs of several scenarios {sorted(scenarios)}")
    allowance = load_scenario(scenarios.pop()).allowance_total_t
    for path in validation_curves(runs, allowance, args.out):
        print(path)
    return 0


def add_report(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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


def cmd_report(args: argparse.Namespace) -> int:
    from deploy.experiments.figures import run_figures
    from deploy.faults.evidence import fault_report
    from deploy.run.metrics import episode_totals, eval_table

    if (args.dir is None) == (args.run_dir is None):
        raise ValueError("report: give the run directory once, as DIR or --run-dir")
    run_dir = Path(args.dir or args.run_dir)
    totals = episode_totals(run_dir / "metrics")
    if not totals and not (run_dir / "eval.json").exists():
        print(f"error: {run_dir}: no training metrics and no evaluation", file=sys.stderr)
        return 2
    print(f"{'episode':>7} {'return $/day':>13} {'emission t/day':>15} {'violation (paper)':>18}")
    for t in totals:
        print(
            f"{t['episode']:7d} {t['return']:13.2f} {t['emission_t']:15.3f} "
            f"{100 * t['violation']:17.1f}%"
        )
    for line in fault_report(run_dir):
        print(line)
    if (run_dir / "eval.json").exists():
        print(eval_table(json.loads((run_dir / "eval.json").read_text())))
    if not args.no_figures:
        for path in run_figures(run_dir):
            print(f"wrote {path}")
    return 0


def add_reproduce(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    rpr.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="seeds 0..K-1 of each method compared with cmacpo for a claim of the paper "
        "(ieee33: cmacpo, macpo, cpo, case2; ieee123: cmacpo, macpo, cpo, ppo-penalty; default 1)",
    )
    rpr.add_argument(
        "--seeds-others",
        type=int,
        default=None,
        help="seeds 0..K-1 of every other method (ieee33: ppo-penalty, ppo-lag, case1; default "
        "--seeds). The runs go seed-major (seed 0 of every method, then seed 1, ...), so a "
        "batch cut short leaves the methods with comparable seeds",
    )
    rpr.add_argument("--episodes", type=int, default=150, help="training episodes (default 150)")
    rpr.add_argument("--envs", type=int, default=8, help="parallel days per episode (default 8)")
    rpr.add_argument(
        "--eval-envs",
        type=int,
        default=0,
        help="days per evaluation episode (default 0: all at once; the DSO's fast OPF path "
        "clears ieee123's 52 test days in one batch in under 0.5 GB)",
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


def cmd_reproduce(args: argparse.Namespace) -> int:
    from deploy.experiments.reproduce import reproduce, seed_counts

    counts = seed_counts(args.scenario, args.seeds, args.seeds_others)
    if min(*counts.values(), args.episodes, args.envs, args.jobs) < 1 or args.eval_envs < 0:
        raise ValueError(
            "reproduce: --seeds, --seeds-others, --episodes, --envs and --jobs must be >= 1, "
            "--eval-envs >= 0"
        )
    out = args.out or Path("runs") / f"reproduce-{args.scenario}"
    md = reproduce(args.scenario, counts, args.episodes, args.envs, out, args.eval_envs, args.jobs)
    print(md)
    return 0


def add_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from typing import get_args

    from dso_service.network_names import NetworkName
    from dso_service.opf_paths import OPF_PATHS

    bn = sub.add_parser(
        "bench",
        help="benchmarks: OPF throughput, training over the bus, its cost vs agents",
        description="opf: OPF time per instance vs Clarabel's own time; train: seconds per "
        "episode of a short training over the bus vs the same training in one process, and "
        "every process's peak PSS; scale: the cost of training over the bus vs agents.",
    )
    what = bn.add_subparsers(dest="what", required=True, metavar="WHAT")
    bo = what.add_parser(
        "opf",
        help="both OPF paths side by side: time per instance, Clarabel's own, speed-up",
        description="Clear --repeats batches of E seeded synthetic hours per network and E on "
        "every path (the reference cvxpy block, the fast path with each of --threads), the "
        "same hours on each; print the median whole and Clarabel milliseconds per instance, "
        "the median paired speed-up over the reference, the largest DLMP difference from it, "
        "and this process's peak RSS.",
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
    bo.add_argument(
        "--paths",
        nargs="+",
        default=list(OPF_PATHS),
        choices=list(OPF_PATHS),
        help="OPF paths to clear on (default both; the reference needs 8-10 GB at E=52 on ieee123)",
    )
    bo.add_argument(
        "--threads",
        nargs="+",
        type=int,
        default=[1, 2],
        help="worker threads of the fast path, one row each (default 1 2)",
    )
    bo.set_defaults(func=cmd_bench_opf)
    bt = what.add_parser(
        "train",
        help="seconds per episode of training over the bus vs the same training in one process",
        description="Each repeat trains cmacpo for --episodes at the same seed and E in one "
        "process (lcdm simulate, the same results) and over a real deployment per --groups and "
        "--transports value, back to back; print the median seconds per episode after the "
        "first of each, the ratio one process/bus (1.0: as fast), where an episode over the bus "
        "goes, the DSO's bare batched OPF at the same E and every process's peak PSS.",
    )
    bt.add_argument("--envs", dest="n_envs", type=int, default=4, help="E (default 4)")
    bt.add_argument(
        "--episodes", type=int, default=3, help="training episodes, the first not timed (default 3)"
    )
    bt.add_argument("--seed", type=int, default=0, help="seed of both trainings (default 0)")
    bt.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    bt.add_argument(
        "--groups",
        nargs="+",
        type=int,
        default=[1],
        help="groups of days the DSO clears apart, one training over the bus each (default 1)",
    )
    bt.add_argument(
        "--repeats", type=int, default=3, help="trainings per --groups value (default 3)"
    )
    bt.add_argument(
        "--transports",
        nargs="+",
        choices=["tcp", "tls"],
        default=["tcp"],
        help="one training per transport each repeat: tcp, tls; with both, the TLS/tcp rate "
        "ratios (default tcp)",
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


def cmd_bench_opf(args: argparse.Namespace) -> int:
    from dso_service.bench import bench, bench_table, peak_rss_mib

    if min(args.threads) < 1 or min(args.sizes) < 1 or args.repeats < 1:
        raise ValueError("--threads, --sizes and --repeats: each must be >= 1")
    rows = [
        row
        for n in args.networks
        for e in args.sizes
        for row in bench(n, e, args.repeats, 0, tuple(args.paths), tuple(args.threads))
    ]
    print(bench_table(rows))
    print(f"peak RSS of this process: {peak_rss_mib():.0f} MiB")
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    from deploy.experiments.bench_train import bench_train

    return bench_train(
        args.n_envs,
        args.episodes,
        args.scenario,
        tuple(args.groups),
        args.repeats,
        tuple(args.transports),
        args.seed,
    )


def cmd_bench_scale(args: argparse.Namespace) -> int:
    from deploy.experiments.bench_scale import bench_scale

    counts = [int(x) for x in args.agents.split(",") if x.strip()]
    out = args.out or Path("runs") / f"bench-scale-{time.strftime('%Y%m%d-%H%M%S')}"
    return bench_scale(args.scenario, counts, args.episodes, args.n_envs, out)


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    add_simulate(sub)
    add_curves(sub)
    add_report(sub)
    add_reproduce(sub)
    add_bench(sub)
