"""``lcdm``: run, evaluate and inspect local multi-process deployments.

One module per verb group, each verb's parser beside its handler: ``run`` (up, eval),
``experiments`` (simulate, report, reproduce, bench), ``bus`` (router), ``faults`` (check,
matrix), ``recording`` (record, replay, verify, audit), ``view``. A handler imports what it
runs when it runs, so ``lcdm --help`` loads neither torch nor the grid stack.
"""

from __future__ import annotations

import argparse
import sys

from bus_schema.blas_threads import one_blas_thread
from deploy.cli import bus, experiments, faults, recording, run, sites, view


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lcdm",
        description="Low-carbon demand management: a DSO and flexible-load agents that learn "
        "CMACPO, each its own process on a Zenoh bus.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run.add_parsers(sub)
    experiments.add_parsers(sub)
    bus.add_router(sub)
    faults.add_faults(sub)
    recording.add_parsers(sub)
    view.add_view(sub)
    sites.add_sites(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    one_blas_thread()  # before a handler imports numpy, so its processes inherit it too
    try:
        code: int = args.func(args)
        return code
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
