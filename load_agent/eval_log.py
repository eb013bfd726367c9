"""The agent's evaluation results: per load and held-out day, profit, emission and violation.

One JSON file per agent process, ``{agent_id: AgentEval}``, extended after every evaluation
episode; ``deploy.metrics.summarize_eval`` reads the files of all agents with the same models.
Violation is the paper's rate: the excess over the allowance divided by the allowance.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, TypeAdapter

from bus_schema.files import atomic_write_text
from load_agent.allowance import violation_rate
from load_agent.loads import LoadParams


class DayEval(BaseModel):
    """One load on one evaluated day."""

    model_config = ConfigDict(extra="forbid")

    profit_usd: float
    emission_t: float
    violation: float
    p_a_mw: list[float] | None = None  # hourly adjustable load (the trace of Figs. 8-9)
    p_tr_mw: list[float] | None = None  # hourly transferable load


class AgentEval(BaseModel):
    """One load's allowance and its results keyed by day of year (as a string, JSON keys)."""

    model_config = ConfigDict(extra="forbid")

    allowance_t: float
    days: dict[str, DayEval]


EvalBook = TypeAdapter(dict[str, AgentEval])


def read_eval(path: Path) -> dict[str, AgentEval]:
    """The evaluation book in ``path`` (empty when the file does not exist yet)."""
    return EvalBook.validate_json(path.read_text()) if path.exists() else {}


def append_eval(
    path: Path,
    loads: Sequence[LoadParams],
    days: Sequence[int],
    ret: np.ndarray,
    cost: np.ndarray,
    loads_mw: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Add one evaluation episode's days (``ret`` $, ``cost`` t, [E, n_loads]) to ``path``,
    with the hourly adjustable and transferable load ``loads_mw`` ([E, T, n_loads] each)."""
    book = read_eval(path)
    for i, load in enumerate(loads):
        entry = book.setdefault(load.agent_id, AgentEval(allowance_t=load.allowance_t, days={}))
        for e, day in enumerate(days):
            emission = float(cost[e, i])
            entry.days[str(day)] = DayEval(
                profit_usd=float(ret[e, i]),
                emission_t=emission,
                violation=violation_rate(emission, load.allowance_t),
                p_a_mw=None if loads_mw is None else loads_mw[0][e, :, i].tolist(),
                p_tr_mw=None if loads_mw is None else loads_mw[1][e, :, i].tolist(),
            )
    atomic_write_text(path, json.dumps(EvalBook.dump_python(book), indent=1))
