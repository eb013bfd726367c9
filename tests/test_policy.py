"""The hybrid policy: joint log-probability, entropy and KL under the feasibility mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Bernoulli, Beta, kl_divergence

from load_agent.policy import HybridAction, HybridDist, HybridPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(n_loads: int = 3, seed: int = 0) -> HybridPolicy:
    policy = HybridPolicy(10, n_loads, (128, 32), torch.Generator().manual_seed(seed))
    with torch.no_grad():  # move away from the near-uniform init so the checks are not trivial
        policy.net[-1].weight.mul_(100.0)
    return policy


def test_log_prob_and_entropy_are_the_masked_sums() -> None:
    policy = _policy()
    obs = torch.randn(64, 10, generator=torch.Generator().manual_seed(1))
    free = torch.rand(64, 3, generator=torch.Generator().manual_seed(2)) < 0.5
    dist = policy(obs, free)
    alpha = torch.rand(64, 3).clamp(0.01, 0.99)
    o = (torch.rand(64, 3) < 0.5).long()
    out = policy.net(obs).view(64, 3, 3)
    c1 = torch.nn.functional.softplus(out[..., 0]) + 1
    c0 = torch.nn.functional.softplus(out[..., 1]) + 1
    beta, bern = Beta(c1, c0), Bernoulli(logits=out[..., 2])
    expected_logp = beta.log_prob(alpha).sum(-1) + (bern.log_prob(o.float()) * free).sum(-1)
    expected_ent = beta.entropy().sum(-1) + (bern.entropy() * free).sum(-1)
    torch.testing.assert_close(dist.log_prob(HybridAction(alpha, o)), expected_logp)
    torch.testing.assert_close(dist.entropy(), expected_ent)


def test_forced_discrete_parts_contribute_nothing() -> None:
    policy = _policy(n_loads=1)
    obs = torch.randn(32, 10)
    alpha = torch.full((32, 1), 0.3)
    forced = policy(obs, torch.zeros(32, 1, dtype=torch.bool))
    free = policy(obs, torch.ones(32, 1, dtype=torch.bool))
    only_beta = forced.beta.log_prob(alpha).sum(-1)
    for o in (0, 1):  # forced on or off: the o part has log-prob 0
        action = HybridAction(alpha, torch.full((32, 1), o))
        torch.testing.assert_close(forced.log_prob(action), only_beta)
    torch.testing.assert_close(forced.entropy(), forced.beta.entropy().sum(-1))
    # a free o does contribute: log p(1) + log p(0) differ from 0 and sum to the two logs
    on = free.log_prob(HybridAction(alpha, torch.ones(32, 1, dtype=torch.long))) - only_beta
    off = free.log_prob(HybridAction(alpha, torch.zeros(32, 1, dtype=torch.long))) - only_beta
    torch.testing.assert_close(on.exp() + off.exp(), torch.ones(32))
    assert torch.all(free.entropy() > forced.entropy())


def test_kl_is_zero_to_itself_and_masks_forced_parts() -> None:
    p, q = _policy(seed=0), _policy(seed=1)
    obs = torch.randn(16, 10)
    free = torch.tensor([[True, False, True]]).expand(16, 3)
    dp, dq = p(obs, free), q(obs, free)
    torch.testing.assert_close(dp.kl(dp), torch.zeros(16))
    expected = kl_divergence(dp.beta, dq.beta).sum(-1) + (
        kl_divergence(dp.bernoulli, dq.bernoulli) * free
    ).sum(-1)
    torch.testing.assert_close(dp.kl(dq), expected)
    assert torch.all(dp.kl(dq) > 0)


def test_samples_follow_the_distribution_and_the_mask() -> None:
    policy = _policy(n_loads=2)
    obs = torch.randn(1, 10).expand(20000, 10)
    free = torch.tensor([[True, False]]).expand(20000, 2)
    forced_on = np.tile([[False, True]], (20000, 1))
    with torch.no_grad():
        dist = policy(obs, free)
    alpha, o = dist.sample(np.random.default_rng(0), forced_on)
    assert np.all((alpha >= 0) & (alpha <= 1))
    assert np.all(o[:, 1] == 1)
    np.testing.assert_allclose(alpha.mean(0), dist.beta.mean[0].numpy(), atol=0.01)
    assert abs(o[:, 0].mean() - float(dist.bernoulli.probs[0, 0])) < 0.015
    mode_alpha, mode_o, _ = dist.mode(forced_on, np.ones((20000, 2)))
    np.testing.assert_allclose(mode_alpha[0], dist.beta.mean[0].numpy(), rtol=1e-6)
    assert mode_o[0, 1] == 1


def test_deterministic_start_is_the_median_start_hour() -> None:
    """With a constant hazard p = 0.2 the start time's median is the 4th free hour
    (0.8^3 = 0.51 > 1/2 > 0.8^4), not the forced last chance that "o = p > 1/2" would give."""
    logit = torch.full((1, 1), float(np.log(0.2 / 0.8)))
    dist = HybridDist(torch.ones(1, 1), torch.ones(1, 1), logit, torch.ones(1, 1, dtype=torch.bool))
    not_started, starts = np.ones((1, 1)), []
    for _ in range(6):
        _, o, not_started = dist.mode(np.zeros((1, 1), bool), not_started)
        starts.append(int(o[0, 0]))
    assert starts[:4] == [0, 0, 0, 1]


def test_orthogonal_initialisation() -> None:
    policy = HybridPolicy(10, 1, (128, 32), torch.Generator().manual_seed(0))
    w = policy.net[2].weight.detach()  # 32 x 128: orthonormal rows scaled by sqrt(2)
    torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(32), atol=1e-5, rtol=0)
    assert torch.all(policy.net[0].bias == 0)
