"""``lcdm faults check`` and ``lcdm faults matrix``: validate a fault plan; measure what each
message fault costs a short training."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from deploy.cli.algo import add_algo

if TYPE_CHECKING:
    from deploy.faults.plan import FaultPlan


def checked_plan(path: Path, scenario: str, algo: str) -> FaultPlan:
    """The fault plan at ``path`` checked against the deployment; ValueError naming the field."""
    from deploy.faults.plan import check_for, load_plan

    plan = load_plan(path)
    check_for(plan, scenario, algo, str(path))
    return plan


def add_faults(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    add_algo(fc, "decides the process set")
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


def cmd_faults(args: argparse.Namespace) -> int:
    from deploy.faults.plan import describe

    plan = checked_plan(args.plan, args.scenario, args.algo)
    print("\n".join(describe(plan)))
    print(f"{args.plan}: valid for {args.scenario} ({args.algo})")
    return 0


def cmd_faults_matrix(args: argparse.Namespace) -> int:
    from deploy.experiments.fault_matrix import FAMILIES, Options, matrix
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
