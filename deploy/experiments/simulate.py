"""``lcdm simulate``: train and evaluate learners in one process on the real physics of a
scenario, without the bus, for quick experiments.

The DSO side is ``deploy.experiments.market.RealMarket`` (dso_service.market's hour_inputs +
clear_hour: the SOCP OPF's DLMP and the carbon-flow intensity) on the packaged profile year; the
agents' side is the learners driven by load_agent.episode_loop, which calls them as
load_agent/process.py does (one learner per agent, or one for all with a centralised algorithm;
consensus (53) over the scenario's graph after every training episode). What ``lcdm up`` splits
over processes comes from the same functions here: the days and episode seeds
(dso_service.days.draw_episode, drawn with the run's seed as the DSO draws them), each agent's
meter data (AgentSpec.meter_mw) and the learners' settings and seeds
(``deploy.scenario.processes.learner_spec``), and the learners themselves, built-in or a plug-in
``module:Class``, by ``load_agent.learner_kind.make_learner`` as each agent process builds its
own. Evaluation (unless ``evaluate=False``): every held-out test day, deterministic actions, and
what the transferable loads' starts are worth there (``deploy.experiments.start_hours``,
against the best start hour of the training days' clearings). Validation (``validate_every``
K > 0): after every K-th training episode, the same deterministic run on the fixed validation
days of the training year (``split_days("validation")``, never test days; training may draw
them too), in that episode's metrics rows (``val_return``, ``val_cost``) and history row
(``validation``); it changes nothing of the training (deterministic actions draw nothing).
With ``tensorboard``, each training episode's metrics rows (as the
agent processes write them) and the OPF time go to TensorBoard under the launcher's process
names.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bus_schema.scalars import Scalars
from deploy.experiments.market import RealMarket
from deploy.experiments.start_hours import start_hours_report
from deploy.scenario.model import Scenario, load_scenario
from deploy.scenario.processes import learner_spec, neighbours, speakers
from dso_service.days import EpisodeDraw, draw_episode, eval_episodes, split_days
from dso_service.opf_paths import OPFPath
from load_agent.allowance import mean_excess, violation_rate
from load_agent.episode_loop import EpisodeLog, run_days
from load_agent.learner_interface import AgentLearner
from load_agent.learner_kind import learner_kind, make_learner
from load_agent.metrics_log import MetricsRow, metric_scalars, metrics_rows

LOGGER = logging.getLogger(__name__)
"""Where a failed TensorBoard write is a warning (there is no process log here)."""


Groups = list[tuple[AgentLearner, list[int]]]
"""Each learner with the agent columns it holds."""


def make_groups(
    scn: Scenario, n_res: int, algo: str, seed: int, overrides: Mapping[str, Any]
) -> Groups:
    """The learners of ``algo`` with the agent columns they hold, as the launcher splits them."""
    index = {a: k for k, a in enumerate(scn.agent_ids)}
    by_id = {a.agent_id: a for a in scn.agents}
    groups = []
    for k, ids in enumerate(speakers(scn.agent_ids, algo).values()):
        spec = learner_spec(algo, seed, k, overrides)
        loads = [by_id[a] for a in ids]
        learner = make_learner(spec, loads, len(scn.agents), n_res, scn.horizon)
        groups.append((learner, [index[a] for a in ids]))
    return groups


def episode_metrics(
    episode: int,
    scn: Scenario,
    algo: str,
    groups: Groups,
    log: EpisodeLog,
    validation: EpisodeLog | None = None,
) -> list[list[MetricsRow]]:
    """Each learner's metrics rows of a training episode, as its agent process would write
    them: a learner sharing its critic heard every graph neighbour (the consensus distance is
    the team's after the round), one that does not share has none (NaN); with ``validation``
    its loads' mean return and emission on the validation days (``val_return``, ``val_cost``,
    NaN otherwise)."""
    kind = learner_kind(algo)
    graph = neighbours(scn.agent_ids, scn.edges)
    out = []
    for (_, cols), diag in zip(groups, log.diagnostics, strict=True):
        loads = [scn.agents[c] for c in cols]
        heard = len(graph[loads[0].agent_id]) if kind.shares_critic else 0
        distance = log.consensus_distance if heard else math.nan
        ret, cost = log.returns[:, cols], log.costs[:, cols]
        rows = metrics_rows(episode, loads, ret, cost, diag, distance, heard, 0, kind.metric_names)
        if validation is not None:
            for row, c in zip(rows, cols, strict=True):
                row["val_return"] = float(validation.returns[:, c].mean())
                row["val_cost"] = float(validation.costs[:, c].mean())
        out.append(rows)
    return out


NO_EVALUATION = dict.fromkeys(
    [
        "eval_return",
        "eval_emission",
        "eval_violation_rate",
        "eval_mean_daily_excess",
        "eval_agent_emission",
        "eval_start_hours",
    ]
)
"""The result's evaluation fields of a run without evaluation (``--no-eval``)."""


def validate(scn: Scenario, market: RealMarket, groups: Groups) -> EpisodeLog:
    """The learners on the validation days, all at once, deterministic (no update)."""
    days = market.days(EpisodeDraw(split_days("validation"), 0))
    (log,) = run_days(groups, market, [days], scn.edges, train=False, deterministic=True)
    return log


def evaluation(
    scn: Scenario,
    market: RealMarket,
    groups: Groups,
    seed: int,
    n_envs: int | None,
    train_dlmp_usd_per_mwh: np.ndarray | None,
) -> dict[str, Any]:
    """The learners on every held-out test day (``n_envs`` per episode, default all at once),
    deterministic, as ``lcdm eval`` runs them: team return, emission, the paper's violation
    rate and the mean daily excess (``load_agent.allowance``), each agent's
    emission, and the start hours' report against the training days' DLMP [N, T, A] (None
    without training days) (the ``NO_EVALUATION`` keys)."""
    n_envs = n_envs or len(market.profiles.test_days)
    eval_rng = np.random.default_rng(seed)  # an evaluation phase's DSO starts afresh
    tests = [
        market.days(draw_episode("eval", n_envs, k, eval_rng)) for k in range(eval_episodes(n_envs))
    ]
    evals = run_days(groups, market, tests, scn.edges, train=False, deterministic=True)
    day_cost = np.concatenate([log.day_cost for log in evals])
    agent_cost = np.mean([log.agent_cost for log in evals], axis=0)
    n_test = len(market.profiles.test_days)  # the last episode may wrap around: cut it
    starts = None
    if train_dlmp_usd_per_mwh is not None:
        starts = start_hours_report(
            scn.agents,
            np.concatenate([log.dlmp_usd_per_mwh for log in evals])[:n_test],
            np.concatenate([log.p_tr_mw for log in evals])[:n_test],
            train_dlmp_usd_per_mwh,
        ).model_dump()
    return {
        "eval_return": float(np.mean([log.team_return for log in evals])),
        "eval_emission": float(day_cost.mean()),
        "eval_violation_rate": violation_rate(day_cost, scn.allowance_total_t),
        "eval_mean_daily_excess": mean_excess(day_cost, scn.allowance_total_t),
        "eval_agent_emission": agent_cost.round(4).tolist(),
        "eval_start_hours": starts,
    }


def due(episode: int, every: int) -> bool:
    """Whether validation runs after training episode ``episode`` (0-based): every K-th."""
    return every > 0 and (episode + 1) % every == 0


def validation_row(log: EpisodeLog, allowance_t: float) -> dict[str, float]:
    """The team's mean return ($/day) and emission (t/day) on the validation days, with the
    paper's violation rate (the excess of the mean over the allowance, relative to it)."""
    emission = float(log.day_cost.mean())
    return {
        "return": log.team_return,
        "emission": emission,
        "violation_rate": violation_rate(emission, allowance_t),
    }


def train_dlmp_of(dlmp: list[np.ndarray]) -> np.ndarray | None:
    """[N, T, A] the DLMP of every training day so far (None before the first)."""
    return np.concatenate(dlmp) if dlmp else None


def simulate(
    scenario: str,
    algo: str,
    episodes: int,
    n_envs: int,
    seed: int,
    overrides: Mapping[str, Any],
    eval_n_envs: int | None = None,
    progress: Callable[[dict[str, Any]], None] = lambda row: None,
    tensorboard: Path | None = None,
    opf: OPFPath = "fast",
    evaluate: bool = True,
    validate_every: int = 0,
) -> dict[str, Any]:
    """Train for ``episodes`` episodes of ``n_envs`` days, validating after every
    ``validate_every``-th (0: never), then (with ``evaluate``) evaluate on every test day
    (``eval_n_envs`` per episode, default all at once); returns {"result", "history"}, the
    result's ``eval_*`` None without evaluation.

    With ``tensorboard``, TensorBoard scalars of every training episode go to
    ``tensorboard/<process>``: each agent process's metrics rows (``history[k]["metrics"]``),
    and the DSO's OPF time, imputed hours (none here) and wall time. ``opf`` is the OPF path
    the market clears on (``dso_service.opf_choice``)."""
    torch.set_num_threads(1)
    scn = load_scenario(scenario)
    market = RealMarket(scn, opf)
    groups = make_groups(scn, market.n_res, algo, seed, overrides)
    processes = list(speakers(scn.agent_ids, algo))
    allowance = scn.allowance_total_t
    rng = np.random.default_rng(seed)
    history = []
    history_dlmp: list[np.ndarray] = []
    tic = time.perf_counter()
    with ExitStack() as stack:

        def scalars(process: str) -> Scalars:
            log_dir = None if tensorboard is None else tensorboard / process
            return stack.enter_context(Scalars(log_dir, LOGGER))

        agent_scalars = [scalars(p) for p in processes]
        dso_scalars = scalars("dso")
        for episode in range(episodes):
            started, opf_s = time.perf_counter(), market.opf_s
            days = market.days(draw_episode("train", n_envs, episode, rng))
            (log,) = run_days(groups, market, [days], scn.edges)
            history_dlmp.append(log.dlmp_usd_per_mwh)
            val = validate(scn, market, groups) if due(episode, validate_every) else None
            metrics = episode_metrics(episode, scn, algo, groups, log, val)
            for writer, rows in zip(agent_scalars, metrics, strict=True):
                writer.write(episode, metric_scalars(rows))
            dso = {
                "imputed_hours": 0,
                "opf_s": market.opf_s - opf_s,
                "wall_s": time.perf_counter() - started,
            }
            dso_scalars.write(episode, dso)
            row = {
                "episode": episode,
                "team_return": log.team_return,
                "team_emission": float(log.day_cost.mean()),
                "violation_rate": violation_rate(log.day_cost, allowance),
                "mean_daily_excess": mean_excess(log.day_cost, allowance),
                "cases": [d.get("cpo_case", math.nan) for d in log.diagnostics],
                "accepted": [d.get("accepted_fraction", math.nan) for d in log.diagnostics],
                "c": [d.get("c", math.nan) for d in log.diagnostics],
                "agent_emission": log.agent_cost.tolist(),
                "validation": None if val is None else validation_row(val, allowance),
                "metrics": [r for rows in metrics for r in rows],
                "dso": dso,
                "seconds": time.perf_counter() - tic,
            }
            history.append(row)
            progress(row)
    last = history[-20:]
    result = {
        "scenario": scenario,
        "algo": algo,
        "seed": seed,
        "n_envs": n_envs,
        "episodes": episodes,
        "overrides": dict(overrides),
        "last20_return": float(np.mean([r["team_return"] for r in last])) if last else None,
        "last20_emission": float(np.mean([r["team_emission"] for r in last])) if last else None,
        **(
            evaluation(scn, market, groups, seed, eval_n_envs, train_dlmp_of(history_dlmp))
            if evaluate
            else NO_EVALUATION
        ),
        "allowance": [a.allowance_t for a in scn.agents],
        "seconds": time.perf_counter() - tic,
    }
    return {"result": result, "history": history}
