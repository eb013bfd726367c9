"""``lcdm router``: the embedded router with the scenario's access control, on its own."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_router(sub: argparse._SubParsersAction[argparse.ArgumentParser], algos: list[str]) -> None:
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


def cmd_router(args: argparse.Namespace) -> int:
    from deploy.bus.router import run_router
    from deploy.scenario.model import load_scenario
    from deploy.scenario.processes import speakers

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
