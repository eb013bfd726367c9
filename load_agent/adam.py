"""Adam (Kingma and Ba 2015), the same arithmetic as ``torch.optim.Adam`` with its defaults.

Written out because the first use of any ``torch.optim`` optimizer imports ``torch._dynamo``
(and with it sympy and about 800 modules): about 70 MB of private memory in every agent
process, which at 50 agents is 3.5 GB for nothing (docs/experiments.md, "Scale"). The update
is torch's single-tensor one (the CPU default), operation for operation, so a run gives the
same parameters as with ``torch.optim.Adam``; tests/test_adam.py checks it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor


class Adam:
    """Adam without weight decay or amsgrad; parameters without a gradient are not stepped."""

    def __init__(
        self,
        params: Iterable[Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("params: an optimizer needs at least one parameter")
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.steps = [0] * len(self.params)
        self.exp_avg = [
            torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params
        ]
        self.exp_avg_sq = [
            torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params
        ]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for i, param in enumerate(self.params):
            grad = param.grad
            if grad is None:
                continue
            self.steps[i] += 1
            step = float(self.steps[i])
            self.exp_avg[i].lerp_(grad, 1 - beta1)
            self.exp_avg_sq[i].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            bias_correction2_sqrt = (1 - beta2**step) ** 0.5
            step_size = self.lr / (1 - beta1**step)
            denom = (self.exp_avg_sq[i].sqrt() / bias_correction2_sqrt).add_(self.eps)
            param.addcdiv_(self.exp_avg[i], denom, value=-step_size)

    def state_dict(self) -> dict[str, Any]:
        return {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "steps": list(self.steps),
            "exp_avg": [t.clone() for t in self.exp_avg],
            "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        n = len(self.params)
        for key in ("steps", "exp_avg", "exp_avg_sq"):
            if len(state[key]) != n:
                raise ValueError(f"{key}: {len(state[key])} entries for {n} parameters")
        for saved, p in zip(state["exp_avg"], self.params, strict=True):
            if saved.shape != p.shape:
                raise ValueError(f"exp_avg: shape {list(saved.shape)} for {list(p.shape)}")
        self.lr, self.betas, self.eps = float(state["lr"]), tuple(state["betas"]), state["eps"]
        self.steps = [int(s) for s in state["steps"]]
        self.exp_avg = [t.clone() for t in state["exp_avg"]]
        self.exp_avg_sq = [t.clone() for t in state["exp_avg_sq"]]
