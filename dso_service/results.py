"""The DSO's network results: one JSON line per cleared hour (all E days) in the results file.

What the operator may see of the network (voltages, shedding, cost, solver status); the
agents' bids appear only as which of them were imputed. ``deploy.metrics.summarize_eval``
reads the file back with :func:`read_results`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TextIO

import numpy as np
from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:  # the reader (deploy.metrics) should not need the OPF stack
    from dso_service.market import MarketClearing


class HourResult(BaseModel):
    """One cleared hour; lists run over the E days of the episode."""

    model_config = ConfigDict(extra="forbid")

    split: Literal["train", "eval"]
    episode: int
    t: int
    days: list[int]
    status: list[str]  # the distinct OPF statuses of the E days
    v_pu_min: list[float]
    v_pu_max: list[float]
    shed_mw: list[float]  # total shed per day
    cost_usd: list[float]  # the OPF cost (8) of the hour per day
    gap: float  # largest relaxation gap of the E days, per unit
    imputed: list[str]  # agents whose bid was imputed (on the first day: bids cover all E)
    # evaluation only (None in training, to keep that file small): the hourly trace of the
    # paper's Figs. 8-10, [E][A] at the agent buses in the config's order and [E][n_bus]
    # (None where the OPF of a day failed)
    dlmp_usd_per_mwh: list[list[float | None]] | None = None
    ci_t_per_mwh: list[list[float | None]] | None = None
    v_pu: list[list[float | None]] | None = None


def hour_result(
    split: Literal["train", "eval"],
    episode: int,
    t: int,
    days: np.ndarray,
    hour: MarketClearing,
    imputed_agents: Sequence[str],
) -> HourResult:
    """The results line of one cleared hour (with the hourly trace when evaluating)."""
    trace = {}
    if split == "eval":
        trace = {
            "dlmp_usd_per_mwh": _finite(hour.dlmp_usd_per_mwh),
            "ci_t_per_mwh": _finite(hour.ci_t_per_mwh),
            "v_pu": _finite(np.array([r.v_pu for r in hour.results])),
        }
    return HourResult(
        split=split,
        episode=episode,
        t=t,
        days=days.tolist(),
        status=sorted({r.status for r in hour.results}),
        v_pu_min=hour.v_pu_min.tolist(),
        v_pu_max=hour.v_pu_max.tolist(),
        shed_mw=[float(r.shed_mw.sum()) for r in hour.results],
        cost_usd=[float(r.cost_usd_per_h) for r in hour.results],
        gap=max(float(r.gap_pu) for r in hour.results),
        imputed=list(imputed_agents),
        **trace,
    )


def _finite(x: np.ndarray) -> list[list[float | None]]:
    """[E][k] lists with NaN (a failed OPF) as None, which JSON can carry."""
    return [[float(v) if np.isfinite(v) else None for v in row] for row in x]


def write_result(out: TextIO, row: HourResult) -> None:
    """Append ``row`` as one JSON line."""
    out.write(json.dumps(row.model_dump()) + "\n")


def read_results(path: Path) -> list[HourResult]:
    """Every line of a results file."""
    return [HourResult.model_validate_json(line) for line in path.read_text().splitlines()]
