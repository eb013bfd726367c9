"""What the transferable loads' start decisions are worth: the learned starts against the best
single start hour chosen on training days and against the best start of each day.

Every cost is the transferable load's payment P_tr x the sum of the DLMP over its run (2)-(4),
priced as given at one clearing: the evaluation's (the learned starts', "taking prices as
given" for the alternatives). The fixed start of each agent is chosen on the training days'
clearings only (never on test days); the best start of each day is the transferable part of
the perfect-foresight plan (deploy.experiments.oracle), so ``saving_share`` is the share of
that oracle's transferable saving over the default (Case I) start that the learners reach.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from load_agent.loads import LoadParams
from load_agent.start_credit import learned_starts, run_totals


class StartHours(BaseModel):
    """The transferable loads of a team on the evaluated days, $/day summed over the agents."""

    model_config = ConfigDict(extra="forbid")

    learned_usd_per_day: float = Field(description="the learned starts at their own clearing")
    default_usd_per_day: float = Field(description="every run at its default start (Case I)")
    fixed_usd_per_day: float = Field(description="each agent at its best training-day hour")
    best_daily_usd_per_day: float = Field(description="the best start of each day (oracle)")
    saving_share: float = Field(
        description="(default - learned) / (default - best daily): share of the oracle's saving"
    )
    fixed_start_h: dict[str, int] = Field(description="each agent's best training-day start")
    start_counts: dict[str, dict[int, int]] = Field(
        description="each agent's learned start hours on the evaluated days: hour -> days"
    )


def start_hours_report(
    loads: Sequence[LoadParams],
    eval_dlmp_usd_per_mwh: np.ndarray,
    eval_p_tr_mw: np.ndarray,
    train_dlmp_usd_per_mwh: np.ndarray,
) -> StartHours:
    """The report above from the evaluation's DLMP and transferable load [D, T, A] and the
    training days' DLMP [N, T, A]."""
    starts = learned_starts(eval_p_tr_mw)
    rows = np.arange(starts.shape[0])
    at_eval = run_totals(eval_dlmp_usd_per_mwh, loads)
    at_train = run_totals(train_dlmp_usd_per_mwh, loads)
    loads = list(loads)
    fixed = {p.agent_id: int(c.mean(0).argmin()) for p, c in zip(loads, at_train, strict=True)}
    learned = sum(float(c[rows, starts[:, a]].mean()) for a, c in enumerate(at_eval))
    default = sum(float(c[:, loads[a].default_start_h].mean()) for a, c in enumerate(at_eval))
    fixed_cost = sum(float(c[:, fixed[loads[a].agent_id]].mean()) for a, c in enumerate(at_eval))
    best = sum(float(c.min(1).mean()) for c in at_eval)
    counts = {}
    for a, p in enumerate(loads):
        hours, days = np.unique(starts[:, a], return_counts=True)
        counts[p.agent_id] = {int(h): int(n) for h, n in zip(hours, days, strict=True)}
    gap = default - best
    return StartHours(
        learned_usd_per_day=learned,
        default_usd_per_day=default,
        fixed_usd_per_day=fixed_cost,
        best_daily_usd_per_day=best,
        saving_share=(default - learned) / gap if gap > 0 else float("nan"),
        fixed_start_h=fixed,
        start_counts=counts,
    )
