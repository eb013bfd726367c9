"""The paper's figures (Figs. 3-12) from run directories, as matplotlib PNGs.

Convergence (Figs. 3/4 on ieee33, 11/12 on ieee123) and consensus distance (Fig. 5) come from
the agents' training metrics, or (``validation_curves``) from the validation runs of ``lcdm
simulate --validate-every K``; the sample test day's wholesale price and grid intensity (Fig. 6)
and renewable output (Fig. 7) from the DSO's profiles; the per-bus load, DLMP, intensity
(Figs. 8, 9) and voltage (Fig. 10) from an evaluation's hourly trace (``DIR/eval/trace.json``)
when the evaluation wrote one.
"""

from __future__ import annotations

import json
import textwrap
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deploy.run.metrics import episode_totals, read_metrics  # noqa: E402

SAMPLE_DAY = 171
"""The sample test day of Figs. 6-10 (day 171 of the year, 21 June, held out)."""
SMOOTH = 5
"""Moving-average window (episodes) of the convergence curves (the paper's are smoothed)."""


def _smooth(x: np.ndarray) -> np.ndarray:
    if len(x) < SMOOTH:
        return x
    return np.convolve(x, np.ones(SMOOTH) / SMOOTH, mode="valid")


def _curves(run_dirs: Sequence[Path], key: str) -> np.ndarray | None:
    """[seeds, episodes] of ``key`` ("return" or "emission_t"), cut to the shortest run."""
    series = [np.array([t[key] for t in episode_totals(d / "metrics")]) for d in run_dirs]
    series = [s for s in series if len(s) > 1]
    if not series:
        return None
    n = min(len(s) for s in series)
    return np.stack([_smooth(s[:n]) for s in series])


def convergence(
    runs: dict[str, Sequence[Path]], allowance_t: float, out: Path, figs: tuple[str, str]
) -> list[Path]:
    """Team return and emission per training episode, mean and min-max band over seeds, the
    allowance drawn on the emission plot; ``figs`` names the two files."""
    written = []
    for key, ylabel, name in (
        ("return", "team return ($/day)", figs[0]),
        ("emission_t", "team emission (t/day)", figs[1]),
    ):
        fig, ax = plt.subplots(figsize=(7, 4))
        for algo, dirs in runs.items():
            y = _curves(dirs, key)
            if y is None:
                continue
            x = np.arange(y.shape[1]) + SMOOTH
            ax.plot(x, y.mean(0), label=f"{algo} ({len(dirs)} seed{'s' * (len(dirs) > 1)})")
            ax.fill_between(x, y.min(0), y.max(0), alpha=0.2)
        if key == "emission_t":
            ax.axhline(allowance_t, color="k", ls="--", label=f"allowance {allowance_t:g} t")
        ax.set_xlabel(f"training episode (moving average of {SMOOTH})")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        written.append(_save(fig, out / name))
    return written


def validation_curves(
    runs: dict[str, Sequence[Sequence[dict]]], allowance_t: float, out: Path
) -> list[Path]:
    """Figs. 3 and 4 from validation: team return and emission on the fixed validation days
    against the training episode, per method the mean over seeds and, with two or more, the
    95% t-interval of that mean; the allowance drawn. ``runs`` maps a method to the
    ``history`` of each of its ``lcdm simulate --validate-every K`` runs (their rows with a
    ``validation``), cut to the validations every seed has."""
    from scipy import stats

    written = []
    for key, ylabel, name in (
        ("return", "team return on the validation days ($/day)", "fig03_validation_reward.png"),
        ("emission", "team emission on the validation days (t/day)", "fig04_validation_cost.png"),
    ):
        fig, ax = plt.subplots(figsize=(7, 5.5))
        for algo, histories in runs.items():
            points = [[(r["episode"] + 1, r["validation"][key]) for r in h if r["validation"]]
                      for h in histories]  # fmt: skip
            n = min((len(p) for p in points), default=0)
            if n == 0:
                continue
            x = np.array([e for e, _ in points[0][:n]])
            y = np.array([[v for _, v in p[:n]] for p in points])
            label = textwrap.fill(f"{algo} ({len(y)} seed{'s' * (len(y) > 1)})", 70)
            ax.plot(x, y.mean(0), marker="o", ms=3, label=label)
            if len(y) > 1:
                half = stats.t.ppf(0.975, len(y) - 1) * y.std(0, ddof=1) / np.sqrt(len(y))
                ax.fill_between(x, y.mean(0) - half, y.mean(0) + half, alpha=0.2)
        if key == "emission":
            ax.axhline(allowance_t, color="k", ls="--", label=f"allowance {allowance_t:g} t")
        ax.set_xlabel("training episode")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15))
        ax.grid(alpha=0.3)
        written.append(_save(fig, out / name))
    return written


def consensus(run_dirs: Sequence[Path], out: Path) -> Path | None:
    """Fig. 5: distance between the agents' local value estimates after each consensus step."""
    fig, ax = plt.subplots(figsize=(7, 4))
    plotted = False
    for d in run_dirs:
        rows = read_metrics(d / "metrics")
        by_ep: dict[int, list[float]] = {}
        for agent_rows in rows.values():
            for r in agent_rows:
                if r.get("consensus_distance") not in (None, "", "nan"):
                    by_ep.setdefault(int(r["episode"]), []).append(float(r["consensus_distance"]))
        if by_ep:
            eps = sorted(by_ep)
            ax.plot(eps, [np.mean(by_ep[e]) for e in eps], label=d.name)
            plotted = True
    if not plotted:
        plt.close(fig)
        return None
    ax.set_yscale("log")
    ax.set_xlabel("training episode")
    ax.set_ylabel("critic distance to neighbourhood mean (L2)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig05_consensus.png")


def sample_day(network: str, day: int, out: Path) -> list[Path]:
    """Figs. 6 and 7: the day's wholesale price and grid intensity, and renewable output."""
    from dso_service.grid import load_grid
    from dso_service.profiles import load_profiles

    profiles, grid = load_profiles(), load_grid(network)
    hours = np.arange(24)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.step(hours, profiles.day("price_usd_per_mwh", day), where="post", color="C0")
    ax.set_xlabel("hour of day")
    ax.set_ylabel("wholesale price ($/MWh)", color="C0")
    ax2 = ax.twinx()
    ax2.step(hours, profiles.day("grid_ci_t_per_mwh", day), where="post", color="C3")
    ax2.set_ylabel("grid carbon intensity (t/MWh)", color="C3")
    ax.set_title(f"test day {day}")
    written = [_save(fig, out / "fig06_price_ci.png")]
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, (kind, cap) in enumerate(zip(grid.res_kind, grid.res_capacity_mw, strict=True)):
        bus = grid.bus_names[grid.res_bus[k]]
        ax.plot(hours, profiles.day(kind, day) * cap, marker="o", label=f"{kind} at bus {bus}")
    ax.set_xlabel("hour of day")
    ax.set_ylabel("available renewable output (MW)")
    ax.set_title(f"test day {day}")
    ax.legend()
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / "fig07_res.png"))
    return written


def eval_trace(eval_dir: Path, agent_ids: Sequence[str], day: int) -> dict | None:
    """The hourly trace of one evaluated day from an evaluation's files: per agent bus the
    adjustable and transferable load (the agents' books) and the DLMP and intensity, and every
    bus's voltage (the DSO's results); None when the evaluation kept no trace (or there was
    no evaluation: a run with --no-eval)."""
    from dso_service.results import read_results
    from load_agent.eval_log import read_eval

    if not (eval_dir / "dso_results.jsonl").exists():
        return None
    books: dict = {}
    for path in sorted((eval_dir / "agent_eval").glob("*.json")):
        books.update(read_eval(path))
    rows = [r for r in read_results(eval_dir / "dso_results.jsonl") if day in r.days]
    if not books or len(rows) == 0 or rows[0].v_pu is None:
        return None
    rows.sort(key=lambda r: r.t)
    hours = [r.days.index(day) for r in rows]
    trace = {
        "v_pu": np.array([r.v_pu[e] for r, e in zip(rows, hours, strict=True)], dtype=float),
        "agents": {},
    }
    for k, a in enumerate(agent_ids):
        d = books[a].days[str(day)]
        trace["agents"][a] = {
            "p_a_mw": np.array(d.p_a_mw),
            "p_tr_mw": np.array(d.p_tr_mw),
            "dlmp_usd_per_mwh": np.array(
                [r.dlmp_usd_per_mwh[e][k] for r, e in zip(rows, hours, strict=True)], dtype=float
            ),
            "ci_t_per_mwh": np.array(
                [r.ci_t_per_mwh[e][k] for r, e in zip(rows, hours, strict=True)], dtype=float
            ),
        }
    return trace


def trace_figures(
    trace: dict, day: int, v_limits_pu: tuple[float, float], bus_names: Sequence[str], out: Path
) -> list[Path]:
    """Figs. 8-10 from an evaluation trace: per agent bus the adjustable and transferable load
    with its DLMP (8) and its carbon intensity (9); every bus's voltage with the limits (10)."""
    agents = trace["agents"]
    hours = np.arange(trace["v_pu"].shape[0])
    written = []
    for fig_name, key, label in (
        ("fig08_load_dlmp.png", "dlmp_usd_per_mwh", "DLMP ($/MWh)"),
        ("fig09_load_ci.png", "ci_t_per_mwh", "carbon intensity (t/MWh)"),
    ):
        fig, axes = plt.subplots(len(agents), 1, figsize=(7, 1.8 * len(agents) + 1), sharex=True)
        axes = np.atleast_1d(axes)
        for ax, (a, r) in zip(axes, agents.items(), strict=True):
            ax.bar(hours, r["p_a_mw"], color="C2", label="adjustable")
            ax.bar(hours, r["p_tr_mw"], bottom=r["p_a_mw"], color="C1", label="transferable")
            ax.set_ylabel(f"bus {a}\nload (MW)", fontsize=8)
            ax2 = ax.twinx()
            ax2.plot(hours, r[key], color="k", marker=".", label=label)
            ax2.set_ylabel(label, fontsize=7)
        axes[0].legend(fontsize=7, loc="upper left")
        axes[-1].set_xlabel("hour of day")
        fig.suptitle(f"test day {day}: flexible load and {label}", fontsize=10)
        written.append(_save(fig, out / fig_name))
    v = trace["v_pu"]  # [T, n_bus]
    fig, ax = plt.subplots(figsize=(7, 4))
    for b in range(v.shape[1]):
        ax.plot(hours, v[:, b], color="C0", alpha=0.35, lw=0.8)
    worst = int(np.nanargmin(v.min(0)))
    ax.plot(hours, v[:, worst], color="C3", lw=1.5, label=f"bus {bus_names[worst]} (lowest)")
    for lim in v_limits_pu:
        ax.axhline(lim, color="k", ls="--", lw=1)
    ax.set_xlabel("hour of day")
    ax.set_ylabel("voltage (p.u.)")
    ax.set_title(
        f"test day {day}: every bus's voltage, limits [{v_limits_pu[0]}, {v_limits_pu[1]}] p.u."
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    written.append(_save(fig, out / "fig10_voltage.png"))
    return written


def day_figures(scenario: str, run_dir: Path, day: int, out: Path) -> list[Path]:
    """Figs. 6-7 of ``day`` and, when ``run_dir``'s evaluation kept a trace, Figs. 8-10."""
    from deploy.scenario.model import load_scenario
    from dso_service.grid import load_grid

    scn = load_scenario(scenario)
    grid = load_grid(scn.network)
    written = sample_day(scn.network, day, out)
    trace = eval_trace(run_dir / "eval", scn.agent_ids, day)
    if trace is not None:
        limits = (grid.v_min_pu, grid.v_max_pu)
        written += trace_figures(trace, day, limits, grid.bus_names, out)
    return written


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_figures(run_dir: Path, out: Path | None = None) -> list[Path]:
    """Everything one run directory can show (``lcdm report DIR``), into DIR/figures."""
    from deploy.scenario.model import load_scenario

    spec = json.loads((run_dir / "run.json").read_text())
    scn = load_scenario(spec["scenario"])
    out = out or run_dir / "figures"
    written = convergence(
        {spec["algo"]: [run_dir]},
        scn.allowance_total_t,
        out,
        ("convergence_reward.png", "convergence_cost.png"),
    )
    if (path := consensus([run_dir], out)) is not None:
        written.append(path)
    written += day_figures(spec["scenario"], run_dir, SAMPLE_DAY, out)
    return written


def reproduction_figures(
    scenario: str, tables: dict[str, list[str]], counts: dict[str, int], out: Path
) -> list[Path]:
    """The paper's figures from a reproduction directory (``counts``: seeds per method) into
    OUT/figures."""
    from deploy.scenario.model import load_scenario

    scn = load_scenario(scenario)
    figs = out / "figures"
    conv_names = {"III": ("fig03", "fig04"), "V": ("fig11", "fig12")}
    written: list[Path] = []
    for table, algos in tables.items():
        if table not in conv_names:
            continue
        runs = {
            a: [d for s in range(counts[a]) if ((d := out / f"{a}-s{s}") / "metrics").exists()]
            for a in algos
        }
        r, c = conv_names[table]
        written += convergence(
            {a: d for a, d in runs.items() if d},
            scn.allowance_total_t,
            figs,
            (f"{r}_reward.png", f"{c}_cost.png"),
        )
    cmacpo = [
        d for s in range(counts["cmacpo"]) if ((d := out / f"cmacpo-s{s}") / "metrics").exists()
    ]
    if (path := consensus(cmacpo, figs)) is not None:
        written.append(path)
    if cmacpo:
        written += day_figures(scenario, cmacpo[0], SAMPLE_DAY, figs)
    return written
