"""``python -m load_agent --config FILE``: run one agent process from its private config."""

from __future__ import annotations

import sys

from bus_schema.process_main import process_main
from load_agent.config import AgentConfig


def _run(cfg: AgentConfig) -> int:
    from load_agent.process import AgentProcess

    return AgentProcess(cfg).run()


def main(argv: list[str] | None = None) -> int:
    return process_main(
        argv,
        prog="python -m load_agent",
        description="A flexible-load agent: bids its demand each hour, settles privately, "
        "learns (CMACPO or a baseline) and averages critics with its graph neighbours.",
        config_type=AgentConfig,
        run=_run,
    )


if __name__ == "__main__":
    sys.exit(main())
