"""The agent's training metrics: one CSV row per load and training episode.

The columns are ``METRIC_FIELDS``; ``deploy.metrics`` reads the file for the progress line
and ``lcdm report``. Values the algorithm does not compute are NaN (empty ``cpo_case``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from load_agent.loads import LoadParams

METRIC_FIELDS = [
    "episode",
    "agent",
    "return",
    "cost",
    "allowance",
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
]
_DIAGNOSTICS = ("kl", "lam", "nu", "accepted_fraction", "loss_v", "loss_c")


def append_metrics(
    path: Path,
    episode: int,
    loads: Sequence[LoadParams],
    ret: np.ndarray,
    cost: np.ndarray,
    diag: Mapping[str, float],
    consensus_distance: float,
    neighbours_heard: int,
    imputed_hours: int,
) -> None:
    """Append one row per load: its E-day mean return ($) and emission (t) from ``ret`` and
    ``cost`` [E, n_loads], the learner's update diagnostics and the consensus round's."""
    new = not path.exists()
    with path.open("a", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
        if new:
            writer.writeheader()
        for i, load in enumerate(loads):
            writer.writerow(
                {
                    "episode": episode,
                    "agent": load.agent_id,
                    "return": float(ret[:, i].mean()),
                    "cost": float(cost[:, i].mean()),
                    "allowance": load.allowance_t,
                    **{k: diag.get(k, math.nan) for k in _DIAGNOSTICS},
                    "cpo_case": diag.get("cpo_case", ""),
                    "consensus_distance": consensus_distance,
                    "neighbours_heard": neighbours_heard,
                    "imputed_hours": imputed_hours,
                }
            )
