"""``lcdm bench scale``: how a training over the bus costs more as agents are added.

For each n of ``--agents`` a short cmacpo training runs over the real deployment on n of the
scenario's agents (``scale_out.subset``: spread evenly, their own loads and allowances, a ring
with chords over them). Read back from the processes' JSON-lines logs and the supervisor's
/proc samples, per n (medians over the episodes, and over the agents where each has one):

- episode wall time (DSO, EpisodeStart to the last Ready);
- hour round: from the DSO's Signal to the hour's last bid (DSO ``bids_s`` / T);
- DSO OPF time per episode (``opf_s``);
- agent update and consensus round (agent ``update_s``, ``consensus_s``);
- peak PSS: agent mean and max, DSO, router, the sum over every process;
- router CPU seconds per episode.

Printed as a table and written to OUT/scale.json and OUT/scale.png (vs n).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from pathlib import Path

from bus_schema.jsonlog import read_log
from deploy.experiments.scale_out import subset, to_toml
from deploy.run.layout import Phase
from deploy.run.phase import PhaseResult, run_phase
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario

COLUMNS = [
    ("agents", "agents", "{:d}"),
    ("episode_s", "episode s", "{:.1f}"),
    ("hour_round_s", "hour round s", "{:.3f}"),
    ("opf_s", "OPF s/ep", "{:.1f}"),
    ("update_s", "update s", "{:.2f}"),
    ("consensus_s", "consensus s", "{:.2f}"),
    ("agent_pss_mib", "agent PSS MiB", "{:.0f}"),
    ("dso_pss_mib", "DSO PSS MiB", "{:.0f}"),
    ("router_pss_mib", "router PSS MiB", "{:.0f}"),
    ("total_pss_mib", "sum PSS MiB", "{:.0f}"),
    ("router_cpu_s_per_episode", "router CPU s/ep", "{:.2f}"),
]


def _median_of(entries: list[dict], field: str) -> float:
    values = [e[field] for e in entries if field in e]
    return statistics.median(values) if values else float("nan")


def measure(run_dir: Path, result: PhaseResult, n_agents: int, horizon: int) -> dict:
    """One row of the table from a finished training phase's logs and /proc samples."""
    logs = run_dir / "logs"
    dso = [e for e in read_log(logs / "dso.jsonl") if e["event"] == "episode done"]
    agents = [
        e
        for path in sorted(logs.glob("agent-*.jsonl"))
        for e in read_log(path)
        if e["event"] == "episode done"
    ]
    mib = {name: (u.pss_peak_kib or 0) / 1024 for name, u in result.usage.items()}
    agent_mib = [v for name, v in mib.items() if name.startswith("agent-")]
    router_cpu = result.usage["router"].cpu_s if "router" in result.usage else None
    return {
        "agents": n_agents,
        "episodes": len(dso),
        "episode_s": _median_of(dso, "wall_s"),
        "hour_round_s": _median_of(dso, "bids_s") / horizon,
        "opf_s": _median_of(dso, "opf_s"),
        "update_s": _median_of(agents, "update_s"),
        "consensus_s": _median_of(agents, "consensus_s"),
        "consensus_max_s": max((e.get("consensus_s", 0.0) for e in agents), default=float("nan")),
        "agent_pss_mib": statistics.fmean(agent_mib),
        "agent_pss_max_mib": max(agent_mib),
        "dso_pss_mib": mib.get("dso", float("nan")),
        "router_pss_mib": mib.get("router", float("nan")),
        "total_pss_mib": sum(mib.values()),
        "router_cpu_s_per_episode": (router_cpu or float("nan")) / max(1, len(dso)),
    }


def table(rows: list[dict]) -> str:
    widths = [max(len(title), 8) for _, title, _ in COLUMNS]
    head = " ".join(t.rjust(w) for (_, t, _), w in zip(COLUMNS, widths, strict=True))
    lines = [head]
    for row in rows:
        lines.append(
            " ".join(
                fmt.format(row[key]).rjust(w)
                for (key, _, fmt), w in zip(COLUMNS, widths, strict=True)
            )
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Four panels against the number of agents: times per episode, per round, memory, CPU."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["agents"] for r in rows]
    fig, ax = plt.subplots(2, 2, figsize=(10, 7.5))
    for key, label in (("episode_s", "episode wall"), ("opf_s", "DSO OPF")):
        ax[0, 0].plot(n, [r[key] for r in rows], "o-", label=label)
    ax[0, 0].set_ylabel("s per episode")
    for key, label in (
        ("hour_round_s", "hour round (Signal to last bid)"),
        ("update_s", "agent update"),
        ("consensus_s", "consensus round"),
    ):
        ax[0, 1].plot(n, [r[key] for r in rows], "o-", label=label)
    ax[0, 1].set_ylabel("s")
    for key, label in (
        ("total_pss_mib", "sum over processes"),
        ("agent_pss_mib", "agent (mean)"),
        ("dso_pss_mib", "DSO"),
        ("router_pss_mib", "router"),
    ):
        ax[1, 0].plot(n, [r[key] / 1024 for r in rows], "o-", label=label)
    ax[1, 0].set_ylabel("peak PSS, GiB")
    ax[1, 1].plot(n, [r["router_cpu_s_per_episode"] for r in rows], "o-", label="router")
    ax[1, 1].set_ylabel("CPU s per episode")
    for a in ax.flat:
        a.set_xlabel("agents")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def bench_scale(
    scenario: str, counts: list[int], episodes: int, n_envs: int, out: Path, seed: int = 0
) -> int:
    scn = load_scenario(scenario)
    if bad := [n for n in counts if not 1 <= n <= len(scn.agents)]:
        raise ValueError(f"--agents: {bad} not between 1 and {len(scn.agents)} ({scenario})")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in counts:
        sub = subset(scn, n)
        with tempfile.TemporaryDirectory(prefix=f"lcdm-scale-{n}-") as tmp:
            run_dir = Path(tmp)
            path = run_dir / f"{sub.name}.toml"
            path.write_text(to_toml(sub, f"{n} agents of {scn.name} (lcdm bench scale)"))
            spec = RunSpec(
                scenario=str(path), algo="cmacpo", episodes=episodes, n_envs=n_envs,
                seed=seed, run=f"scale{n}",
            )  # fmt: skip
            print(f"bench scale: {n} agents, {episodes} episodes x {n_envs} days", file=sys.stderr)
            result = run_phase(spec, Phase(run_dir, "train"), episodes, n_envs)
            if not result.ok:
                print(f"bench scale: {n} agents failed: {result.exit_codes}", file=sys.stderr)
                return 1
            rows.append(measure(run_dir, result, n, sub.horizon))
        (out / "scale.json").write_text(json.dumps(rows, indent=1))
        print(table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    title = f"{scn.name}, cmacpo, {episodes} episodes x E = {n_envs}"
    plot(rows, out / "scale.png", title)
    print(title)
    print(table(rows))
    print(f"wrote {out / 'scale.json'} and {out / 'scale.png'}")
    return 0
