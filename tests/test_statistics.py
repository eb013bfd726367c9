"""The reproduction's interval estimates on inputs checked by hand (pure, no deployment)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.experiments import statistics as st


def test_identical_samples_give_no_difference_and_no_verdict() -> None:
    x = np.array([-330.0, -320.0, -325.0, -341.0, -318.0])
    p = st.probability_of_improvement(x, x.copy())
    # each method's seeds are resampled on their own: the interval is wide, around 0.5
    assert p.value == 0.5 and p.low < 0.5 < p.high and p.contains(0.5)
    days = np.tile(x[:, None], (1, 4))
    d = st.paired_difference(days, days.copy())
    assert (d.value, d.low, d.high) == (0.0, 0.0, 0.0)
    assert st.verdict(p, d) == "not resolved"


def test_a_shifted_sample_improves_with_probability_one() -> None:
    y = np.array([[1.0, 2.0], [3.0, 5.0], [0.0, 4.0]])  # 3 seeds x 2 days, seed means 1.5..4
    x = y + 10.0  # every seed 10 above: above every seed of y
    p = st.probability_of_improvement(x.mean(1), y.mean(1))
    assert (p.value, p.low, p.high) == (1.0, 1.0, 1.0)
    d = st.paired_difference(x, y)
    assert d.value == pytest.approx(10.0) and d.low == pytest.approx(10.0)
    assert d.high == pytest.approx(10.0)
    assert st.verdict(p, d) == "better"
    assert (
        st.verdict(st.probability_of_improvement(y.mean(1), x.mean(1)), st.paired_difference(y, x))
        == "worse"
    )


def test_probability_of_improvement_counts_ties_half() -> None:
    # pairs (1,2) (1,0) (2,2) (2,0): 0 + 1 + 0.5 + 1 = 2.5 of 4
    assert st.probability_of_improvement(np.array([1.0, 2.0]), np.array([2.0, 0.0])).value == 0.625
    assert st.probability_of_improvement(np.array([1.0, 3.0]), np.array([2.0, 2.0])).value == 0.5


def test_paired_difference_averages_days_within_a_seed_then_resamples_seeds() -> None:
    x = np.array([[1.0, 3.0], [5.0, 7.0]])
    d = st.paired_difference(x, np.zeros((2, 2)))  # seed differences 2 and 6
    # resampled means 2, 4, 6 with probabilities 1/4, 1/2, 1/4: the 2.5-97.5% range is [2, 6]
    assert (d.value, d.low, d.high) == (4.0, 2.0, 6.0)
    with pytest.raises(ValueError, match=r"x \(2, 2\) and y \(2, 3\)"):
        st.paired_difference(x, np.zeros((2, 3)))


def test_mean_and_interquartile_mean() -> None:
    x = np.array([0.0, 1.0, 2.0, 3.0, 100.0])
    m, q = st.mean(x), st.iqm(x)
    assert m.value == pytest.approx(21.2) and m.low < m.value < m.high
    assert q.value == pytest.approx(2.0)  # one seed cut at each end: mean of 1, 2, 3
    assert 0.0 <= q.low <= 2.0 <= q.high <= 100.0
    assert st.mean(x) == m  # a seeded generator: the same intervals twice


def test_one_seed_has_no_interval() -> None:
    e = st.mean(np.array([-300.0]))
    assert e.value == -300.0 and math.isnan(e.low) and math.isnan(e.high)
    assert e.contains(0.0) and e.cell() == "-300.0"
    assert st.Estimate(value=0.123, low=0.1, high=0.15).cell(100) == "12.3 [10.0, 15.0]"
