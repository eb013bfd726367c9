"""Key expressions of the bus contract: everything lives under ``lcdm/<run>/``.

Agent ids are the agent's bus name (``"12"``); its process is ``agent-<id>``. Every key and
key expression a process uses comes from a builder here (``ANY_AGENT`` / ``ANY_RUN`` make the
wildcard expressions), and :func:`parse_key` reads any contract key back, so the layout below
is written down once::

    lcdm/<run>/dso/episode | dso/signal | dso/buses     messages of the DSO
    lcdm/<run>/agent/<id>/bid | ready | critic          messages of agent <id>
    lcdm/<run>/alive/dso | alive/agent/<id>             liveliness tokens
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

PREFIX = "lcdm"
_RUN_CHARS = r"[A-Za-z0-9_-]{1,64}"
_AGENT_CHARS = r"[A-Za-z0-9_]{1,32}"
_RUN_RE = re.compile(rf"^{_RUN_CHARS}$")
_AGENT_RE = re.compile(rf"^{_AGENT_CHARS}$")
ANY_RUN = "*"
ANY_AGENT = "*"

KeyKind = Literal[
    "episode", "signal", "buses", "bid", "ready", "critic", "alive_dso", "alive_agent"
]
AGENT_MESSAGE_KINDS: tuple[KeyKind, ...] = ("bid", "ready", "critic")


def check_run(run: str) -> str:
    """Return ``run`` if it is a valid run id (or the ``*`` wildcard used in ACL rules)."""
    if run != ANY_RUN and not _RUN_RE.match(run):
        raise ValueError(f"run id {run!r}: must match [A-Za-z0-9_-]{{1,64}}")
    return run


def check_agent(agent_id: str) -> str:
    """Return ``agent_id`` if it is a valid agent id (a bus name such as ``12``) or ``*``."""
    if agent_id != ANY_AGENT and not _AGENT_RE.match(agent_id):
        raise ValueError(f"agent id {agent_id!r}: must match [A-Za-z0-9_]{{1,32}}")
    return agent_id


def run_prefix(run: str) -> str:
    return f"{PREFIX}/{check_run(run)}"


def everything(run: str) -> str:
    """Every key of one run (what the recorder subscribes to)."""
    return f"{run_prefix(run)}/**"


def dso_messages(run: str) -> str:
    """Every message key of the DSO (what agents subscribe to, what the DSO may put)."""
    return f"{run_prefix(run)}/dso/**"


def episode_key(run: str) -> str:
    return f"{run_prefix(run)}/dso/episode"


def signal_key(run: str) -> str:
    return f"{run_prefix(run)}/dso/signal"


def buses_key(run: str) -> str:
    return f"{run_prefix(run)}/dso/buses"


def agent_messages(run: str, agent_id: str) -> str:
    """Every message key of one agent (or of all, with ``ANY_AGENT``)."""
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/**"


def bid_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/bid"


def ready_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/ready"


def critic_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/agent/{check_agent(agent_id)}/critic"


def everything_alive(run: str) -> str:
    """Every liveliness token of one run (DSO and agents)."""
    return f"{run_prefix(run)}/alive/**"


def alive_dso_key(run: str) -> str:
    return f"{run_prefix(run)}/alive/dso"


def alive_agent_key(run: str, agent_id: str) -> str:
    return f"{run_prefix(run)}/alive/agent/{check_agent(agent_id)}"


def agent_process(agent_id: str) -> str:
    """Process (and Zenoh user) name of an agent."""
    return f"agent-{check_agent(agent_id)}"


@dataclass(frozen=True)
class ParsedKey:
    """A contract key read back: its run, what it is, and the agent it belongs to (if any)."""

    run: str
    kind: KeyKind
    agent_id: str | None = None

    @property
    def is_liveliness(self) -> bool:
        return self.kind in ("alive_dso", "alive_agent")


_KEY_RE = re.compile(
    rf"^{PREFIX}/(?P<run>{_RUN_CHARS})/(?:"
    r"dso/(?P<dso>episode|signal|buses)"
    rf"|agent/(?P<agent>{_AGENT_CHARS})/(?P<msg>bid|ready|critic)"
    rf"|alive/(?:(?P<alive_dso>dso)|agent/(?P<alive_agent>{_AGENT_CHARS})))$"
)


def parse_key(key: str) -> ParsedKey | None:
    """The parts of a concrete contract key (no wildcards), or None for any other key."""
    m = _KEY_RE.match(key)
    if m is None:
        return None
    run = m["run"]
    if m["dso"]:
        return ParsedKey(run, m["dso"])
    if m["agent"]:
        return ParsedKey(run, m["msg"], m["agent"])
    if m["alive_dso"]:
        return ParsedKey(run, "alive_dso")
    return ParsedKey(run, "alive_agent", m["alive_agent"])


def agent_of(key: str) -> str | None:
    """The agent id of an agent message key (bid, ready, critic), or None for any other key."""
    parsed = parse_key(key)
    return parsed.agent_id if parsed and parsed.kind in AGENT_MESSAGE_KINDS else None


def alive_agent_of(key: str) -> str | None:
    """The agent id of an agent's liveliness key, or None for any other key."""
    parsed = parse_key(key)
    return parsed.agent_id if parsed and parsed.kind == "alive_agent" else None
