"""The start decision's own credit (load_agent.start_credit), against values worked by hand
(one day: no other day to compare with) and against a loop over days and hours."""

from __future__ import annotations

import numpy as np
import pytest

from load_agent.loads import LoadParams
from load_agent.start_credit import run_totals, start_advantages


def _load(delta_h: int, p_tr_mw: float = 2.0) -> LoadParams:
    return LoadParams(
        agent_id="12", p_uc_mw=1.0, p_a_max_mw=0.5, util_a=-1.0, util_b=50.0,
        p_tr_mw=p_tr_mw, delta_h=delta_h, default_start_h=0, allowance_t=1.0,
    )  # fmt: skip


def test_run_totals_sum_the_run_of_every_feasible_start() -> None:
    # one day of 5 hours, Delta 2 at 2 MW: starts 0..3 cover hours (0,1) (1,2) (2,3) (3,4)
    price = np.array([[[10.0], [20.0], [5.0], [1.0], [30.0]]])
    (total,) = run_totals(price, [_load(2)])
    np.testing.assert_allclose(total, [[2 * 30.0, 2 * 25.0, 2 * 6.0, 2 * 31.0]])


def test_start_advantages_by_hand() -> None:
    # run costs of starts 0..3 on one day: 60, 50, 12, 62 (the test above); the run started at
    # hour 2 (cost 12). Free decisions: hours 0..2 (not started before, two or more starts
    # left). Baselines: the mean over the open starts, hour 0: (60+50+12+62)/4 = 46, hour 1:
    # (50+12+62)/3 = 124/3, hour 2: (12+62)/2 = 37; advantage = baseline - 12.
    total = [np.array([[60.0, 50.0, 12.0, 62.0]])]
    adv = start_advantages(total, np.array([[2]]), horizon=5)
    np.testing.assert_allclose(adv[0, :, 0], [46 - 12, 124 / 3 - 12, 37 - 12, 0.0, 0.0])
    # started at hour 0: only hour 0 was free; at the last chance (3): hours 0..2 were free
    # (forced at 3), each against the open starts' mean
    np.testing.assert_allclose(
        start_advantages(total, np.array([[0]]), 5)[0, :, 0], [-14, 0, 0, 0, 0]
    )
    late = start_advantages(total, np.array([[3]]), 5)[0, :, 0]
    np.testing.assert_allclose(late, [46 - 62, 124 / 3 - 62, 37 - 62, 0.0, 0.0])


def test_start_advantages_per_load_with_their_own_run_lengths() -> None:
    rng = np.random.default_rng(0)
    price = rng.uniform(10, 50, (3, 24, 2))
    loads = [_load(4), _load(6, 1.0)]
    totals = run_totals(price, loads)
    starts = np.array([[0, 18], [10, 5], [20, 0]])
    adv = start_advantages(totals, starts, horizon=24)
    for a, total in enumerate(totals):
        n_starts = 24 - loads[a].delta_h + 1
        for t in range(24):
            free = [t <= starts[d, a] and t <= n_starts - 2 for d in range(3)]
            gain = [
                total[d, t:].mean() - total[d, starts[d, a]] if free[d] else 0.0 for d in range(3)
            ]
            for d in range(3):
                others = [gain[k] for k in range(3) if k != d and free[k]]
                want = gain[d] - (np.mean(others) if others else 0.0) if free[d] else 0.0
                assert adv[d, t, a] == pytest.approx(want)
    # on average over the start hours a uniform policy would draw the credit is 0: unbiased
    uniform = np.mean(
        [start_advantages(totals, np.array([[s, 0]] * 3), 24)[:, 0, 0] for s in range(21)], axis=0
    )
    np.testing.assert_allclose(uniform, 0.0, atol=1e-9)
