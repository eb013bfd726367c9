"""Both counts of going over an allowance (load_agent.allowance), against hand values."""

from __future__ import annotations

import numpy as np
import pytest

from load_agent.allowance import days_over, mean_excess, violation_rate


def test_a_day_under_offsets_a_day_over_only_in_the_papers_rate() -> None:
    days = [1.2, 0.8]  # allowance 1: one day 20% over, one 20% under
    assert violation_rate(days, 1.0) == 0.0
    assert days_over(days, 1.0) == 0.5
    assert mean_excess(days, 1.0) == pytest.approx(0.1)
    assert violation_rate([1.2, 1.0], 1.0) == pytest.approx(0.1)


def test_agent_days_against_their_own_allowances() -> None:
    emission = np.array([[1.1, 2.0], [0.9, 2.5]])  # [days, agents], allowances 1 and 2
    allowance = np.array([1.0, 2.0])
    assert days_over(emission, allowance) == 0.5  # 1.1 and 2.5
    assert mean_excess(emission, allowance) == pytest.approx((0.1 + 0.25) / 4)


def test_a_day_at_its_allowance_up_to_a_solvers_tolerance_is_not_over() -> None:
    assert days_over([1.0 + 1e-12, 1.0], 1.0) == 0.0
    assert days_over([1.0 + 1e-6], 1.0) == 1.0
