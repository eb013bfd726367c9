"""The command line every bus process shares: ``python -m <package> --config FILE``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel

Config = TypeVar("Config", bound=BaseModel)

EXIT_BAD_CONFIG = 2
"""A missing or invalid config file: restarting the process cannot help."""
EXIT_GAVE_UP = 3
"""The process ended for good on its own verdict (the DSO gave up on a run in which nobody
trains): restarting it would only run the same void attempts again."""
FINAL_EXIT_CODES = (0, EXIT_BAD_CONFIG, EXIT_GAVE_UP)
"""Exit codes a supervisor does not restart."""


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
        return EXIT_BAD_CONFIG
    return run(cfg)
