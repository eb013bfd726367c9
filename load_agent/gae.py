"""Generalised advantage estimation (43) over batches of fixed-length episodes."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _as_tensor(x: np.ndarray | Tensor) -> Tensor:
    return x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))


def discounted_sum(x: np.ndarray | Tensor, gamma: float) -> Tensor:
    """y[:, t] = sum_{l >= 0} gamma^l x[:, t + l] along the last axis of an [E, T] array."""
    x = _as_tensor(x)
    out = torch.empty_like(x)
    running = torch.zeros_like(x[..., 0])
    for t in range(x.shape[-1] - 1, -1, -1):
        running = x[..., t] + gamma * running
        out[..., t] = running
    return out


def gae(
    rewards: np.ndarray | Tensor, values: np.ndarray | Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """GAE(gamma, lam) advantages (43) and the returns that regress the critic.

    rewards [E, T]; values [E, T+1] with values[:, T] the bootstrap value after the last step
    (0 at the end of a day-episode; the caller passes it). With the TD errors (44)
    delta_t = r_t + gamma V(s_{t+1}) - V(s_t), adv_t = sum_l (gamma lam)^l delta_{t+l} and
    returns = adv + V(s_t). Numpy inputs are converted; the result is a torch tensor.
    """
    rewards, values = _as_tensor(rewards), _as_tensor(values)
    if values.shape[:-1] != rewards.shape[:-1] or values.shape[-1] != rewards.shape[-1] + 1:
        raise ValueError(
            f"values must be [E, T+1] for rewards [E, T]: got {tuple(values.shape)} "
            f"and {tuple(rewards.shape)}"
        )
    deltas = rewards + gamma * values[..., 1:] - values[..., :-1]
    adv = discounted_sum(deltas, gamma * lam)
    return adv, adv + values[..., :-1]
