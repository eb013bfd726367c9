"""Key expressions of the bus contract: everything lives under ``lcdm/<run>/``.

Agent ids are the agent's bus name (``"12"``); its process is ``agent-<id>``.
"""

from __future__ import annotations

import re

PREFIX = "lcdm"
_RUN_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_AGENT_RE = re.compile(r"^[A-Za-z0-9_]{1,32}$")
ANY_RUN = "*"


def check_run(run: str) -> str:
    """Return ``run`` if it is a valid run id (or the ``*`` wildcard used in ACL rules)."""
    if run != ANY_RUN and not _RUN_RE.match(run):
        raise ValueError(f"run id {run!r}: must match [A-Za-z0-9_-]{{1,64}}")
    return run


def check_agent(agent_id: str) -> str:
    """Return ``agent_id`` if it is a valid agent id (a bus name such as ``12``)."""
    if agent_id != "*" and not _AGENT_RE.match(agent_id):
        raise ValueError(f"agent id {agent_id!r}: must match [A-Za-z0-9_]{{1,32}}")
    return agent_id


def run_prefix(run: str) -> str:
    return f"{PREFIX}/{check_run(run)}"


def everything(run: str) -> str:
    """Every key of one run (what the recorder subscribes to)."""
    return f"{run_prefix(run)}/**"


def episode_key(run: str) -> str:
    return f"{run_prefix(run)}/dso/episode"


def signal_key(run: str) -> str:
    return f"{run_prefix(run)}/dso/signal"


def bid_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/bid"


def ready_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/ready"


def critic_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/critic"


def alive_dso_key(run: str) -> str:
    return f"{run_prefix(run)}/alive/dso"


def alive_agent_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/alive/agent/{check_agent(agent_id)}"


def agent_process(agent_id: str) -> str:
    """Process (and Zenoh user) name of an agent."""
    return f"agent-{check_agent(agent_id)}"


_AGENT_KEY_RE = re.compile(rf"^{PREFIX}/[A-Za-z0-9_-]+/agent/([A-Za-z0-9_]+)/(bid|ready|critic)$")


def agent_of(key: str) -> str | None:
    """The agent id an agent key belongs to, or None for a non-agent key."""
    m = _AGENT_KEY_RE.match(key)
    return m.group(1) if m else None
