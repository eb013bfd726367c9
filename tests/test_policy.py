"""The hybrid policy: joint log-probability, entropy and KL under the feasibility mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Bernoulli, Beta, kl_divergence

from load_agent.loads import LoadParams, LoadState
from load_agent.policy import HybridAction, HybridDist, HybridPolicy

pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(n_loads: int = 3, seed: int = 0) -> HybridPolicy:
    """A policy without the start prior (so its logits are the network's), moved away from
    the near-uniform initialisation so the checks are not trivial."""
    gen = torch.Generator().manual_seed(seed)
    policy = HybridPolicy(10, n_loads, (128, 32), gen, start_prior=False)
    with torch.no_grad():
        policy.net[-1].weight.mul_(100.0)
    return policy


def _left(free: torch.Tensor) -> torch.Tensor:
    """Start hours left that make o free (5) or forced (0) as ``free`` says."""
    return free.long() * 5


def test_log_prob_factors_and_entropy_are_the_masked_sums() -> None:
    policy = _policy()
    obs = torch.randn(64, 10, generator=torch.Generator().manual_seed(1))
    free = torch.rand(64, 3, generator=torch.Generator().manual_seed(2)) < 0.5
    dist = policy(obs, _left(free))
    alpha = torch.rand(64, 3).clamp(0.01, 0.99)
    o = (torch.rand(64, 3) < 0.5).long()
    out = policy.net(obs).view(64, 3, 3)
    c1 = torch.nn.functional.softplus(out[..., 0]) + 1
    c0 = torch.nn.functional.softplus(out[..., 1]) + 1
    beta, bern = Beta(c1, c0), Bernoulli(logits=out[..., 2])
    continuous, discrete = dist.log_prob(HybridAction(alpha, o))
    torch.testing.assert_close(continuous, beta.log_prob(alpha).sum(-1))
    torch.testing.assert_close(discrete, bern.log_prob(o.float()) * free)
    expected_ent = beta.entropy().sum(-1) + (bern.entropy() * free).sum(-1)
    torch.testing.assert_close(dist.entropy(), expected_ent)


def test_forced_discrete_parts_contribute_nothing() -> None:
    policy = _policy(n_loads=1)
    obs = torch.randn(32, 10)
    alpha = torch.full((32, 1), 0.3)
    forced = policy(obs, _left(torch.zeros(32, 1, dtype=torch.bool)))
    free = policy(obs, _left(torch.ones(32, 1, dtype=torch.bool)))
    only_beta = forced.beta.log_prob(alpha).sum(-1)
    for o in (0, 1):  # forced on or off: the o part has log-prob 0
        action = HybridAction(alpha, torch.full((32, 1), o))
        continuous, discrete = forced.log_prob(action)
        torch.testing.assert_close(continuous, only_beta)
        torch.testing.assert_close(discrete, torch.zeros(32, 1))
    torch.testing.assert_close(forced.entropy(), forced.beta.entropy().sum(-1))
    # a free o does contribute: log p(1) + log p(0) differ from 0 and sum to the two logs
    on = free.log_prob(HybridAction(alpha, torch.ones(32, 1, dtype=torch.long)))[1]
    off = free.log_prob(HybridAction(alpha, torch.zeros(32, 1, dtype=torch.long)))[1]
    torch.testing.assert_close(on.exp() + off.exp(), torch.ones(32, 1))
    assert torch.all(free.entropy() > forced.entropy())


def test_kl_is_zero_to_itself_and_masks_forced_parts() -> None:
    p, q = _policy(seed=0), _policy(seed=1)
    obs = torch.randn(16, 10)
    free = torch.tensor([[True, False, True]]).expand(16, 3)
    dp, dq = p(obs, _left(free)), q(obs, _left(free))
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
        dist = policy(obs, _left(free))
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


def _start_distribution(policy: HybridPolicy, delta: int, obs: torch.Tensor) -> np.ndarray:
    """[24 - delta + 1] P(start at s) of one load under ``policy`` from its hazards."""
    params = LoadParams(
        agent_id="1", p_uc_mw=0.1, p_a_max_mw=0.05, util_a=-900.0, util_b=120.0,
        p_tr_mw=0.07, delta_h=delta, default_start_h=17, allowance_t=1.0,
    )  # fmt: skip
    state, not_started, p = LoadState([params], 1, 24), 1.0, []
    for _ in range(24 - delta + 1):
        with torch.no_grad():
            dist = policy(obs, torch.from_numpy(state.starts_left()))
        hazard = float(dist.bernoulli.probs[0, 0]) if bool(dist.free[0, 0]) else 1.0
        p.append(not_started * hazard)
        not_started *= 1.0 - hazard
        if hazard < 1.0:
            state.step(np.zeros((1, 1), dtype=np.int64))  # not started: the free path
    return np.array(p)


def test_start_prior_spreads_the_initial_start_over_every_feasible_hour() -> None:
    """A fresh policy starts uniformly over the 21 feasible hours of a Delta = 4 run with the
    prior; without it (a hazard of about 1/2) nearly every run starts by hour 2, the late
    hours are never explored."""
    obs = torch.zeros(1, 10)
    gen = torch.Generator().manual_seed(0)
    with_prior = _start_distribution(HybridPolicy(10, 1, (128, 32), gen), 4, obs)
    np.testing.assert_allclose(with_prior, 1 / 21, atol=2e-3)
    gen = torch.Generator().manual_seed(0)
    without = _start_distribution(HybridPolicy(10, 1, (128, 32), gen, start_prior=False), 4, obs)
    assert without[:3].sum() > 0.85 and without[10:].sum() < 1e-3


def test_starts_left_counts_the_hours_a_run_can_still_start() -> None:
    params = LoadParams(
        agent_id="1", p_uc_mw=0.1, p_a_max_mw=0.05, util_a=-900.0, util_b=120.0,
        p_tr_mw=0.07, delta_h=3, default_start_h=17, allowance_t=1.0,
    )  # fmt: skip
    state = LoadState([params], 2, 24)
    seen = []
    for t in range(24):
        seen.append(state.starts_left()[:, 0].tolist())
        forced_on, free = state.mask()
        np.testing.assert_array_equal(free, state.starts_left() >= 2)
        state.step(np.where(free, [[t == 5], [False]], forced_on).astype(np.int64))
    assert [s[1] for s in seen[:23]] == [22 - t for t in range(22)] + [0]
    assert [s[0] for s in seen[:7]] == [22, 21, 20, 19, 18, 17, 0]  # started at hour 5
