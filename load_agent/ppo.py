"""The PPO-clip actor update of the centralised baselines, and ppo-lag's Lagrangian mixing.

ppo-penalty carries the allowance as a penalty in its reward (the learner subtracts it before
the advantages); ppo-lag mixes the standardised cost advantage in with a projected multiplier.
"""

from __future__ import annotations

import torch
from torch import Tensor

from load_agent.adam import Adam
from load_agent.batch import ActorBatch, surrogate, weighted_mean
from load_agent.policy import HybridPolicy


def update_multiplier(multiplier: float, lr: float, c: float) -> float:
    """Projected dual ascent on the constraint value c = J_C - d: max(0, multiplier + lr c)."""
    return max(0.0, multiplier + lr * c)


def lagrangian_advantage(batch: ActorBatch, multiplier: float) -> tuple[Tensor, Tensor]:
    """(A - m A_C / std(A_C)) / (1 + m): the reward advantage with the scaled cost advantage,
    for the alpha factor and each o factor (both scaled by the alpha factor's std(A_C))."""
    scale = weighted_mean(batch.adv_c**2, batch.w).sqrt().clamp(1e-8)
    return (
        (batch.adv - multiplier * batch.adv_c / scale) / (1.0 + multiplier),
        (batch.adv_o - multiplier * batch.adv_co / scale) / (1.0 + multiplier),
    )


def ppo_update(
    actor: HybridPolicy,
    opt: Adam,
    batch: ActorBatch,
    adv: tuple[Tensor, Tensor],
    clip: float,
    epochs: int,
    target_kl: float,
    entropy_coef: float,
) -> tuple[float, float]:
    """Full-batch PPO-clip epochs on the factored surrogate of ``adv`` (alpha's, o's), stopping
    once the mean KL from the behaviour policy exceeds 1.5 x ``target_kl``; returns (that KL,
    the last epoch's entropy)."""
    kl = torch.zeros(())
    for _ in range(epochs):
        dist = actor(batch.obs, batch.starts_left)
        objective = weighted_mean(surrogate(dist, batch, *adv, clip=clip), batch.w)
        entropy = weighted_mean(dist.entropy(), batch.w)
        opt.zero_grad()
        (-objective - entropy_coef * entropy).backward()
        opt.step()
        with torch.no_grad():
            kl = weighted_mean(batch.old.kl(actor(batch.obs, batch.starts_left)), batch.w)
        if kl > 1.5 * target_kl:
            break
    return float(kl), float(entropy.detach())
