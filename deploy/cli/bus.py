"""``lcdm router``: the embedded router with the scenario's access control, on its own."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.cli.algo import add_algo


def add_transport(p: argparse.ArgumentParser) -> None:
    """``--transport tcp|tls``: how every process reaches the router."""
    p.add_argument(
        "--transport",
        default="tcp",
        choices=["tcp", "tls"],
        help="tcp: user/password authentication, payloads in clear; tls: every link mutual "
        "TLS with a certificate per process (its name as common name, matched by the router's "
        "ACL), from a CA made for the run (needs the tls extra)",
    )


def check_transport(args: argparse.Namespace) -> None:
    """Fail before anything starts if ``--transport tls`` is asked without its package."""
    if args.transport == "tls":
        from deploy.bus.tls import require_cryptography

        try:
            require_cryptography()
        except ImportError as err:
            raise ValueError(str(err)) from err


def add_router(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    rt = sub.add_parser(
        "router",
        help="start the embedded router and write every process's client config",
        description="Start the embedded Zenoh router with authentication and the scenario's "
        "access-control policy; write DIR/zenoh/<process>.json5 (mode 0600) for every process "
        "(with --transport tls, its key and certificate in DIR/zenoh/tls/).",
    )
    rt.add_argument("--scenario", default="ieee33", help="built-in name or a .toml file")
    rt.add_argument("--port", type=int, default=None, help="TCP port (default: a free one)")
    rt.add_argument("--run-dir", required=True, type=Path, help="where zenoh/ is written")
    add_algo(rt, "decides the process set")
    rt.add_argument(
        "--replay-run",
        default=None,
        metavar="RUN",
        help="also write zenoh/replay.json5 for lcdm replay, allowed to publish under RUN only",
    )
    add_transport(rt)
    rt.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    from deploy.bus.router import run_router
    from deploy.scenario.model import load_scenario
    from deploy.scenario.processes import speakers

    check_transport(args)
    scn = load_scenario(args.scenario)
    run_router(
        scn.agent_ids,
        scn.edges,
        args.port,
        Path(args.run_dir),
        speakers=speakers(scn.agent_ids, args.algo),
        replay_run=args.replay_run,
        transport=args.transport,
    )
    return 0
