"""``python -m dso_service --config FILE``: run the DSO process from its private config."""

from __future__ import annotations

import sys

from bus_schema.process_main import process_main
from dso_service.config import DSOConfig


def _run(cfg: DSOConfig) -> int:
    from dso_service.process import DSOService

    return DSOService(cfg).run()


def main(argv: list[str] | None = None) -> int:
    return process_main(
        argv,
        prog="python -m dso_service",
        description="The DSO process: clears every hour with the OPF and publishes DLMP and "
        "carbon intensity to the agents over the Zenoh bus.",
        config_type=DSOConfig,
        run=_run,
    )


if __name__ == "__main__":
    sys.exit(main())
