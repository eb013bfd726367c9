"""The hybrid actor: alpha ~ Beta (bounded, (1)) and a masked Bernoulli o ((2)-(4)) per load.

MLP [128, 32], ReLU, orthogonal initialisation (Table II). For each of the n loads it controls the
network outputs two Beta concentrations (softplus + 1, so the density is unimodal and finite on
[0, 1]) and one Bernoulli logit. The feasibility mask of ``LoadState`` decides which o are free:
a forced (on or off) o has probability 1, so it contributes zero log-probability, entropy and KL.
The joint log-probability / entropy / KL of an action is the sum over its continuous parts and
its free discrete parts.

The free o of a day is a start-time hazard: the probability of starting now given not started
yet. With ``start_prior`` the logit is the network's output plus -log(k - 1), k the start hours
left (``LoadState.starts_left``), so the freshly initialised policy (output about 0) starts
uniformly over every feasible hour instead of at hour 0-2 (a constant hazard of 1/2): every
start hour is explored, and the deterministic start is mid-day, not a default.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Bernoulli, Beta, kl_divergence

from load_agent.loads import masked

ALPHA_EPS = 1e-6
"""alpha is clipped to [eps, 1 - eps] before the Beta log-density (a sample can round to 0 or 1)."""


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    out_gain: float,
    generator: torch.Generator,
) -> nn.Sequential:
    """ReLU MLP with orthogonal weights (gain sqrt 2 inside, ``out_gain`` last) and zero biases."""
    layers: list[nn.Module] = []
    sizes = [in_dim, *hidden, out_dim]
    for k in range(len(sizes) - 1):
        linear = nn.Linear(sizes[k], sizes[k + 1])
        last = k == len(sizes) - 2
        nn.init.orthogonal_(
            linear.weight, gain=out_gain if last else np.sqrt(2.0), generator=generator
        )
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


@dataclass(frozen=True)
class HybridAction:
    """Actions of n loads over N samples: alpha [N, n] in [0, 1], o [N, n] in {0, 1}."""

    alpha: Tensor
    o: Tensor


class HybridDist:
    """The joint action distribution of n loads for N samples under the mask ``free`` [N, n]."""

    def __init__(self, conc1: Tensor, conc0: Tensor, logit: Tensor, free: Tensor) -> None:
        self.beta = Beta(conc1, conc0)
        self.bernoulli = Bernoulli(logits=logit)
        self.free = free.to(conc1.dtype)

    def log_prob(self, action: HybridAction) -> tuple[Tensor, Tensor]:
        """The action's log-probability in its two factors: [N] the Beta log-densities of the
        n alpha summed, and [N, n] each load's free Bernoulli log-prob (0 where o is forced).
        The joint log-probability is their sum; the actor updates weigh each factor with its
        own advantage (docs/design.md#advantages)."""
        alpha = action.alpha.clamp(ALPHA_EPS, 1.0 - ALPHA_EPS)
        discrete = self.bernoulli.log_prob(action.o.to(alpha.dtype)) * self.free
        return self.beta.log_prob(alpha).sum(-1), discrete

    def entropy(self) -> Tensor:
        """[N] joint entropy (differential for alpha, Shannon for the free o)."""
        return (self.beta.entropy() + self.bernoulli.entropy() * self.free).sum(-1)

    def kl(self, other: HybridDist) -> Tensor:
        """[N] KL(self || other) of the joint action (forced o contribute 0)."""
        discrete = kl_divergence(self.bernoulli, other.bernoulli) * self.free
        return (kl_divergence(self.beta, other.beta) + discrete).sum(-1)

    def detach(self) -> HybridDist:
        """A copy with no graph (the old policy of a trust-region or PPO update)."""
        return HybridDist(
            self.beta.concentration1.detach(),
            self.beta.concentration0.detach(),
            self.bernoulli.logits.detach(),
            self.free,
        )

    def sample(self, rng: np.random.Generator, forced_on: np.ndarray) -> tuple[np.ndarray, ...]:
        """(alpha, o) numpy samples drawn with ``rng`` (so the learner owns all randomness)."""
        c1 = self.beta.concentration1.detach().double().numpy()
        c0 = self.beta.concentration0.detach().double().numpy()
        alpha = rng.beta(c1, c0)
        p_on = self.bernoulli.probs.detach().double().numpy()
        o = masked(rng.random(p_on.shape) < p_on, forced_on, self.free.numpy() > 0)
        return alpha, o

    def mode(
        self, forced_on: np.ndarray, not_started: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Deterministic (alpha, o, not_started'): the Beta mean, and the median start hour.

        The free o of a day is a start-time hazard, so "the likelier o each hour" would wait
        until the forced last-chance start even when the policy starts early on most days.
        Instead the run starts in the hour where the probability of not having started yet,
        ``not_started`` (1 at the day's start, carried by the caller), falls below 1/2."""
        alpha = self.beta.mean.detach().double().numpy()
        p_on = self.bernoulli.probs.detach().double().numpy()
        free = self.free.numpy() > 0
        remaining = np.where(free, not_started * (1.0 - p_on), not_started)
        return alpha, masked(remaining < 0.5, forced_on, free), remaining


def start_prior_logit(starts_left: Tensor) -> Tensor:
    """-log(k - 1) where k >= 2 start hours are left (0 elsewhere, where o is forced): the
    hazard 1/k of a start time uniform over the k hours."""
    return -torch.log((starts_left.to(torch.float32) - 1.0).clamp(min=1.0))


class HybridPolicy(nn.Module):
    """Actor pi(alpha, o | s) for n loads from one observation vector and the loads' start
    hours left ([N, n] from ``LoadState.starts_left``: o is free where at least 2 are)."""

    def __init__(
        self,
        obs_dim: int,
        n_loads: int,
        hidden: Sequence[int],
        generator: torch.Generator,
        start_prior: bool = True,
    ) -> None:
        super().__init__()
        self.n_loads = n_loads
        self.start_prior = start_prior
        self.net = mlp(obs_dim, hidden, 3 * n_loads, out_gain=0.01, generator=generator)

    def forward(self, obs: Tensor, starts_left: Tensor) -> HybridDist:
        out = self.net(obs).view(*obs.shape[:-1], self.n_loads, 3)
        conc = nn.functional.softplus(out[..., :2]) + 1.0
        logit = out[..., 2]
        if self.start_prior:
            logit = logit + start_prior_logit(starts_left)
        return HybridDist(conc[..., 0], conc[..., 1], logit, starts_left >= 2)
