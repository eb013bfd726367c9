"""What a fault plan did: counts of injected faults from every process's JSON-lines log.

Every injected fault is a ``fault injected`` event: in the receiving process's log for a
message fault (its ``process`` is the target), in the supervisor's log for a process or link
fault (with a ``target`` field). ``DIR/faults.json`` holds the counts per kind and per target.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from bus_schema.fault_gates import FAULT_INJECTED
from bus_schema.jsonlog import read_log

VOID = "episode void"
"""The start of the DSO's event for a void attempt (docs/design.md#episode-protocol: more than
``void_imputed_share`` of its agent-hours imputed, or nobody left to wait for)."""


def fault_counts(log_dir: Path) -> dict[str, Any]:
    """``{"by_kind": {kind: n}, "by_target": {process: {kind: n}}, "total": n}``."""
    by_kind: Counter[str] = Counter()
    by_target: defaultdict[str, Counter[str]] = defaultdict(Counter)
    for path in sorted(Path(log_dir).glob("*.jsonl")):
        for e in read_log(path):
            if e.get("event") != FAULT_INJECTED:
                continue
            target = str(e.get("target", e.get("process", path.stem)))
            by_kind[e["kind"]] += 1
            by_target[target][e["kind"]] += 1
    return {
        "by_kind": dict(sorted(by_kind.items())),
        "by_target": {t: dict(sorted(c.items())) for t, c in sorted(by_target.items())},
        "total": sum(by_kind.values()),
    }


class FaultEffects(BaseModel):
    """What a training run went through, from its own files: the faults injected and what
    they caused (any run, with or without a plan)."""

    injected: dict[str, int] = Field(description="faults.json: injected per kind")
    restarts: dict[str, int] = Field(description="train_result.json: restarts per process")
    episodes_rerun: int = Field(description="episode starts beyond the first, per episode")
    counted: dict[int, float] = Field(description="episode done: wall time (s) per episode")
    void: int = Field(description="episode void events")
    imputed_hours: int = Field(description="imputed agent-hours of the counted episodes")
    imputed_hours_void: int = Field(description="imputed agent-hours of the void episodes")
    consensus_partial: int
    rejected: int = Field(description="messages the codec rejected")


def fault_effects(run_dir: Path) -> FaultEffects:
    """The effects of a run's faults, read from its logs, faults.json and train_result.json."""
    run_dir = Path(run_dir)
    counts = run_dir / "faults.json"
    injected = json.loads(counts.read_text())["by_kind"] if counts.exists() else {}
    events: Counter[str] = Counter()
    dso_log = run_dir / "logs" / "dso.jsonl"
    dso = read_log(dso_log) if dso_log.exists() else []
    for path in sorted((run_dir / "logs").glob("*.jsonl")):
        events.update(e.get("event", "") for e in read_log(path))
    starts = Counter(e["episode"] for e in dso if e["event"] == "hour open" and e["t"] == 0)
    done = [e for e in dso if e["event"] == "episode done"]
    void = [e for e in dso if e["event"].startswith(VOID)]
    result = run_dir / "train_result.json"
    return FaultEffects(
        injected=injected,
        restarts=json.loads(result.read_text())["restarts"] if result.exists() else {},
        episodes_rerun=sum(n - 1 for n in starts.values()),
        counted={e["episode"]: e["wall_s"] for e in done},
        void=len(void),
        imputed_hours=sum(e.get("imputed_hours", 0) for e in done),
        imputed_hours_void=sum(e.get("imputed_hours", 0) for e in void),
        consensus_partial=events["consensus partial"],
        rejected=events["rejected message"],
    )


def fault_report(run_dir: Path) -> list[str]:
    """The lines ``lcdm report`` prints for a run with a fault plan: what was injected, next
    to what it caused (restarts, episodes re-run and void, imputed bids, consensus rounds with
    fewer neighbours, rejected messages). Empty for a run without one."""
    if not (Path(run_dir) / "faults.json").exists():
        return []
    fx = fault_effects(run_dir)
    restarted = ", ".join(f"{p} {n}" for p, n in fx.restarts.items() if n) or "none"
    injected = ", ".join(f"{k} {n}" for k, n in fx.injected.items()) or "nothing"
    return [
        f"faults injected: {injected}",
        f"  restarts: {restarted}; episodes re-run: {fx.episodes_rerun} ({fx.void} void, "
        f"{fx.imputed_hours_void} imputed agent-hours in them); imputed agent-hours: "
        f"{fx.imputed_hours}",
        f"  consensus rounds with fewer neighbours: {fx.consensus_partial}; "
        f"rejected messages: {fx.rejected}",
    ]
