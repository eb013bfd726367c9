"""Critics: value networks with target normalisers, and the flat vector of the critic
parameters that consensus averages (docs/design.md#critics).

Each value network regresses *normalised* targets (Huber loss) through its own ``ValueNorm``:
a debiased exponential moving mean and variance of the targets, updated before each fit; the
critic's output in real units is ``denormalize(net(x))``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from load_agent.policy import mlp


class ValueNorm(nn.Module):
    """Running target normaliser: debiased EMA of mean and mean square (as MAPPO's ValueNorm)."""

    def __init__(self, beta: float, eps: float = 1e-5) -> None:
        super().__init__()
        self.beta = beta
        self.eps = eps
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean_sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("debias", torch.zeros((), dtype=torch.float64))

    def stats(self) -> tuple[Tensor, Tensor]:
        """(mean, std) of the targets seen so far (0, 1 before the first update)."""
        if float(self.debias) == 0.0:
            return torch.zeros((), dtype=torch.float64), torch.ones((), dtype=torch.float64)
        debias = self.debias.clamp(min=self.eps)
        mean = self.mean / debias
        var = (self.mean_sq / debias - mean**2).clamp(min=1e-4)
        return mean, var.sqrt()

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        x = x.double()
        self.mean.mul_(self.beta).add_((1 - self.beta) * x.mean())
        self.mean_sq.mul_(self.beta).add_((1 - self.beta) * (x**2).mean())
        self.debias.mul_(self.beta).add_(1 - self.beta)

    def normalize(self, x: Tensor) -> Tensor:
        mean, std = self.stats()
        return ((x.double() - mean) / std).to(x.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        mean, std = self.stats()
        return (x.double() * std + mean).to(x.dtype)


class ValueNet(nn.Module):
    """One scalar regression net with its target normaliser."""

    def __init__(
        self, in_dim: int, hidden: Sequence[int], norm_beta: float, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.net = mlp(in_dim, hidden, 1, out_gain=1.0, generator=generator)
        self.norm = ValueNorm(norm_beta)

    def normalized(self, x: Tensor) -> Tensor:
        """[...] prediction in normalised units (what the Huber loss compares)."""
        return self.net(x).squeeze(-1)

    def forward(self, x: Tensor) -> Tensor:
        """[...] prediction in real units."""
        return self.norm.denormalize(self.normalized(x))

    def loss(self, x: Tensor, target: Tensor, weight: Tensor, huber_delta: float) -> Tensor:
        """Weighted mean Huber loss against real-unit targets, normalised with the current stats."""
        err = nn.functional.huber_loss(
            self.normalized(x), self.norm.normalize(target), reduction="none", delta=huber_delta
        )
        return (err * weight).sum() / weight.sum().clamp(min=1.0)


def to_vector(modules: Sequence[nn.Module]) -> np.ndarray:
    """Flat float32 copy of every parameter and normaliser statistic of ``modules`` (fixed order):
    the critic vector that consensus (53) averages."""
    tensors = [t for m in modules for t in (*m.parameters(), *m.buffers())]
    return torch.cat([t.detach().reshape(-1).float() for t in tensors]).numpy()


@torch.no_grad()
def from_vector(modules: Sequence[nn.Module], vector: np.ndarray) -> None:
    """Inverse of ``to_vector`` (raises ValueError on a wrong length or non-finite entries)."""
    flat = torch.as_tensor(np.asarray(vector, dtype=np.float32))
    tensors = [t for m in modules for t in (*m.parameters(), *m.buffers())]
    expected = sum(t.numel() for t in tensors)
    if flat.shape != (expected,):
        raise ValueError(f"critic vector has shape {tuple(flat.shape)}, expected ({expected},)")
    if not torch.isfinite(flat).all():
        raise ValueError("critic vector is not finite")
    offset = 0
    for t in tensors:
        t.copy_(flat[offset : offset + t.numel()].view_as(t))
        offset += t.numel()
