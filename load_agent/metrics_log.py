"""The agent's training metrics: one row per load and training episode.

The rows go to a CSV file (columns ``METRIC_FIELDS``, then the learner's own ``metric_names``;
``deploy.metrics`` reads it for the progress line and ``lcdm report``) and, with
``--tensorboard``, as the same values to TensorBoard (``metric_scalars``). Values the algorithm
does not compute are NaN (empty ``cpo_case``). ``val_return`` / ``val_cost`` are the load's
mean return and emission on the validation days after the episode, where it was validated
(``lcdm simulate --validate-every K``; NaN elsewhere, and in every row of a bus run).
``days_over`` / ``mean_daily_excess`` count the episode's E days one by one (the share over
the load's allowance, and each day's relative excess averaged): a training's safety as
safe-RL benchmarks report it (``deploy.experiments.reproduce``), which the E-day mean ``cost``
cannot give.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from load_agent.allowance import days_over, mean_excess
from load_agent.loads import LoadParams

METRIC_FIELDS = [
    "episode",
    "agent",
    "return",
    "cost",
    "allowance",
    "days_over",
    "mean_daily_excess",
    "kl",
    "cpo_case",
    "lam",
    "nu",
    "accepted_fraction",
    "loss_v",
    "loss_c",
    "consensus_distance",
    "neighbours_heard",
    "imputed_hours",
    "val_return",
    "val_cost",
]
DIAGNOSTICS = ("kl", "cpo_case", "lam", "nu", "accepted_fraction", "loss_v", "loss_c")
"""The common columns a learner's ``update()`` diagnostics fill (NaN where it gives none)."""


SCALAR_FIELDS = [f for f in METRIC_FIELDS if f not in ("episode", "agent")]
"""The numeric columns: each is a TensorBoard tag ``<field>/<agent>``."""

MetricsRow = dict[str, Any]


def metrics_rows(
    episode: int,
    loads: Sequence[LoadParams],
    ret: np.ndarray,
    cost: np.ndarray,
    diag: Mapping[str, float],
    consensus_distance: float,
    neighbours_heard: int,
    imputed_hours: int,
    metric_names: Sequence[str] = (),
) -> list[MetricsRow]:
    """One row per load: its E-day mean return ($) and emission (t) from ``ret`` and ``cost``
    [E, n_loads], the share of the E days over its allowance and their mean relative excess,
    the learner's update diagnostics (the common ones, then its own ``metric_names``) and the
    consensus round's."""
    return [
        {
            "episode": episode,
            "agent": load.agent_id,
            "return": float(ret[:, i].mean()),
            "cost": float(cost[:, i].mean()),
            "allowance": load.allowance_t,
            "days_over": days_over(cost[:, i], load.allowance_t),
            "mean_daily_excess": mean_excess(cost[:, i], load.allowance_t),
            **{k: diag.get(k, math.nan) for k in DIAGNOSTICS},
            "cpo_case": diag.get("cpo_case", ""),
            "consensus_distance": consensus_distance,
            "neighbours_heard": neighbours_heard,
            "imputed_hours": imputed_hours,
            "val_return": math.nan,
            "val_cost": math.nan,
            **{k: float(diag.get(k, math.nan)) for k in metric_names},
        }
        for i, load in enumerate(loads)
    ]


def append_metrics(path: Path, rows: Sequence[MetricsRow]) -> None:
    """Append ``rows`` to the CSV file at ``path`` (its header, the rows' keys, first if it is
    new)."""
    new = not path.exists()
    with path.open("a", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        if new:
            writer.writeheader()
        writer.writerows(rows)


def metric_scalars(rows: Sequence[MetricsRow]) -> dict[str, float]:
    """The rows' values as TensorBoard tags ``<field>/<agent>`` (an empty ``cpo_case`` as
    NaN: every tag has one value per episode)."""
    return {
        f"{field}/{row['agent']}": math.nan if value == "" else float(value)
        for row in rows
        for field, value in row.items()
        if field not in ("episode", "agent")
    }
