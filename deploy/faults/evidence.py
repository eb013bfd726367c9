"""What a fault plan did: counts of injected faults from every process's JSON-lines log.

Every injected fault is a ``fault injected`` event: in the receiving process's log for a
message fault (its ``process`` is the target), in the supervisor's log for a process or link
fault (with a ``target`` field). ``DIR/faults.json`` holds the counts per kind and per target.
"""

from __future__ import annotations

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
