"""The command line every bus process shares: ``python -m <package> --config FILE``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel

Config = TypeVar("Config", bound=BaseModel)


def process_main(
    argv: list[str] | None,
    *,
    prog: str,
    description: str,
    config_type: type[Config],
    run: Callable[[Config], int],
) -> int:
    """Parse ``--config``, validate the private config file, run the process.

    A missing or invalid file exits 2 with a message naming the file and the field.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument(
        "--config", type=Path, required=True, help="this process's private config (JSON)"
    )
    args = parser.parse_args(argv)
    try:
        cfg = config_type.model_validate_json(args.config.read_text())
    except (OSError, ValueError) as err:
        print(f"error: --config {args.config}: {err}", file=sys.stderr)
        return 2
    return run(cfg)
