"""Resource use of a deployment's processes, read from Linux /proc: memory (PSS) and CPU time.

PSS (proportional set size, ``Pss`` of /proc/<pid>/smaps_rollup) counts a page shared by k
processes as 1/k to each, so the PSS of all processes sums to what the deployment costs the
machine; resident size would count the shared torch and zenoh libraries once per agent.
CPU time is utime + stime of /proc/<pid>/stat. A process that has ended reads as None.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from pydantic import BaseModel

_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def pss_kib(pid: int) -> int | None:
    """Proportional set size of ``pid`` in KiB, or None if it is gone (or not readable)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup", encoding="ascii") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds ``pid`` has used so far, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            stat = f.read()
    except OSError:
        return None
    # the command name (field 2) may hold spaces; the fields after its ')' are fixed
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS


class ProcessUsage(BaseModel):
    """One process's memory and CPU as last sampled, with its peak PSS over the samples."""

    pss_kib: int | None = None
    pss_peak_kib: int | None = None
    cpu_s: float | None = None


class UsageMeter:
    """Samples PSS and CPU time of named processes; keeps each one's peak PSS.

    A restarted process keeps its name, so its peak is over every incarnation and its CPU
    time is that of the incarnation sampled last.
    """

    def __init__(self) -> None:
        self.usage: dict[str, ProcessUsage] = {}

    def sample(self, pids: Mapping[str, int | None]) -> None:
        for name, pid in pids.items():
            u = self.usage.setdefault(name, ProcessUsage())
            if pid is None or (pss := pss_kib(pid)) is None:
                continue
            u.pss_kib = pss
            u.pss_peak_kib = max(pss, u.pss_peak_kib or 0)
            u.cpu_s = cpu_s(pid)

    def total_peak_kib(self) -> int:
        """Sum of the per-process peaks: an upper bound on the deployment's peak PSS."""
        return sum(u.pss_peak_kib or 0 for u in self.usage.values())
