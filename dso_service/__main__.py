"""``python -m dso_service --config FILE``: run the DSO process from its private config."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dso_service.config import DSOConfig
from dso_service.process import DSOService


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dso_service",
        description="The DSO process: clears every hour with the OPF and publishes DLMP and "
        "carbon intensity to the agents over the Zenoh bus.",
    )
    parser.add_argument(
        "--config", type=Path, required=True, help="the DSO's private config (JSON)"
    )
    args = parser.parse_args(argv)
    try:
        cfg = DSOConfig.model_validate_json(args.config.read_text())
    except (OSError, ValueError) as err:
        print(f"error: --config {args.config}: {err}", file=sys.stderr)
        return 2
    return DSOService(cfg).run()


if __name__ == "__main__":
    sys.exit(main())
