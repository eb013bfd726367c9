"""Reading what the processes wrote: training metrics (progress line) and evaluation results.

The agents write their own metrics and per-day evaluation results into the run directory;
these functions only aggregate them for the operator (the launcher and ``lcdm report``).
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

from dso_service.results import read_results
from load_agent.eval_log import AgentEval, read_eval


def read_metrics(metrics_dir: Path) -> dict[str, list[dict[str, str]]]:
    """Rows of every agent's metrics CSV, keyed by agent id."""
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    for path in sorted(Path(metrics_dir).glob("*.csv")):
        with path.open(newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                rows[row["agent"]].append(row)
    return dict(rows)


def episode_totals(metrics_dir: Path, n_agents: int | None = None) -> list[dict[str, float]]:
    """Per episode completed by every agent (all ``n_agents``, or every agent with a metrics
    file when not given): team return, emission, allowance, violation."""
    rows = read_metrics(metrics_dir)
    if not rows:
        return []
    n_agents = n_agents or len(rows)
    by_episode: dict[int, list[dict[str, str]]] = defaultdict(list)
    for agent_rows in rows.values():
        for row in agent_rows:
            by_episode[int(row["episode"])].append(row)
    totals = []
    for episode in sorted(by_episode):
        ep_rows = by_episode[episode]
        if len({r["agent"] for r in ep_rows}) < n_agents:
            continue
        latest = {r["agent"]: r for r in ep_rows}.values()  # a restarted agent may repeat one
        ret = sum(float(r["return"]) for r in latest)
        cost = sum(float(r["cost"]) for r in latest)
        allowance = sum(float(r["allowance"]) for r in latest)
        totals.append(
            {
                "episode": episode,
                "return": ret,
                "emission_t": cost,
                "allowance_t": allowance,
                "violation": max(0.0, cost - allowance) / allowance,
            }
        )
    return totals


def progress_line(metrics_dir: Path, episodes: int, n_agents: int) -> str | None:
    """The live line: the last episode every agent has finished."""
    totals = episode_totals(metrics_dir, n_agents)
    if not totals:
        return None
    t = totals[-1]
    return (
        f"episode {t['episode'] + 1}/{episodes} | team return ${t['return']:.1f}/day | "
        f"emission {t['emission_t']:.3f} t/day (allowance {t['allowance_t']:.2f}) | "
        f"violation {100 * t['violation']:.1f}%"
    )


def summarize_eval(agent_eval_dir: Path, dso_results: Path) -> dict:
    """eval.json: per agent and in total, profit ($/day), emission (t/day), violation rate.

    Violation rate as the paper defines it: the excess over the allowance divided by the
    allowance (0 when under), averaged over the evaluated days. The total's violation is that
    of the team's summed emission against the summed allowance.
    """
    agents: dict[str, AgentEval] = {}
    for path in sorted(Path(agent_eval_dir).glob("*.json")):
        agents.update(read_eval(path))
    if not agents:
        raise ValueError(f"no agent evaluation results in {agent_eval_dir}")
    days = sorted({d for a in agents.values() for d in a.days}, key=int)
    out_agents = {}
    for agent_id, entry in sorted(agents.items(), key=lambda kv: kv[0]):
        per_day = [entry.days[d] for d in days]
        out_agents[agent_id] = {
            "profit_usd_per_day": float(np.mean([x.profit_usd for x in per_day])),
            "emission_t_per_day": float(np.mean([x.emission_t for x in per_day])),
            "allowance_t": entry.allowance_t,
            "violation_rate": float(np.mean([x.violation for x in per_day])),
        }
    allowance = sum(a.allowance_t for a in agents.values())
    team_em = [sum(a.days[d].emission_t for a in agents.values()) for d in days]
    v_min, v_max, shed = np.inf, -np.inf, 0.0
    for hour in read_results(Path(dso_results)):
        v_min = min(v_min, *hour.v_pu_min)
        v_max = max(v_max, *hour.v_pu_max)
        shed += sum(hour.shed_mw)
    return {
        "days": [int(d) for d in days],
        "agents": out_agents,
        "total": {
            "profit_usd_per_day": sum(a["profit_usd_per_day"] for a in out_agents.values()),
            "emission_t_per_day": float(np.mean(team_em)),
            "allowance_t": allowance,
            "violation_rate": float(
                np.mean([max(0.0, e - allowance) / allowance for e in team_em])
            ),
        },
        "network": {"v_pu_min": float(v_min), "v_pu_max": float(v_max), "shed_mwh": float(shed)},
    }


def eval_table(summary: dict) -> str:
    """The evaluation as a fixed-width text table."""
    header = ("agent", "profit $/day", "emission t/day", "allowance t", "violation")
    lines = [" ".join(f"{h:>{w}}" for h, w in zip(header, (8, 13, 15, 12, 10), strict=True))]
    rows = [*summary["agents"].items(), ("total", summary["total"])]
    for name, r in rows:
        lines.append(
            f"{name:>8} {r['profit_usd_per_day']:13.2f} {r['emission_t_per_day']:15.3f} "
            f"{r['allowance_t']:12.2f} {100 * r['violation_rate']:9.1f}%"
        )
    net = summary["network"]
    lines.append(
        f"voltage {net['v_pu_min']:.4f}..{net['v_pu_max']:.4f} pu, shed {net['shed_mwh']:.3f} MWh, "
        f"{len(summary['days'])} test days"
    )
    return "\n".join(lines)
