"""``lcdm sites plan`` and ``lcdm sites check``: a deployment across machines, one folder per
party (docs/deployment.md)."""

from __future__ import annotations

import argparse
import secrets
import sys
from pathlib import Path

from deploy.cli.algo import add_algo


def add_sites(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sites = sub.add_parser(
        "sites",
        help="per-party bundles for a deployment across machines, and their check",
        description="plan: write one folder per party (router, DSO, each agent, recorder, "
        "replay, view) with its configs, only its own credentials and the commands that start "
        "it (training, then evaluation); check: validate such a bundle; renew: a party's "
        "certificate; eval: the evaluation table from the parties' pooled results.",
    )
    verbs = sites.add_subparsers(dest="sites_command", required=True, metavar="VERB")
    pl = verbs.add_parser(
        "plan",
        help="write the bundle of a training and its evaluation across machines",
        description="Write DIR/<party>/ for every party of a training of --scenario and its "
        "evaluation on the test days: its Zenoh config, private configs (training, and "
        "eval/private/ for the evaluation), credentials (mode 0600), start.sh and "
        "start-eval.sh with a systemd unit each, and DIR/site.json. One router serves both "
        "phases. With --router tls/HOST:PORT every link is mutual TLS with a certificate per "
        "party from a CA made into DIR/ca/ (or --ca).",
    )
    pl.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    add_algo(pl, "the learner of every agent process")
    pl.add_argument("--episodes", type=int, default=150, help="training episodes (default 150)")
    pl.add_argument(
        "--envs", dest="n_envs", type=int, default=8, help="parallel days per episode E (default 8)"
    )
    pl.add_argument("--seed", type=int, default=0, help="seed of the DSO and the learners")
    pl.add_argument(
        "--eval-envs",
        dest="eval_n_envs",
        type=int,
        default=0,
        help="days per evaluation episode (default: all test days in one)",
    )
    pl.add_argument(
        "--router",
        required=True,
        metavar="ENDPOINT",
        help="where every party reaches the router: tcp/HOST:PORT (passwords, in clear) or "
        "tls/HOST:PORT (mutual TLS; HOST goes into the router's certificate)",
    )
    pl.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="where the router listens on its machine (default: the --router port on every "
        "address, e.g. tls/0.0.0.0:7447)",
    )
    pl.add_argument(
        "--ca", type=Path, default=None, help="a CA directory of your own (ca.pem, ca.key)"
    )
    pl.add_argument("--out", type=Path, required=True, help="the bundle's directory (new)")
    pl.add_argument(
        "--python", default="/usr/bin/python3", help="the interpreter on the parties' machines"
    )
    pl.add_argument(
        "--install-dir",
        default="/opt/lcdm",
        help="where each party's folder goes on its machine (the units' working directory)",
    )
    pl.set_defaults(func=cmd_plan)
    rn = verbs.add_parser(
        "renew",
        help="a fresh key and certificate for one party (TLS bundles)",
        description="Issue a fresh key and certificate for PARTY into DIR/PARTY/tls/ (same "
        "common name: the ACL is unchanged) from the bundle's CA (DIR/ca, or --ca). Copy that "
        "folder's tls/ to its machine and restart the party.",
    )
    rn.add_argument("dir", type=Path, help="the bundle's directory")
    rn.add_argument("party", help="the party's name, e.g. agent-12 or router")
    rn.add_argument("--ca", type=Path, default=None, help="the CA directory (default DIR/ca)")
    rn.set_defaults(func=cmd_renew)
    ev = verbs.add_parser(
        "eval",
        help="the evaluation table of a bundle, from its parties' pooled results",
        description="After the evaluation (start-eval.sh), with each agent's "
        "eval/agent_eval/<party>.json and the DSO's eval/dso_results.jsonl copied back into "
        "their folders of DIR: write DIR/eval.json and print the table lcdm up prints.",
    )
    ev.add_argument("dir", type=Path, help="the bundle's directory")
    ev.set_defaults(func=cmd_eval)
    ck = verbs.add_parser(
        "check",
        help="validate a bundle: certificates, endpoints, ACL",
        description="Validate a bundle of lcdm sites plan: every folder and file in place and "
        "private, certificates matching their keys, the CA and their party, clients pointing at "
        "the router, the router's ACL the scenario's, and the router reachable. Exit 1 with one "
        "line per finding, naming the file and the reason.",
    )
    ck.add_argument("dir", type=Path, help="the bundle's directory")
    ck.add_argument(
        "--offline", action="store_true", help="do not try to reach the router's endpoint"
    )
    ck.set_defaults(func=cmd_check)


def cmd_plan(args: argparse.Namespace) -> int:
    from deploy.run.spec import RunSpec
    from deploy.sites.plan import START, START_EVAL, plan_sites

    spec = RunSpec(
        scenario=args.scenario, algo=args.algo, episodes=args.episodes, n_envs=args.n_envs,
        seed=args.seed, run=f"r{secrets.token_hex(4)}",
    )  # fmt: skip
    plan = plan_sites(
        spec, args.router, args.out, args.listen, args.ca, args.python, args.install_dir,
        args.eval_n_envs,
    )  # fmt: skip
    print(f"bundle of run {plan.run} ({plan.transport}) in {args.out}:")
    for party in plan.parties:
        evaluation = f", then {START_EVAL}" if party.eval_argv is not None else ""
        print(f"  {party.name:<14} {args.out / party.name / START}{evaluation}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from deploy.sites.check import check_sites

    errors = check_sites(args.dir, args.offline)
    for line in errors:
        print(line, file=sys.stderr)
    if not errors:
        print(f"{args.dir}: ok")
    return 1 if errors else 0


def cmd_renew(args: argparse.Namespace) -> int:
    from deploy.sites.plan import renew

    identity = renew(args.dir, args.party, args.ca)
    print(f"{args.party}: new key {args.dir / args.party / identity.key}, certificate "
          f"{args.dir / args.party / identity.certificate}")  # fmt: skip
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from deploy.run.metrics import eval_table
    from deploy.sites.evaluation import EVAL_FILE, bundle_eval

    print(eval_table(bundle_eval(args.dir)))
    print(f"wrote {args.dir / EVAL_FILE}", file=sys.stderr)
    return 0
