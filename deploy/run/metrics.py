"""Reading what the processes wrote: training metrics (progress line) and evaluation results.

The agents write their own metrics and per-day evaluation results into the run directory;
these functions only aggregate them for the operator (the launcher and ``lcdm report``).
"""

from __future__ import annotations

import csv
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dso_service.results import read_results
from load_agent.allowance import days_over, mean_excess, violation_rate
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
                "violation": violation_rate(cost, allowance),
            }
        )
    return totals


def training_safety(metrics_dir: Path) -> dict[str, float] | None:
    """Safety over a whole training, as safe-RL benchmarks report it (cost rate): the share
    of training agent-days over the agent's allowance, their mean relative excess, and the
    paper's violation rate of the team's mean emission over all episodes; None without
    training metrics or with metrics written before the per-day columns (``days_over``)."""
    rows = read_metrics(metrics_dir)
    latest = {(a, r["episode"]): r for a, agent_rows in rows.items() for r in agent_rows}
    if not latest or any("days_over" not in r for r in latest.values()):
        return None
    totals = episode_totals(metrics_dir)
    emission = float(np.mean([t["emission_t"] for t in totals]))
    allowance = totals[0]["allowance_t"]
    return {
        "agent_days_over": float(np.mean([float(r["days_over"]) for r in latest.values()])),
        "mean_excess": float(np.mean([float(r["mean_daily_excess"]) for r in latest.values()])),
        "violation_rate": violation_rate(emission, allowance),
    }


def progress_line(metrics_dir: Path, episodes: int, n_agents: int) -> str | None:
    """The live line: the last episode every agent has finished."""
    totals = episode_totals(metrics_dir, n_agents)
    if not totals:
        return None
    t = totals[-1]
    return (
        f"episode {t['episode'] + 1}/{episodes} | team return ${t['return']:.1f}/day | "
        f"emission {t['emission_t']:.3f} t/day (allowance {t['allowance_t']:.2f}) | "
        f"violation (paper) {100 * t['violation']:.1f}%"
    )


SHED_MW = 1e-6
"""Shed load below this (MW, per day and hour) is the solver's zero, not a shed hour."""


def _rates(daily_t: list[float], allowance_t: float) -> dict[str, float]:
    """Both ways to count going over an allowance, each named by its definition: the paper's
    violation rate (the excess of the mean emission over the allowance, relative to it) and
    the mean over days of each day's relative excess (a day under cannot offset a day over)."""
    return {
        "emission_t_per_day": float(np.mean(daily_t)),
        "violation_rate": violation_rate(daily_t, allowance_t),
        "mean_daily_excess": mean_excess(daily_t, allowance_t),
        "days_over": days_over(daily_t, allowance_t),
    }


def summarize_eval(agent_eval: Path | Sequence[Path], dso_results: Path) -> dict:
    """eval.json: per agent and in total, profit ($/day), emission (t/day), the paper's
    violation rate and the mean daily excess (``_rates``), the share of days over; the
    network's voltage range and the load the OPF shed, with the hours it shed in. The agents'
    results are every ``*.json`` of the directory ``agent_eval``, or the files it lists (a
    sites bundle's: one in each agent's folder)."""
    paths = sorted(Path(agent_eval).glob("*.json")) if isinstance(agent_eval, Path) else agent_eval
    agents: dict[str, AgentEval] = {}
    for path in paths:
        agents.update(read_eval(path))
    if not agents:
        raise ValueError(f"no agent evaluation results in {agent_eval}")
    days = sorted({d for a in agents.values() for d in a.days}, key=int)
    out_agents = {}
    for agent_id, entry in sorted(agents.items(), key=lambda kv: kv[0]):
        per_day = [entry.days[d] for d in days]
        out_agents[agent_id] = {
            "profit_usd_per_day": float(np.mean([x.profit_usd for x in per_day])),
            "allowance_t": entry.allowance_t,
            **_rates([x.emission_t for x in per_day], entry.allowance_t),
        }
    allowance = sum(a.allowance_t for a in agents.values())
    team_em = [sum(a.days[d].emission_t for a in agents.values()) for d in days]
    v_min, v_max, shed = np.inf, -np.inf, 0.0
    shed_by_hour: dict[int, float] = defaultdict(float)
    for hour in read_results(Path(dso_results)):
        v_min = min(v_min, *hour.v_pu_min)
        v_max = max(v_max, *hour.v_pu_max)
        shed += sum(hour.shed_mw)
        for mw in hour.shed_mw:
            if mw > SHED_MW:
                shed_by_hour[hour.t] += mw
    return {
        "days": [int(d) for d in days],
        "agents": out_agents,
        "total": {
            "profit_usd_per_day": sum(a["profit_usd_per_day"] for a in out_agents.values()),
            "allowance_t": allowance,
            **_rates(team_em, allowance),
        },
        "network": {
            "v_pu_min": float(v_min),
            "v_pu_max": float(v_max),
            "shed_mwh": float(shed),
            "shed_mwh_by_hour": {str(t): mwh for t, mwh in sorted(shed_by_hour.items())},
        },
    }


def eval_table(summary: dict) -> str:
    """The evaluation as a fixed-width text table, each violation column named by its
    definition, and the load shed with its hours."""
    header = (
        "agent", "profit $/day", "emission t/day", "allowance t",
        "violation (paper)", "mean daily excess", "days over",
    )  # fmt: skip
    widths = (8, 13, 15, 12, 18, 18, 10)
    if "mean_daily_excess" not in summary["total"]:
        raise ValueError(
            "eval.json: written before its violation columns were named by their definition "
            "(its violation_rate was the mean daily excess): run `lcdm eval --run-dir DIR` again"
        )
    lines = [" ".join(f"{h:>{w}}" for h, w in zip(header, widths, strict=True))]
    rows = [*summary["agents"].items(), ("total", summary["total"])]
    for name, r in rows:
        lines.append(
            f"{name:>8} {r['profit_usd_per_day']:13.2f} {r['emission_t_per_day']:15.3f} "
            f"{r['allowance_t']:12.2f} {100 * r['violation_rate']:17.1f}% "
            f"{100 * r['mean_daily_excess']:17.1f}% {100 * r['days_over']:9.0f}%"
        )
    lines.append(
        "violation (paper): the mean daily emission's excess over the allowance, relative to "
        "it; mean daily excess: each day's relative excess, averaged over the days"
    )
    net = summary["network"]
    by_hour = net.get("shed_mwh_by_hour", {})
    where = ", ".join(f"{t} h {mwh:.3f}" for t, mwh in by_hour.items()) or "no hour"
    lines.append(
        f"voltage {net['v_pu_min']:.4f}..{net['v_pu_max']:.4f} pu, "
        f"{len(summary['days'])} test days; the OPF shed {net['shed_mwh']:.3f} MWh "
        f"(MWh by hour of day: {where})"
    )
    return "\n".join(lines)
