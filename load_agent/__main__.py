"""``python -m load_agent --config FILE``: run one agent process from its private config."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from load_agent.config import AgentConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m load_agent",
        description="A flexible-load agent: bids its demand each hour, settles privately, "
        "learns (CMACPO or a baseline) and averages critics with its graph neighbours.",
    )
    parser.add_argument(
        "--config", type=Path, required=True, help="the agent's private config (JSON)"
    )
    args = parser.parse_args(argv)
    try:
        cfg = AgentConfig.model_validate_json(args.config.read_text())
    except (OSError, ValueError) as err:
        print(f"error: --config {args.config}: {err}", file=sys.stderr)
        return 2
    from load_agent.process import AgentProcess

    return AgentProcess(cfg).run()


if __name__ == "__main__":
    sys.exit(main())
