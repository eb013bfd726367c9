"""One episode's actor batch and the sample-weighted mean every actor update uses."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from load_agent.policy import HybridAction, HybridDist


def weighted_mean(x: Tensor, w: Tensor) -> Tensor:
    """Mean of ``x`` over the samples with weight ``w`` (0 drops an imputed hour)."""
    return (x * w).sum() / w.sum().clamp(min=1.0)


@dataclass(frozen=True)
class ActorBatch:
    """One episode's [E, T] actor batch: observations, start hours left (the mask), actions,
    the behaviour policy, (reward) advantages, cost advantages, sample weights, and the number
    of parallel days E."""

    obs: Tensor
    starts_left: Tensor
    action: HybridAction
    old: HybridDist
    old_logp: Tensor
    adv: Tensor
    adv_c: Tensor
    w: Tensor
    n_envs: int
