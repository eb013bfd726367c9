"""The ``--algo`` argument of every verb that takes one: a built-in learner or a plug-in
``module:Class``, resolved (imported and checked against the learner interface) when the
command line is parsed, so a bad one exits 2 naming ``--algo`` and why."""

from __future__ import annotations

import argparse


def algo_arg(value: str) -> str:
    """``value`` if it names a learner (``load_agent.learner_kind``), else an argparse error."""
    from load_agent.learner_kind import learner_kind

    try:
        learner_kind(value)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return value


def add_algo(p: argparse.ArgumentParser, what: str) -> None:
    """``--algo`` on ``p``; ``what`` says what it decides there."""
    from load_agent.algos import ALGOS

    p.add_argument(
        "--algo",
        default="cmacpo",
        type=algo_arg,
        metavar="ALGO",
        help=f"{what}: a built-in learner ({', '.join(ALGOS)}; default cmacpo) or a plug-in "
        "module.path:ClassName (docs/design.md#learner-plug-ins)",
    )
