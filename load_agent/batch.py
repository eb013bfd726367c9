"""One episode's actor batch, the sample-weighted mean every actor update uses, and the
factored surrogate both actor updates maximise."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from load_agent.policy import HybridAction, HybridDist


def weighted_mean(x: Tensor, w: Tensor) -> Tensor:
    """Mean of ``x`` over the samples with weight ``w`` (0 drops an imputed hour)."""
    return (x * w).sum() / w.sum().clamp(min=1.0)


@dataclass(frozen=True)
class ActorBatch:
    """One episode's [E, T] actor batch: observations, start hours left (the mask), actions,
    the behaviour policy and its log-probability factors (``HybridDist.log_prob``), the reward
    and cost advantages of the alpha factor [E, T] and of each load's o factor [E, T, n]
    (``load_agent.start_credit``), sample weights, and the number of parallel days E."""

    obs: Tensor
    starts_left: Tensor
    action: HybridAction
    old: HybridDist
    old_logp: tuple[Tensor, Tensor]
    adv: Tensor
    adv_o: Tensor
    adv_c: Tensor
    adv_co: Tensor
    w: Tensor
    n_envs: int


def surrogate(
    dist: HybridDist, batch: ActorBatch, adv: Tensor, adv_o: Tensor, clip: float | None = None
) -> Tensor:
    """[E, T] the factored importance-sampled surrogate r_alpha A + sum_i r_o,i A_o,i: each
    factor's probability ratio to the behaviour policy times its own advantage (equal, at the
    behaviour policy, to the joint surrogate's gradient when every A_o,i = A). With ``clip``
    each term is PPO's clipped min(r A, clip(r, 1 -+ clip) A)."""
    continuous, discrete = dist.log_prob(batch.action)
    ratios = (torch.exp(continuous - batch.old_logp[0]), torch.exp(discrete - batch.old_logp[1]))
    terms = []
    for ratio, a in zip(ratios, (adv, adv_o), strict=True):
        term = ratio * a
        if clip is not None:
            term = torch.minimum(term, ratio.clamp(1.0 - clip, 1.0 + clip) * a)
        terms.append(term)
    return terms[0] + terms[1].sum(-1)
