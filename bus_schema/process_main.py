"""The command line every bus process shares: ``python -m <package> --config FILE``."""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel

from bus_schema.blas_threads import one_blas_thread
from bus_schema.session import stopping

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
    one_blas_thread()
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
    try:
        return run(cfg)
    except Exception:
        # The SIGTERM handler raises SystemExit wherever the main thread is, and inside a
        # queue's Condition wait that can break the lock's own bookkeeping ("release unlocked
        # lock") as the stack unwinds: an orderly stop still, so exit 0, with the trace shown.
        if not stopping():
            raise
        traceback.print_exc()
        print("the exception above was raised while stopping on SIGTERM: exit 0", file=sys.stderr)
        return 0
