"""A scenario scaled out to more agents (``ieee123-50``): buses, graph, loads and allowances.

The rule, so a larger case means what the template means (docs/experiments.md, "Scale"):

- **Buses.** The template's agents (the paper's 10 on ieee123) plus agents at other load buses
  of the feeder (nonzero nominal load), spread evenly over the remaining load buses in IEEE
  node order; agents are ordered by node number.
- **Loads.** A template agent keeps its own parameters. The k-th added agent (in node order)
  takes those of template agent k mod n (its profile column, run length, default start and
  utility). Every agent's sizes (p_uc_mw, p_a_max_mw, p_tr_mw) are then multiplied by
  n_template / n_agents and util_a divided by it, so the feeder carries the same total
  flexible load as in the template (50 agents at the template's size would add about 12 MW to
  a 3.5 MW feeder) and each agent's marginal utility b + 2 a P over [0, P_a_max] is unchanged.
- **Allowances.** As in the template: in proportion to each agent's Case I emission (alpha = 1,
  the default start) cleared through the DSO's OPF, with the total chosen so that Case I
  exceeds it by the same factor as the template's Case I exceeds the template's total, both
  measured on the same training days.
- **Graph.** A ring over the agents in node order plus a chord from every other agent of the
  first half to the agent opposite: connected, degree at most 3, diameter about n / 4.
- **Timing.** The template's, but the DSO waits at least 6 s per agent for all to come up
  (n processes importing torch on 2 cores).

``python -m deploy.experiments.scale_out --template ieee123 --agents 50
--out deploy/scenario/builtin/ieee123-50.toml``
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from deploy.experiments import oracle
from deploy.scenario.model import Scenario, load_scenario
from dso_service.grid import load_grid
from dso_service.profiles import load_profiles

MAX_DEGREE = 3


def ring_with_chords(ids: Sequence[str]) -> list[tuple[str, str]]:
    """Ring over ``ids`` in order, plus (i, i + n/2) for every even i < n/2 (n >= 6)."""
    n = len(ids)
    edges = [(ids[i], ids[(i + 1) % n]) for i in range(n)] if n > 2 else [(ids[0], ids[-1])]
    if n >= 6:
        edges += [(ids[i], ids[i + n // 2]) for i in range(0, n // 2, 2) if i + n // 2 < n]
    return edges


def pick_buses(load_buses: Sequence[str], keep: Sequence[str], n: int) -> list[str]:
    """``keep`` plus n - len(keep) others spread evenly over the rest, all in node order."""
    rest = sorted((b for b in load_buses if b not in keep), key=int)
    extra = n - len(keep)
    if extra < 0 or extra > len(rest):
        raise ValueError(f"agents: {n} needs between {len(keep)} and {len(keep) + len(rest)}")
    picks = np.round(np.linspace(0, len(rest) - 1, extra)).astype(int) if extra else []
    return sorted([*keep, *(rest[i] for i in picks)], key=int)


def layout(template: Scenario, n_agents: int, name: str) -> Scenario:
    """The scaled scenario with the template's allowance per agent scaled like the loads (a
    placeholder: ``with_case1_allowances`` sets the real ones)."""
    grid = load_grid(template.network)
    load_buses = [b for b, p in zip(grid.bus_names, grid.p_load_mw, strict=True) if p > 0]
    if missing := sorted(set(template.agent_ids) - set(load_buses)):
        raise ValueError(f"template agents {missing} are not at load buses of {template.network}")
    buses = pick_buses(load_buses, template.agent_ids, n_agents)
    by_id = {a.agent_id: a for a in template.agents}
    scale = len(template.agents) / n_agents
    agents = []
    added = 0
    for bus in buses:
        if bus in by_id:
            src = by_id[bus]
        else:
            src = template.agents[added % len(template.agents)]
            added += 1
        agents.append(
            src.model_copy(
                update={
                    "agent_id": bus,
                    "p_uc_mw": round(src.p_uc_mw * scale, 5),
                    "p_a_max_mw": round(src.p_a_max_mw * scale, 5),
                    "p_tr_mw": round(src.p_tr_mw * scale, 5),
                    "util_a": round(src.util_a / scale, 1),
                    "connection_mw": None
                    if src.connection_mw is None
                    else round(src.connection_mw * scale, 5),
                    "allowance_t": round(src.allowance_t * scale, 4),
                }
            )
        )
    return Scenario(
        name=name,
        network=template.network,
        horizon=template.horizon,
        allowance_total_t=round(sum(a.allowance_t for a in agents), 6),
        agent_power_factor=template.agent_power_factor,
        agents=agents,
        edges=ring_with_chords(buses),
        timing=template.timing.model_copy(
            update={"start_deadline_s": max(template.timing.start_deadline_s, 6.0 * n_agents)}
        ),
    )


def subset(scn: Scenario, n: int) -> Scenario:
    """``n`` of the scenario's agents spread evenly over its order, each with its own load and
    allowance, a ring with chords over them (for ``lcdm bench scale``)."""
    if not 1 <= n <= len(scn.agents):
        raise ValueError(f"agents: {n} not between 1 and {len(scn.agents)}")
    picks = np.round(np.linspace(0, len(scn.agents) - 1, n)).astype(int)
    agents = [scn.agents[i] for i in picks]
    return scn.model_copy(
        update={
            "name": f"{scn.name}-sub{n}",
            "agents": agents,
            "allowance_total_t": round(sum(a.allowance_t for a in agents), 6),
            "edges": ring_with_chords([a.agent_id for a in agents]) if n > 1 else [],
        }
    )


def case1_emission_t(scn: Scenario, days: np.ndarray, batch: int = 8) -> np.ndarray:
    """[A] each agent's mean daily emission in Case I (``deploy.experiments.oracle.case1``: alpha =
    1, the default start, cleared through the DSO's OPF) on ``days``, ``batch`` days at a time (a
    batched problem's memory grows faster than its size: 105 ieee123 days in one OPF call exhausted
    22 GB). A day with an hour the OPF did not solve optimally is left out."""
    clearing = oracle.Clearing(scn)
    emission, solved = [], []
    for k in range(0, len(days), batch):
        out = oracle.case1(clearing, days[k : k + batch])
        emission.append(out.emission_t)
        solved.append(out.trace.ok.all(axis=1))
    e, ok = np.concatenate(emission), np.concatenate(solved)
    if not ok.any():
        raise RuntimeError(f"{scn.name}: no Case I day cleared optimally in every hour")
    if not ok.all():
        print(
            f"{scn.name}: Case I left out {int((~ok).sum())} of {len(days)} days with an hour "
            "not cleared optimally",
            file=sys.stderr,
        )
    return e[ok].mean(axis=0)


def with_case1_allowances(scn: Scenario, template: Scenario, days: np.ndarray) -> Scenario:
    """Allowances in proportion to Case I emission, the total as far below Case I as the
    template's (both measured on ``days``); the rounding residue goes to the last agent."""
    e_template = case1_emission_t(template, days).sum()
    e = case1_emission_t(scn, days)
    total = round(template.allowance_total_t * e.sum() / e_template, 2)
    share = np.round(total * e / e.sum(), 4)
    share[-1] = round(total - share[:-1].sum(), 4)
    agents = [
        a.model_copy(update={"allowance_t": float(x)})
        for a, x in zip(scn.agents, share, strict=True)
    ]
    return scn.model_copy(update={"agents": agents, "allowance_total_t": total})


def to_toml(scn: Scenario, header: str) -> str:
    """The scenario as a TOML file in the layout of the hand-written ones (a built-in network:
    a feeder's [network] table, with its paths, is the template's to copy by hand)."""
    if not isinstance(scn.network, str):
        raise ValueError(f"{scn.name}: scale_out writes scenarios on a built-in network only")
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [
        f'name = "{scn.name}"',
        f'network = "{scn.network}"',
        f"horizon = {scn.horizon}",
        f"allowance_total_t = {scn.allowance_total_t}",
        f"agent_power_factor = {scn.agent_power_factor}",
        "edges = [",
        *(f'    ["{a}", "{b}"],' for a, b in scn.edges),
        "]",
        "",
        "[timing]",
        *(f"{k} = {v}" for k, v in scn.timing.model_dump().items()),
    ]
    for a in scn.agents:
        lines += ["", "[[agents]]"]
        for k, v in a.model_dump(exclude_none=True).items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m deploy.experiments.scale_out",
        description="Write a scenario scaled out from a template to more agents (the rule is "
        "this module's docstring).",
    )
    ap.add_argument("--template", default="ieee123", help="built-in name or a .toml file")
    ap.add_argument("--agents", type=int, default=50, help="number of agents (default 50)")
    ap.add_argument("--name", default=None, help="scenario name (default <template>-<agents>)")
    ap.add_argument("--step", type=int, default=6, help="Case I on every step-th training day")
    ap.add_argument("--out", type=Path, required=True, help="the TOML file to write")
    args = ap.parse_args(argv)
    template = load_scenario(args.template)
    name = args.name or f"{template.name}-{args.agents}"
    days = np.asarray(load_profiles().train_days[:: args.step], dtype=np.int64)
    print(f"{name}: Case I on {len(days)} training days ...", file=sys.stderr)
    scn = with_case1_allowances(layout(template, args.agents, name), template, days)
    header = (
        f"{name}: {args.agents} agents on the {template.network} feeder, scaled out from the\n"
        f"{template.name} scenario. GENERATED by\n"
        f"    python -m deploy.experiments.scale_out --template {args.template} "
        f"--agents {args.agents} --step {args.step} --out {args.out}\n"
        "(the rule is in deploy/experiments/scale_out.py's docstring); do not edit by hand.\n"
    )
    args.out.write_text(to_toml(scn, header))
    load_scenario(args.out)  # validated like any scenario
    print(f"wrote {args.out}: allowance_total_t = {scn.allowance_total_t}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
