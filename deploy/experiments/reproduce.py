"""``lcdm reproduce``: the paper's case studies (Tables III-V) over the real deployment.

Every experiment (algorithm x seed; ``--seeds`` seeds of the methods compared with cmacpo for
a claim of the paper, ``--seeds-others`` of the rest, run seed-major) is one ``lcdm up`` in
its own run directory ``OUT/<algo>-s<seed>`` (a child process running the same code path:
router, DSO and agent processes on the bus, training, then the deterministic evaluation on
every held-out day), up to ``--jobs`` of them at once (``deploy.run.batch``). A run
directory with an ``eval.json`` is finished and kept; any other is resumed by ``lcdm up``
from its checkpoints. Then ``OUT/oracle.json`` holds the in-process Case I and
perfect-foresight references (deploy.experiments.oracle) on the same test days, and
``OUT/tables.md`` / ``OUT/tables.csv`` / ``OUT/comparisons.csv`` (intervals over seeds and
cmacpo against each method: deploy.experiments.statistics) and ``OUT/figures/`` are written
from what the runs left on disk.
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from bus_schema.files import atomic_write_text
from deploy.experiments import statistics as st
from deploy.run.batch import Batch, fmt_s
from load_agent.allowance import days_over, mean_excess, violation_rate

TABLES: dict[str, dict[str, list[str]]] = {
    "ieee33": {
        "III": ["cmacpo", "macpo", "cpo", "ppo-penalty", "ppo-lag"],
        "IV": ["cmacpo", "case1", "case2"],
    },
    "ieee123": {"V": ["cmacpo", "macpo", "cpo", "ppo-penalty"]},
}
"""The paper's tables per scenario and the methods in each (ppo-lag is our addition)."""

PAPER: dict[str, dict[str, tuple[float, float, float]]] = {
    "III": {
        "cmacpo": (839.3, 0.0, 4.20),
        "macpo": (804.1, 0.0, 4.07),
        "cpo": (870.9, 24.9, 5.21),
        "ppo-penalty": (752.5, 21.1, 4.40),
    },
    "IV": {
        "cmacpo": (839.3, 0.0, 4.196),
        "case1": (596.5, 42.14, 6.041),
        "case2": (973.5, 9.06, 4.635),
    },
    "V": {
        "cmacpo": (1542.0, 0.0, 10.47),
        "macpo": (1509.3, 0.0, 10.21),
        "cpo": (1419.0, 0.0, 9.22),
        "ppo-penalty": (1031.1, 0.86, 12.85),
    },
}
"""The paper's (reward $, violation rate %, emission t) per table and method."""

COMPARED: dict[str, tuple[str, ...]] = {
    "ieee33": ("cmacpo", "macpo", "cpo", "case2"),
    "ieee123": ("cmacpo", "macpo", "cpo", "ppo-penalty"),
}
"""The methods whose comparison with cmacpo decides a claim of the paper: they get ``--seeds``
seeds, every other method ``--seeds-others``."""


def methods(scenario: str) -> list[str]:
    """Every method the scenario's tables need, each once, in table order."""
    if scenario not in TABLES:
        raise ValueError(f"--scenario: {scenario!r} has no paper tables; choose {list(TABLES)}")
    seen: list[str] = []
    for algos in TABLES[scenario].values():
        seen.extend(a for a in algos if a not in seen)
    return seen


def run_dir_of(out: Path, algo: str, seed: int) -> Path:
    return out / f"{algo}-s{seed}"


def seed_counts(scenario: str, seeds: int, seeds_others: int | None = None) -> dict[str, int]:
    """Seeds per method: ``seeds`` for the scenario's ``COMPARED`` methods, ``seeds_others``
    (default ``seeds``) for the rest."""
    others = seeds if seeds_others is None else seeds_others
    return {a: seeds if a in COMPARED[scenario] else others for a in methods(scenario)}


def plan_of(counts: dict[str, int]) -> list[tuple[str, int]]:
    """Seed-major order (seed 0 of every method, then seed 1, ...): a batch cut short leaves
    every method with about as many seeds as the others."""
    return [(a, s) for s in range(max(counts.values())) for a, n in counts.items() if s < n]


def run_experiments(
    scenario: str,
    counts: dict[str, int],
    episodes: int,
    n_envs: int,
    out: Path,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
    eval_n_envs: int = 0,
    jobs: int = 1,
) -> None:
    """Train and evaluate every (method, seed) of ``counts`` (seeds per method) not finished
    yet, seed-major, one ``lcdm up`` each and up to ``jobs`` at a time, with a progress line
    per episode: experiment k of n, episode, elapsed, estimate left (over all running and
    waiting experiments)."""
    plan = plan_of(counts)
    work = {(a, s): 0 if a == "case1" else episodes for a, s in plan}
    todo: list[tuple[int, str, int]] = []
    for k, (algo, seed) in enumerate(plan, 1):
        if (run_dir_of(out, algo, seed) / "eval.json").exists():
            log(f"[{k}/{len(plan)} {algo} seed {seed}] finished earlier, kept")
        else:
            todo.append((k, algo, seed))
    # an evaluation counts as one episode
    batch = Batch(jobs, sum(work[(a, s)] + 1 for _, a, s in todo), log)

    def run_one(k: int, algo: str, seed: int) -> None:
        head = f"[{k}/{len(plan)} {algo} seed {seed}]"
        args = [
            "--scenario", scenario, "--algo", algo, "--episodes", str(work[(algo, seed)]),
            "--envs", str(n_envs), "--seed", str(seed), "--eval-envs", str(eval_n_envs),
        ]  # fmt: skip
        run_dir = run_dir_of(out, algo, seed)
        wall = batch.up(args, run_dir, head, (algo, seed))
        if wall.rc != 0:
            raise RuntimeError(f"{head} lcdm up exited {wall.rc}; see {run_dir / 'up.log'}")
        batch.report(head, f"done in {fmt_s(wall.wall_s)}", (algo, seed), work[(algo, seed)] + 1)

    batch.run(todo, run_one)


# ----------------------------------------------------------------------------- metrics


def day_matrix(agent_eval_dir: Path) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    """(days, profit [D, A] $, emission [D, A] t, allowance [A] t) of one evaluation."""
    agents: dict[str, dict] = {}
    for path in sorted(Path(agent_eval_dir).glob("*.json")):
        agents.update(json.loads(path.read_text()))
    if not agents:
        raise ValueError(f"no agent evaluation results in {agent_eval_dir}")
    ids = sorted(agents, key=lambda a: int(a) if a.isdigit() else a)
    days = sorted({int(d) for a in agents.values() for d in a["days"]})
    profit = np.array([[agents[a]["days"][str(d)]["profit_usd"] for a in ids] for d in days])
    emission = np.array([[agents[a]["days"][str(d)]["emission_t"] for a in ids] for d in days])
    return days, profit, emission, np.array([agents[a]["allowance_t"] for a in ids])


def metrics(profit: np.ndarray, emission: np.ndarray, allowance: np.ndarray) -> dict[str, float]:
    """Table metrics of [D, A] agent-days: profit and emission per day (team), the paper's
    violation rate (mean daily team emission over the total allowance, relative to it), the
    share of agent-days over their own allowance and their mean relative excess."""
    team = emission.sum(1)
    return {
        "profit_usd_per_day": float(profit.sum(1).mean()),
        "emission_t_per_day": float(team.mean()),
        "violation_rate": violation_rate(team, float(allowance.sum())),
        "agent_days_over": days_over(emission, allowance),
        "mean_excess": mean_excess(emission, allowance),
    }


def reference_names(scenario: str) -> list[str]:
    """Case I and the oracle always; the oracle without allowance where a table has Case II."""
    names = ["case1 (in-process)", "oracle"]
    if any("case2" in algos for algos in TABLES[scenario].values()):
        names.append("oracle, no allowance")
    return names


def references(scenario: str, days: Sequence[int], out: Path) -> dict[str, dict]:
    """Case I and the perfect-foresight oracle on ``days``, with it the oracle without the
    allowance (Case II's ceiling) where a table has Case II; in-process, cached in OUT."""
    path = out / "oracle.json"
    names = reference_names(scenario)
    if path.exists():
        cached = json.loads(path.read_text())
        if cached["days"] == list(days) and all(k in cached for k in names):
            return cached
    from deploy.experiments import oracle
    from deploy.scenario.model import load_scenario

    clearing = oracle.Clearing(load_scenario(scenario))
    allowance = np.array([a.allowance_t for a in clearing.scn.agents])
    result: dict = {"days": list(days)}
    tic = time.monotonic()
    base = oracle.case1(clearing, days)
    make = {
        "case1 (in-process)": lambda: base,
        "oracle": lambda: oracle.oracle(clearing, days, case1_trace=base.trace),
        "oracle, no allowance": lambda: oracle.oracle(
            clearing, days, constrained=False, case1_trace=base.trace
        ),
    }
    for name in names:
        o = make[name]()
        result[name] = metrics(o.profit_usd, o.emission_t, allowance) | {
            "rounds": o.rounds,
            "converged": o.converged,
        }
    result["seconds"] = time.monotonic() - tic
    atomic_write_text(path, json.dumps(result, indent=1))
    return result


def days_to_95(totals: list[dict[str, float]], n_envs: int, window: int = 10) -> int | None:
    """Days of experience until the smoothed team return first covers 95% of the way from its
    first to its final (last ``window`` episodes) value."""
    if len(totals) < 2 * window:
        return None
    ret = np.array([t["return"] for t in totals])
    smooth = np.convolve(ret, np.ones(window) / window, mode="valid")
    first, final = smooth[0], ret[-window:].mean()
    reached = np.flatnonzero((smooth - first) * np.sign(final - first) >= 0.95 * abs(final - first))
    return None if reached.size == 0 else int((reached[0] + window) * n_envs)


def run_summary(run_dir: Path) -> dict:
    """One finished run's test-day metrics, its team profit per test day, its safety during
    training (``train_*``; None before the metrics had per-day columns), wall time and days
    of experience."""
    from deploy.run.metrics import episode_totals, training_safety

    spec = json.loads((run_dir / "run.json").read_text())
    days, profit, emission, allowance = day_matrix(run_dir / "eval" / "agent_eval")
    wall = run_dir / "wall.json"
    totals = episode_totals(run_dir / "metrics")
    train = training_safety(run_dir / "metrics") or {}
    return metrics(profit, emission, allowance) | {
        **{f"train_{c}": train.get(c) for c in TRAIN_COLUMNS},
        "days": days,
        "team_profit_by_day": profit.sum(1).tolist(),
        "wall_s": json.loads(wall.read_text())["wall_s"] if wall.exists() else None,
        "days_of_experience": spec["episodes"] * spec["n_envs"],
        "days_to_95": days_to_95(totals, spec["n_envs"]),
    }


COLUMNS = (
    "profit_usd_per_day",
    "violation_rate",
    "agent_days_over",
    "mean_excess",
    "emission_t_per_day",
)
"""The test-day metrics of a run (``metrics``), each as mean [95% CI] over the seeds."""
TRAIN_COLUMNS = ("agent_days_over", "mean_excess", "violation_rate")
"""Safety over the whole training (``deploy.run.metrics.training_safety``), as ``train_*``."""
ALL_COLUMNS = (*COLUMNS, *(f"train_{c}" for c in TRAIN_COLUMNS))
CSV_HEADER = (
    "table",
    "method",
    "seeds",
    *[f"{c}_{s}" for c in ALL_COLUMNS for s in ("mean", "low", "high")],
    *[f"profit_usd_per_day_iqm{s}" for s in ("", "_low", "_high")],
    "oracle_gain_share",
    "wall_s",
    "days_of_experience",
    "days_to_95",
    "paper_reward_usd",
    "paper_violation_pct",
    "paper_emission_t",
)
MD_HEADER = (
    "| method | seeds | profit $/day | profit IQM $/day | violation (paper) | agent-days over | "
    "mean excess | emission t/day | oracle gain share | wall time | days of experience "
    "(to 95%) | paper: reward, violation, emission |\n" + "|---" * 12 + "|"
)
SAFETY_HEADER = (
    "| method | seeds | training: agent-days over | training: mean excess | training: "
    "violation (paper) | test: agent-days over | test: mean excess | test: violation (paper) "
    "|\n" + "|---" * 8 + "|"
)
COMPARISON_HEADER = (
    "| method | seeds (cmacpo, method, paired) | P(cmacpo > method) | paired difference "
    "cmacpo - method $/day | verdict |\n" + "|---" * 5 + "|"
)
COMPARISON_CSV_HEADER = (
    "method", "seeds_cmacpo", "seeds_method", "seeds_paired",
    "p_improvement", "p_improvement_low", "p_improvement_high",
    "difference_usd_per_day", "difference_low", "difference_high", "verdict",
)  # fmt: skip


def _estimates(rs: Sequence[dict]) -> dict[str, st.Estimate | None]:
    """Mean [95% CI] over the runs of every column they have (None where none has it), and the
    profit's interquartile mean as ``profit_iqm``."""
    est: dict[str, st.Estimate | None] = {}
    for c in ALL_COLUMNS:
        x = np.array([r[c] for r in rs if r.get(c) is not None])
        est[c] = st.mean(x) if x.size else None
    est["profit_iqm"] = st.iqm(np.array([r["profit_usd_per_day"] for r in rs]))
    return est


def _cell(e: st.Estimate | None, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
    return "-" if e is None else e.cell(scale, digits) + unit


def _csv_values(e: st.Estimate | None) -> list[str]:
    """value, low, high as CSV fields (empty where not computed)."""
    xs = (np.nan,) * 3 if e is None else (e.value, e.low, e.high)
    return [f"{x:.6g}" if np.isfinite(x) else "" for x in xs]


def _row(table: str, name: str, rs: list[dict], base: float, best: float) -> tuple[str, list]:
    """One method's Markdown and CSV row from its runs' summaries (one per seed)."""
    est = _estimates(rs)
    share = (np.mean([r["profit_usd_per_day"] for r in rs]) - base) / (best - base)
    wall = [r["wall_s"] for r in rs if r.get("wall_s")]
    exp = rs[0].get("days_of_experience")
    t95 = [r["days_to_95"] for r in rs if r.get("days_to_95")]
    paper = PAPER.get(table, {}).get(name)
    md = (
        f"| {name} | {len(rs)} | {_cell(est['profit_usd_per_day'])} | "
        f"{_cell(est['profit_iqm'])} | "
        f"{_cell(est['violation_rate'], 100, unit='%')} | "
        f"{_cell(est['agent_days_over'], 100, unit='%')} | "
        f"{_cell(est['mean_excess'], 100, unit='%')} | "
        f"{_cell(est['emission_t_per_day'], digits=3)} | "
        f"{100 * share:.0f}% | {fmt_s(np.mean(wall)) if wall else '-'} | "
        f"{'-' if exp is None else exp} ({int(np.mean(t95)) if t95 else '-'}) | "
        + (f"${paper[0]:.1f}, {paper[1]:.2f}%, {paper[2]:.3f} t |" if paper else "- |")
    )
    row = [
        table,
        name,
        len(rs),
        *[v for c in ALL_COLUMNS for v in _csv_values(est[c])],
        *_csv_values(est["profit_iqm"]),
        f"{share:.4f}",
        f"{np.mean(wall):.0f}" if wall else "",
        "" if exp is None else exp,
        int(np.mean(t95)) if t95 else "",
        *(paper or ("", "", "")),
    ]
    return md, row


def _safety_row(name: str, rs: list[dict]) -> str:
    """Safety during training beside the same on the test days, mean [95% CI] over seeds."""
    est = _estimates(rs)
    cells = [
        _cell(est[c], 100, unit="%")
        for c in (*(f"train_{c}" for c in TRAIN_COLUMNS), *TRAIN_COLUMNS)
    ]
    return f"| {name} | {len(rs)} | " + " | ".join(cells) + " |"


def comparison(
    ours: dict[int, dict], theirs: dict[int, dict]
) -> tuple[st.Estimate, st.Estimate, int, st.Verdict]:
    """cmacpo (``ours``, runs by seed) against another method: the probability that a seed of
    cmacpo has the higher test-day profit, the paired difference of the team profit over the
    same test days of the seeds both ran, the number of those seeds and the verdict."""
    profit = [np.array([r["profit_usd_per_day"] for r in x.values()]) for x in (ours, theirs)]
    p = st.probability_of_improvement(*profit)
    both = sorted(set(ours) & set(theirs))
    for s in both:
        if ours[s]["days"] != theirs[s]["days"]:
            raise ValueError(f"seed {s}: the two methods were evaluated on different test days")
    x, y = (np.array([x[s]["team_profit_by_day"] for s in both]) for x in (ours, theirs))
    d = st.paired_difference(x, y)
    return p, d, len(both), st.verdict(p, d)


def tables(scenario: str, counts: dict[str, int], out: Path) -> tuple[str, str, str]:
    """(Markdown, CSV, comparisons CSV) of the scenario's tables over the seeds (``counts``
    per method) that finished: every column's mean [95% CI], the profit's IQM, safety during
    training beside the test days', and cmacpo against each other method."""
    finished = {
        algo: {s: d for s in range(n) if ((d := run_dir_of(out, algo, s)) / "eval.json").exists()}
        for algo, n in counts.items()
    }
    by_seed = {
        algo: {s: run_summary(d) for s, d in dirs.items()} for algo, dirs in finished.items()
    }
    runs = {algo: list(rs.values()) for algo, rs in by_seed.items()}
    any_run = next((d for dirs in finished.values() for d in dirs.values()), None)
    if any_run is None:
        raise ValueError(f"--out {out}: no finished run")
    days, *_ = day_matrix(any_run / "eval" / "agent_eval")
    refs = references(scenario, days, out)
    base = refs["case1 (in-process)"]["profit_usd_per_day"]
    best = refs["oracle"]["profit_usd_per_day"]
    md = [
        f"Scenario {scenario}, {len(days)} held-out days; per method the mean over seeds (each "
        "seed's test days averaged first) with its 95% bootstrap interval in brackets."
    ]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(CSV_HEADER)
    for table, algos in TABLES[scenario].items():
        md += [f"\n### Table {table}\n", MD_HEADER]
        extra = [("oracle", [refs["oracle"]])]
        if "case2" in algos:
            extra.append(("oracle, no allowance", [refs["oracle, no allowance"]]))
        for name, rs in [(a, runs[a]) for a in algos] + extra:
            if not rs:
                md.append(f"| {name} | 0 | not run |" + " |" * 9)
                continue
            line, row = _row(table, name, rs, base, best)
            md.append(line)
            writer.writerow(row)
    md += ["\n### Safety during training and on the test days\n", SAFETY_HEADER]
    md += [_safety_row(a, rs) for a, rs in runs.items() if rs]
    md += ["\n### cmacpo against each method\n", COMPARISON_HEADER]
    cmp_buf = io.StringIO()
    cmp_writer = csv.writer(cmp_buf)
    cmp_writer.writerow(COMPARISON_CSV_HEADER)
    for algo in [a for a in runs if a != "cmacpo" and runs[a] and runs["cmacpo"]]:
        p, d, paired, word = comparison(by_seed["cmacpo"], by_seed[algo])
        n = (len(runs["cmacpo"]), len(runs[algo]))
        md.append(
            f"| {algo} | {n[0]}, {n[1]}, {paired} | {p.cell(digits=2)} | {d.cell()} | {word} |"
        )
        cmp_writer.writerow([algo, *n, paired, *_csv_values(p), *_csv_values(d), word])
    md.append(
        "\nIntervals: 95% percentile bootstrap over seeds (10000 resamples, stratified by "
        "method; deploy.experiments.statistics); none with one seed. IQM: the interquartile "
        "mean over seeds. Violation (paper): the excess of the mean daily team emission over "
        "the total allowance, relative to it. Agent-days over: share of agent-days above the "
        "agent's own allowance; mean excess: their relative excess averaged over all "
        "agent-days; training: the same over every day of every training episode (cost "
        "rate). Oracle gain share: (mean profit - Case I) / (oracle - Case I), with Case I "
        f"{base:.1f} and the oracle {best:.1f} $/day computed in-process "
        "(deploy.experiments.oracle) on the same days; the oracle without allowance is Case "
        "II's ceiling. Wall time: training and evaluation of one run over the bus. Days to "
        "95%: days of experience until the smoothed team return covered 95% of its rise. "
        "cmacpo against each method, on the test-day team profit: P(cmacpo > method) is the "
        "probability that a seed of cmacpo earns more than a seed of the method (ties half); "
        "the paired difference pairs the same seed and test day. Verdict: better or worse "
        "when both intervals exclude no difference (0.5, 0) on the same side, otherwise not "
        "resolved."
    )
    return "\n".join(md) + "\n", buf.getvalue(), cmp_buf.getvalue()


def reproduce(
    scenario: str,
    counts: dict[str, int],
    episodes: int,
    n_envs: int,
    out: Path,
    eval_n_envs: int = 0,
    jobs: int = 1,
) -> str:
    """Run what is missing (``counts``: seeds per method), then write OUT/tables.md,
    OUT/tables.csv, OUT/comparisons.csv and OUT/figures/."""
    from deploy.experiments.figures import reproduction_figures

    out.mkdir(parents=True, exist_ok=True)
    run_experiments(scenario, counts, episodes, n_envs, out, eval_n_envs=eval_n_envs, jobs=jobs)
    md, table_csv, comparisons_csv = tables(scenario, counts, out)
    atomic_write_text(out / "tables.md", md)
    atomic_write_text(out / "tables.csv", table_csv)
    atomic_write_text(out / "comparisons.csv", comparisons_csv)
    for path in reproduction_figures(scenario, TABLES[scenario], counts, out):
        print(f"wrote {path}", file=sys.stderr)
    return md
