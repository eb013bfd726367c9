"""DIR/deployment.json: who runs where in a phase, with every process's PSS and CPU time."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

from bus_schema import keys
from bus_schema.files import atomic_write_text
from deploy.bus.acl import Role
from deploy.bus.netns import Hosts
from deploy.run.layout import Phase
from deploy.run.usage import UsageMeter


@dataclass
class Deployment:
    """deployment.json of one phase: who runs where (the run id, each process's pid and the key
    expressions it publishes and announces), with every process's PSS and CPU time as last
    sampled. Written once the DSO has said who is live, again after every restart (so the pids
    are current) and when the DSO has ended (so the peaks then cover the whole phase)."""

    phase: Phase
    run: str
    endpoint: str
    roles: dict[str, Role]
    edges: Sequence[tuple[str, str]]
    netns: Hosts | None = None
    pids: dict[str, int | None] | None = None
    """As last written; None before the first write."""

    def write(self, pids: dict[str, int | None], meter: UsageMeter) -> None:
        usage = {name: u.model_dump() for name, u in meter.usage.items()}
        if self.netns is not None:  # where each process runs: its namespace and address
            for name in pids:
                host = {
                    "namespace": self.netns.namespace(name),
                    "address": self.netns.address[name],
                }
                usage[name] = {**usage.get(name, {}), **host}
        info = {
            "run": self.run,
            "key_prefix": keys.run_prefix(self.run),
            "router": {"endpoint": self.endpoint, "pid": pids["router"], **usage.get("router", {})},
            "processes": [
                {
                    "name": name,
                    "pid": pid,
                    "publishes": self.roles[name].publishes,
                    "tokens": self.roles[name].tokens,
                    **usage.get(name, {}),
                }
                for name, pid in pids.items()
                if name != "router"
            ],
            "pss_total_peak_kib": meter.total_peak_kib(),
            "comm_edges": [list(e) for e in self.edges],
            "split": self.phase.split,
        }
        atomic_write_text(self.phase.dir / "deployment.json", json.dumps(info, indent=1))
        self.pids = pids
