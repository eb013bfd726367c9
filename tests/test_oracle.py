"""The perfect-foresight reference (deploy.experiments.oracle): the KKT plan against cvxpy and by
hand, the start enumeration, and the whole oracle through the real OPF on two training days."""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from deploy.experiments import oracle
from deploy.scenario.model import load_scenario
from load_agent.loads import LoadParams

LOAD = LoadParams(
    agent_id="x",
    p_uc_mw=0.1,
    p_a_max_mw=0.1,
    util_a=-100.0,
    util_b=20.0,
    p_tr_mw=0.1,
    delta_h=2,
    default_start_h=0,
    allowance_t=0.3,
)
DLMP = np.array([10.0, 30.0, 5.0, 15.0])


def _trace(dlmp: np.ndarray, ci: np.ndarray) -> oracle.DayTrace:
    shape = (1, len(dlmp), 1)
    return oracle.DayTrace(
        dlmp.reshape(shape), ci.reshape(shape), np.ones((1, len(dlmp), 1)), np.ones((1, 4), bool)
    )


def test_adjustable_plan_by_hand() -> None:
    # MU(p) = 20 - 200 p: unconstrained p = (20 - d) / 200 clipped to [0, 0.1]
    free = oracle.adjustable_plan(LOAD, DLMP, np.ones(4), None)
    np.testing.assert_allclose(free, [0.05, 0.0, 0.075, 0.025])
    # a budget of 0.1 t at c = 1: lambda = 10/3 lowers every running hour by the same 1/60 MW
    capped = oracle.adjustable_plan(LOAD, DLMP, np.ones(4), np.array(0.1))
    np.testing.assert_allclose(capped, [1 / 30, 0.0, 7 / 120, 1 / 120], atol=1e-9)
    # a negative budget cannot be met: the least-emitting plan
    np.testing.assert_allclose(oracle.adjustable_plan(LOAD, DLMP, np.ones(4), np.array(-1.0)), 0)


def test_adjustable_plan_matches_cvxpy() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        d, c = rng.uniform(0, 40, 24), rng.uniform(0.1, 0.9, 24)
        budget = rng.uniform(0.05, 0.6)
        p = cp.Variable(24)
        objective = cp.Maximize(LOAD.util_a * cp.sum_squares(p) + (LOAD.util_b - d) @ p)
        cp.Problem(objective, [p >= 0, p <= LOAD.p_a_max_mw, c @ p <= budget]).solve("CLARABEL")
        ours = oracle.adjustable_plan(LOAD, d, c, np.array(budget))
        np.testing.assert_allclose(ours, p.value, atol=1e-5)


def test_best_start_by_hand() -> None:
    uc = np.zeros((1, 4, 1))
    # no allowance: the cheapest two hours in a row are hours 2-3 (5 + 15 $/MWh)
    plans = oracle.best_plans([LOAD], uc, _trace(DLMP, np.ones(4)), constrained=False)
    np.testing.assert_allclose(plans.o[0, :, 0], [0, 0, 1, 1])
    np.testing.assert_allclose(plans.p_a_mw[0, :, 0], [0.05, 0.0, 0.075, 0.025])
    # hours 2-3 emit 2 t/MWh: that run alone (0.4 t) breaks the 0.3 t allowance. Hours 0-1
    # (0.02 t) leave room for the whole adjustable surplus (0.875 $) but cost 4.0 $: -3.125 $.
    # Hours 1-2 (0.21 t) cost 3.5 $ and leave 0.09 t: lambda = 13/4.01 gives p = (0.0484, 0,
    # 0.0426, 0) MW, a surplus of 0.707 $: -2.793 $, the better start.
    ci = np.array([0.1, 0.1, 2.0, 2.0])
    plans = oracle.best_plans([LOAD], uc, _trace(DLMP, ci), constrained=True)
    np.testing.assert_allclose(plans.o[0, :, 0], [0, 1, 1, 0])
    lam = 13 / 4.01
    expected = [(10 - 0.1 * lam) / 200, 0.0, (15 - 2 * lam) / 200, 0.0]
    np.testing.assert_allclose(plans.p_a_mw[0, :, 0], expected, atol=1e-9)
    emission = (ci * (plans.p_a_mw[0, :, 0] + 0.1 * plans.o[0, :, 0])).sum()
    assert emission <= LOAD.allowance_t + 1e-9


def test_case1_plans_run_alpha_one_at_the_default_start() -> None:
    plans = oracle.case1_plans([LOAD.model_copy(update={"default_start_h": 1})], 2, horizon=4)
    np.testing.assert_allclose(plans.o[:, :, 0], [[0, 1, 1, 0]] * 2)
    np.testing.assert_allclose(plans.p_a_mw, 0.1)


def test_oracle_through_the_opf_beats_case1_and_meets_the_allowance() -> None:
    scn = load_scenario("ieee33")
    clearing = oracle.Clearing(scn)
    days = clearing.profiles.train_days[:2]
    base = oracle.case1(clearing, days)
    free = oracle.oracle(clearing, days, constrained=False)
    capped = oracle.oracle(clearing, days)
    assert base.trace.ok.all() and free.trace.ok.all() and capped.trace.ok.all()
    assert free.profit_usd.sum() > base.profit_usd.sum()
    assert free.profit_usd.sum() >= capped.profit_usd.sum()
    allowance = np.array([a.allowance_t for a in scn.agents])
    # planned as a price-taker, re-cleared: within 2% of every agent's allowance
    assert (capped.emission_t <= 1.02 * allowance).all(), capped.emission_t
