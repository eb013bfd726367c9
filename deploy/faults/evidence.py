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

from bus_schema.jsonlog import read_log

INJECTED = "fault injected"


def fault_counts(log_dir: Path) -> dict[str, Any]:
    """``{"by_kind": {kind: n}, "by_target": {process: {kind: n}}, "total": n}``."""
    by_kind: Counter[str] = Counter()
    by_target: defaultdict[str, Counter[str]] = defaultdict(Counter)
    for path in sorted(Path(log_dir).glob("*.jsonl")):
        for e in read_log(path):
            if e.get("event") != INJECTED:
                continue
            target = str(e.get("target", e.get("process", path.stem)))
            by_kind[e["kind"]] += 1
            by_target[target][e["kind"]] += 1
    return {
        "by_kind": dict(sorted(by_kind.items())),
        "by_target": {t: dict(sorted(c.items())) for t, c in sorted(by_target.items())},
        "total": sum(by_kind.values()),
    }


def fault_report(run_dir: Path) -> list[str]:
    """The lines ``lcdm report`` prints for a run with a fault plan: what was injected, next
    to what it caused (restarts, episodes re-run, imputed bids, consensus rounds with fewer
    neighbours, rejected messages). Empty for a run without one."""
    run_dir = Path(run_dir)
    if not (run_dir / "faults.json").exists():
        return []
    counts = json.loads((run_dir / "faults.json").read_text())
    events: Counter[str] = Counter()
    dso = (
        read_log(run_dir / "logs" / "dso.jsonl")
        if (run_dir / "logs" / "dso.jsonl").exists()
        else []
    )
    for path in sorted((run_dir / "logs").glob("*.jsonl")):
        events.update(e.get("event", "") for e in read_log(path))
    starts = Counter(e["episode"] for e in dso if e["event"] == "hour open" and e["t"] == 0)
    imputed = sum(e.get("imputed_hours", 0) for e in dso if e["event"] == "episode done")
    result = run_dir / "train_result.json"
    restarts = json.loads(result.read_text())["restarts"] if result.exists() else {}
    restarted = ", ".join(f"{p} {n}" for p, n in restarts.items() if n) or "none"
    injected = ", ".join(f"{k} {n}" for k, n in counts["by_kind"].items()) or "nothing"
    return [
        f"faults injected: {injected}",
        f"  restarts: {restarted}; episodes re-run: {sum(n - 1 for n in starts.values())}; "
        f"imputed agent-hours: {imputed}",
        f"  consensus rounds with fewer neighbours: {events['consensus partial']}; "
        f"rejected messages: {events['rejected message']}",
    ]
