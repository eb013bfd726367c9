"""The start-hour report: learned starts against the best training-day hour and the best of
each day, every run priced as given (deploy.experiments.start_hours)."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.experiments.start_hours import start_hours_report
from load_agent.loads import LoadParams
from load_agent.start_credit import learned_starts

T = 24


def _load(delta: int, default: int) -> LoadParams:
    return LoadParams(
        agent_id=f"a{delta}", p_uc_mw=0.1, p_a_max_mw=0.05, util_a=-900.0, util_b=120.0,
        p_tr_mw=0.5, delta_h=delta, default_start_h=default, allowance_t=1.0,
    )  # fmt: skip


def _runs(starts: np.ndarray, loads: list[LoadParams]) -> np.ndarray:
    """[D, T, A] transferable load of runs starting at ``starts`` [D, A]."""
    t = np.arange(T)[None, :, None]
    delta = np.array([p.delta_h for p in loads])
    p_tr = np.array([p.p_tr_mw for p in loads])
    return ((t >= starts[:, None]) & (t < starts[:, None] + delta)) * p_tr


def test_report_prices_each_start_and_picks_the_fixed_hour_on_training_days() -> None:
    loads = [_load(2, 18), _load(3, 17)]
    train = np.full((4, T, 2), 50.0)
    train[:, 3:6] = 10.0  # training days: cheapest at 3-5 h
    test = np.full((2, T, 2), 50.0)
    test[0, 3:6], test[1, 12:15] = 10.0, 0.0  # day 1's cheap hours moved to 12-14 h
    learned = np.array([[3, 3], [12, 12]])  # the learners followed each day's prices
    r = start_hours_report(loads, test, _runs(learned, loads), train)
    assert r.fixed_start_h == {"a2": 3, "a3": 3}
    # payment = 0.5 MW x sum of the DLMP over the run
    assert r.learned_usd_per_day == pytest.approx(0.5 * ((20 + 30) + (0 + 0)) / 2)
    assert r.fixed_usd_per_day == pytest.approx(0.5 * ((20 + 30) + (100 + 150)) / 2)
    assert r.default_usd_per_day == pytest.approx(0.5 * (100 + 150))
    assert r.best_daily_usd_per_day == pytest.approx(r.learned_usd_per_day)
    assert r.saving_share == pytest.approx(1.0)
    assert r.start_counts == {"a2": {3: 1, 12: 1}, "a3": {3: 1, 12: 1}}


def test_learned_starts_need_a_run_every_day() -> None:
    loads = [_load(2, 18)]
    p_tr = _runs(np.array([[5], [7]]), loads)
    np.testing.assert_array_equal(learned_starts(p_tr), [[5], [7]])
    p_tr[1] = 0.0
    with pytest.raises(ValueError, match="p_tr_mw"):
        learned_starts(p_tr)
