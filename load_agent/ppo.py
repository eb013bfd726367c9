"""The PPO-clip actor update of the centralised baselines, and ppo-lag's Lagrangian mixing.

ppo-penalty carries the allowance as a penalty in its reward (the learner subtracts it before
the advantages); ppo-lag mixes the standardised cost advantage in with a projected multiplier.
"""

from __future__ import annotations

import torch
from torch import Tensor

from load_agent.adam import Adam
from load_agent.batch import ActorBatch, weighted_mean
from load_agent.policy import HybridPolicy


def update_multiplier(multiplier: float, lr: float, c: float) -> float:
    """Projected dual ascent on the constraint value c = J_C - d: max(0, multiplier + lr c)."""
    return max(0.0, multiplier + lr * c)


def lagrangian_advantage(batch: ActorBatch, multiplier: float) -> Tensor:
    """(A - m A_C / std(A_C)) / (1 + m): the reward advantage with the scaled cost advantage."""
    adv_c = batch.adv_c / weighted_mean(batch.adv_c**2, batch.w).sqrt().clamp(1e-8)
    return (batch.adv - multiplier * adv_c) / (1.0 + multiplier)


def ppo_update(
    actor: HybridPolicy,
    opt: Adam,
    batch: ActorBatch,
    adv: Tensor,
    clip: float,
    epochs: int,
    target_kl: float,
    entropy_coef: float,
) -> tuple[float, float]:
    """Full-batch PPO-clip epochs on ``adv``, stopping once the mean KL from the behaviour
    policy exceeds 1.5 x ``target_kl``; returns (that KL, the last epoch's entropy)."""
    kl = torch.zeros(())
    for _ in range(epochs):
        dist = actor(batch.obs, batch.starts_left)
        ratio = torch.exp(dist.log_prob(batch.action) - batch.old_logp)
        clipped = ratio.clamp(1.0 - clip, 1.0 + clip)
        surrogate = weighted_mean(torch.minimum(ratio * adv, clipped * adv), batch.w)
        entropy = weighted_mean(dist.entropy(), batch.w)
        opt.zero_grad()
        (-surrogate - entropy_coef * entropy).backward()
        opt.step()
        with torch.no_grad():
            kl = weighted_mean(batch.old.kl(actor(batch.obs, batch.starts_left)), batch.w)
        if kl > 1.5 * target_kl:
            break
    return float(kl), float(entropy.detach())
