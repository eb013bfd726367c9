"""The fault plan: a TOML file of seeded faults, validated, then split by who applies each one.

Shape (issue 9)::

    seed = 7
    [[fault]]
    kind = "kill"            # kill | stop | restart-router | partition | drop | delay |
    target = "agent-17"      #   duplicate | reorder | corrupt
    at_episode = 2
    at_hour = 10             # optional
    [[fault]]
    kind = "drop"
    keys = ["agent/*/critic"]   # relative to lcdm/<run>/
    probability = 0.2

Process and link faults (``kill``, ``stop``, ``restart-router``, ``partition``) are applied by
the supervisor when the DSO reaches ``at_episode``/``at_hour``; message faults are applied on
the receiving side by the target processes' inboxes (every bus process when ``target`` is
absent), each with its own seed derived from the plan's seed, the run seed and its name.
"""

from __future__ import annotations

import tomllib
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bus_schema import keys
from bus_schema.faults import LIVELINESS_KINDS, MessageFaults, MessageRule
from deploy.scenario.model import load_scenario
from deploy.scenario.processes import speakers

ROUTER = "router"
PROCESS_KINDS = ("kill", "stop", "restart-router", "partition")
MESSAGE_KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt")
_KINDS = (*PROCESS_KINDS, *MESSAGE_KINDS)


class _Fault(BaseModel):
    model_config = ConfigDict(extra="forbid")

    @property
    def targets(self) -> list[str]:
        """Process names, with ``central`` spelled as the process is (``agent-central``)."""
        target = getattr(self, "target", None)
        names = [] if target is None else [target] if isinstance(target, str) else target
        return ["agent-central" if n == "central" else n for n in names]


class ProcessFault(_Fault):
    """A signal from the supervisor (kill, stop), a router restart, or a cut link."""

    kind: Literal["kill", "stop", "restart-router", "partition"]
    target: str | list[str] = Field(
        ROUTER, description="dso, agent-<id>, central, router (or a list)"
    )
    at_episode: int = Field(ge=0, description="the DSO's episode it happens in")
    at_hour: int = Field(0, ge=0, description="the hour inside that episode")
    duration_s: float = Field(
        0.0, ge=0.0, description="stop, partition: how long; restart-router: time down"
    )

    @model_validator(mode="after")
    def _consistent(self) -> ProcessFault:
        if self.kind in ("stop", "partition") and self.duration_s <= 0:
            raise ValueError(f"duration_s: a {self.kind} needs a positive duration_s")
        routers = [t for t in self.targets if t == ROUTER]
        if self.kind == "restart-router" and self.targets != [ROUTER]:
            raise ValueError("target: restart-router acts on the router only")
        if self.kind != "restart-router" and routers:
            raise ValueError(f"target: {self.kind} cannot target the router (use restart-router)")
        return self


class MessageFault(_Fault):
    """A fault on payloads as the target processes receive them (``bus_schema.faults``)."""

    kind: Literal["drop", "delay", "duplicate", "reorder", "corrupt"]
    keys: list[str] = Field(min_length=1, description="key expressions relative to lcdm/<run>/")
    probability: float = Field(ge=0.0, le=1.0, description="chance per received payload")
    target: str | list[str] | None = Field(None, description="receiving processes (all if absent)")
    episodes: tuple[int, int] | None = Field(None, description="[first, last] (all if absent)")
    delay_ms: float = Field(0.0, ge=0.0, description="delay: added latency")
    jitter_ms: float = Field(0.0, ge=0.0, description="delay: +- uniform jitter")

    @model_validator(mode="after")
    def _consistent(self) -> MessageFault:
        if self.episodes is not None and self.episodes[1] < self.episodes[0]:
            raise ValueError(f"episodes: window {list(self.episodes)} ends before it starts")
        if self.kind != "delay" and (self.delay_ms or self.jitter_ms):
            raise ValueError("delay_ms: only a delay fault has a delay")
        if self.kind == "delay" and self.delay_ms <= 0:
            raise ValueError("delay_ms: a delay fault needs a positive delay_ms")
        if ROUTER in self.targets:
            raise ValueError("target: the router receives no messages of its own")
        for k in self.keys:
            if k.startswith(("/", f"{keys.PREFIX}/")):
                raise ValueError(f"keys: {k!r} must be relative to lcdm/<run>/")
            try:
                zenoh.KeyExpr(f"{keys.PREFIX}/run/{k}")
            except zenoh.ZError as err:
                raise ValueError(f"keys: {k!r} is not a key expression ({err})") from None
        return self


Fault = Annotated[ProcessFault | MessageFault, Field(discriminator="kind")]


class FaultPlan(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, description="with the run seed, seeds every random choice")
    fault: list[Fault] = Field(default_factory=list, description="the faults, [[fault]] tables")

    @property
    def process_faults(self) -> list[tuple[int, ProcessFault]]:
        """(index in the plan, fault) of the supervisor's faults, in the order they fall due."""
        found = [(i, f) for i, f in enumerate(self.fault) if isinstance(f, ProcessFault)]
        return sorted(found, key=lambda x: (x[1].at_episode, x[1].at_hour, x[0]))


def _format(err: ValidationError, source: str) -> str:
    """One line per error: ``source: fault[i] (kind) field: reason (got value)``."""
    lines = []
    for e in err.errors(include_url=False):
        loc = list(e["loc"])
        where = ""
        if len(loc) >= 2 and loc[0] == "fault" and isinstance(loc[1], int):
            where, loc = f"fault[{loc[1]}]", loc[2:]
            if loc and loc[0] in _KINDS:
                where, loc = f"{where} ({loc[0]})", loc[1:]
        field = ".".join(str(p) for p in loc)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] in ("union_tag_invalid", "union_tag_not_found"):
            got = e["input"].get("kind") if isinstance(e["input"], dict) else None
            field, msg = "kind", f"{'missing' if got is None else f'unknown kind {got!r}'}"
            msg += f"; one of {', '.join(_KINDS)}"
        elif not field and ": " in msg:
            field, msg = msg.split(": ", 1)
        elif e["type"] not in ("missing", "extra_forbidden", "value_error"):
            msg += f" (got {e['input']!r})"
        lines.append(f"{source}: {' '.join(p for p in (where, field) if p)}: {msg}")
    return "\n".join(lines)


def parse_plan(text: str, source: str = "plan") -> FaultPlan:
    """A plan from TOML text; ValueError naming the entry (``fault[i]``), field and reason."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{source}: invalid TOML: {err}") from None
    try:
        return FaultPlan.model_validate(data)
    except ValidationError as err:
        raise ValueError(_format(err, source)) from None


def load_plan(path: Path) -> FaultPlan:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ValueError(f"fault plan {path}: {err.strerror}") from None
    return parse_plan(text, str(path))


def contract_keys(agent_ids: Sequence[str]) -> list[str]:
    """Every message key of one deployment, relative to lcdm/<run>/."""
    per_agent = [f"agent/{a}/{kind}" for a in agent_ids for kind in ("bid", "ready", "critic")]
    return ["dso/episode", "dso/signal", *per_agent]


def liveliness_keys(agent_ids: Sequence[str]) -> list[str]:
    """Every liveliness token key of one deployment, relative to lcdm/<run>/."""
    return ["alive/dso", *(f"alive/agent/{a}" for a in agent_ids)]


def check_plan(
    plan: FaultPlan,
    processes: Sequence[str],
    agent_ids: Sequence[str],
    horizon: int,
    source: str = "plan",
) -> None:
    """That every target is a process of this deployment, every hour inside the horizon and
    every key matches some message or liveliness key (and none a liveliness key for a kind
    that does not act on liveliness, ``corrupt``); ValueError naming the entry and field
    otherwise."""
    known = [*processes, ROUTER]

    def exprs(relative: list[str]) -> list[zenoh.KeyExpr]:
        return [zenoh.KeyExpr(f"{keys.PREFIX}/run/{k}") for k in relative]

    messages, alive = exprs(contract_keys(agent_ids)), exprs(liveliness_keys(agent_ids))
    for i, f in enumerate(plan.fault):
        where = f"{source}: fault[{i}] ({f.kind})"
        for t in f.targets:
            if t not in known:
                raise ValueError(
                    f"{where} target: {t!r} is not a process of this deployment "
                    f"({', '.join(known)})"
                )
        if isinstance(f, ProcessFault) and f.at_hour >= horizon:
            raise ValueError(
                f"{where} at_hour: {f.at_hour} is outside the horizon 0..{horizon - 1}"
            )
        if isinstance(f, MessageFault):
            for k in f.keys:
                expr = zenoh.KeyExpr(f"{keys.PREFIX}/run/{k}")
                live = any(expr.intersects(c) for c in alive)
                if live and f.kind not in LIVELINESS_KINDS:
                    raise ValueError(
                        f"{where} keys: {k!r} matches liveliness keys (alive/...): {f.kind} "
                        "does not apply to a liveliness change (only "
                        f"{', '.join(LIVELINESS_KINDS)} do)"
                    )
                if not live and not any(expr.intersects(c) for c in messages):
                    raise ValueError(
                        f"{where} keys: {k!r} matches no message key of the contract "
                        "and no liveliness key"
                    )


def check_for(plan: FaultPlan, scenario: str, algo: str, source: str = "plan") -> None:
    """:func:`check_plan` against the deployment of ``scenario`` trained with ``algo``."""
    scn = load_scenario(scenario)
    processes = ["dso", *speakers(scn.agent_ids, algo)]
    check_plan(plan, processes, scn.agent_ids, scn.horizon, source)


def process_seed(plan_seed: int, run_seed: int, process: str) -> int:
    """The seed of one process's message faults: the same plan and run give the same faults."""
    seq = np.random.SeedSequence([plan_seed, run_seed, zlib.crc32(process.encode())])
    return int(seq.generate_state(1, dtype=np.uint64)[0] >> 1)


def message_faults(
    plan: FaultPlan,
    process: str,
    run: str,
    run_seed: int,
    speakers: Mapping[str, Sequence[str]],
    links: bool = False,
) -> MessageFaults | None:
    """The rules one bus process applies to what it receives (None when there are none).

    ``speakers`` maps each agent process to the agent ids it publishes for. A partition of
    process P is a cut at both ends: P drops everything it receives, every other process
    drops what P publishes; with ``links`` (``--hosts netns``) the supervisor takes P's link
    down instead and there is no cut here.
    """
    prefix = keys.run_prefix(run)
    rules: list[MessageRule] = []
    for f in plan.fault:
        if isinstance(f, MessageFault) and (f.target is None or process in f.targets):
            rules.append(
                MessageRule(
                    kind=f.kind,
                    keys=[f"{prefix}/{k}" for k in f.keys],
                    probability=f.probability,
                    episodes=f.episodes,
                    delay_ms=f.delay_ms,
                    jitter_ms=f.jitter_ms,
                )
            )
        elif isinstance(f, ProcessFault) and f.kind == "partition" and not links:
            if process in f.targets:
                cut = [keys.everything(run)]
            else:
                cut = [
                    keys.dso_messages(run) if t == "dso" else keys.agent_messages(run, a)
                    for t in f.targets
                    for a in (speakers.get(t, [None]) if t != "dso" else [None])
                ]
            rules.append(
                MessageRule(
                    kind="cut",
                    keys=cut,
                    at_episode=f.at_episode,
                    at_hour=f.at_hour,
                    duration_s=f.duration_s,
                )
            )
    if not rules:
        return None
    return MessageFaults(seed=process_seed(plan.seed, run_seed, process), rules=rules)


def describe(plan: FaultPlan) -> list[str]:
    """One line per fault, as ``lcdm faults check`` prints them."""
    lines = [f"seed {plan.seed}, {len(plan.fault)} fault(s)"]
    for i, f in enumerate(plan.fault):
        if isinstance(f, ProcessFault):
            what = f"{f.kind} {', '.join(f.targets)} at episode {f.at_episode} hour {f.at_hour}"
            if f.duration_s:
                what += f" for {f.duration_s:g} s"
        else:
            who = ", ".join(f.targets) if f.target is not None else "every process"
            when = f" in episodes {f.episodes[0]}..{f.episodes[1]}" if f.episodes else ""
            what = f"{f.kind} {f.probability:g} of {', '.join(f.keys)} received by {who}{when}"
            if f.kind == "delay":
                what += f" ({f.delay_ms:g} +- {f.jitter_ms:g} ms)"
        lines.append(f"  fault[{i}]: {what}")
    return lines
