"""GAE (43) against trajectories worked by hand, and its limits lam = 0 (TD) and lam = 1 (MC)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from load_agent.gae import discounted_sum, gae


def test_gae_matches_hand_computation() -> None:
    # gamma = lam = 0.5, so gamma * lam = 0.25.
    # Row 0: r = [1, 2, 3], V = [0.5, 1.0, 1.5], bootstrap V(s_3) = 2.0
    #   deltas: 1 + 0.5*1.0 - 0.5 = 1.0;  2 + 0.5*1.5 - 1.0 = 1.75;  3 + 0.5*2.0 - 1.5 = 2.5
    #   adv:    A2 = 2.5;  A1 = 1.75 + 0.25*2.5 = 2.375;  A0 = 1.0 + 0.25*2.375 = 1.59375
    #   returns = adv + V = [2.09375, 3.375, 4.0]
    # Row 1 (day ends, bootstrap 0): r = [0, 0, 1], V = [1, 0, 0]
    #   deltas: 0 + 0 - 1 = -1;  0;  1 + 0 - 0 = 1
    #   adv:    A2 = 1;  A1 = 0 + 0.25*1 = 0.25;  A0 = -1 + 0.25*0.25 = -0.9375
    #   returns = [0.0625, 0.25, 1.0]
    rewards = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    values = torch.tensor([[0.5, 1.0, 1.5, 2.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    adv, returns = gae(rewards, values, gamma=0.5, lam=0.5)
    assert adv.tolist() == [[1.59375, 2.375, 2.5], [-0.9375, 0.25, 1.0]]
    assert returns.tolist() == [[2.09375, 3.375, 4.0], [0.0625, 0.25, 1.0]]


def test_numpy_input_gives_the_same_tensor() -> None:
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(4, 24)), rng.normal(size=(4, 25))
    adv_np, ret_np = gae(rewards, values, 0.95, 0.95)
    adv_t, ret_t = gae(torch.from_numpy(rewards), torch.from_numpy(values), 0.95, 0.95)
    assert isinstance(adv_np, torch.Tensor) and adv_np.dtype == torch.float64
    assert torch.equal(adv_np, adv_t) and torch.equal(ret_np, ret_t)


def test_lambda_limits_are_td_error_and_monte_carlo_return() -> None:
    rng = np.random.default_rng(1)
    rewards = torch.from_numpy(rng.normal(size=(3, 24)))
    values = torch.from_numpy(rng.normal(size=(3, 25)))
    gamma = 0.9
    adv0, _ = gae(rewards, values, gamma, 0.0)
    assert torch.allclose(adv0, rewards + gamma * values[:, 1:] - values[:, :-1])
    _, ret1 = gae(rewards, values, gamma, 1.0)
    powers = gamma ** torch.arange(24, 0, -1, dtype=torch.float64)  # gamma^(T - t)
    mc = discounted_sum(rewards, gamma) + powers * values[:, -1:]
    assert torch.allclose(ret1, mc)


def test_discounted_sum_by_hand_and_float32() -> None:
    x = torch.tensor([[1.0, 1.0, 1.0]])
    assert discounted_sum(x, 0.5).tolist() == [[1.75, 1.5, 1.0]]
    adv, _ = gae(x, torch.zeros(1, 4), 0.5, 0.5)
    assert adv.dtype == torch.float32


def test_shape_mismatch_is_rejected() -> None:
    with pytest.raises(ValueError, match="T\\+1"):
        gae(np.zeros((2, 3)), np.zeros((2, 3)), 0.9, 0.9)
