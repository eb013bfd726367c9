"""load_agent.adam.Adam takes the same steps as torch.optim.Adam and restores from its state."""

from __future__ import annotations

import torch

from load_agent.adam import Adam


def _nets(seed: int) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(seed)
    a = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    b = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    b.load_state_dict(a.state_dict())
    return a, b


def _loss(net: torch.nn.Module, x: torch.Tensor, k: int) -> torch.Tensor:
    out = net(x)
    return (out[:, 0] ** 2).mean() if k % 3 == 2 else (out**2).sum(dim=1).mean()


def test_steps_equal_torch_adam_bit_for_bit() -> None:
    ours_net, torch_net = _nets(0)
    ours = Adam(ours_net.parameters(), lr=5e-3)
    ref = torch.optim.Adam(torch_net.parameters(), lr=5e-3)
    gen = torch.Generator().manual_seed(1)
    for k in range(30):
        x = torch.randn(16, 5, generator=gen)
        for net, opt in ((ours_net, ours), (torch_net, ref)):
            opt.zero_grad()
            _loss(net, x, k).backward()
            if k % 4 == 3:  # a parameter without a gradient this step is not stepped
                net[2].bias.grad = None
            opt.step()
    for p, q in zip(ours_net.parameters(), torch_net.parameters(), strict=True):
        assert torch.equal(p, q)


def test_resumed_from_state_dict_continues_identically() -> None:
    a_net, b_net = _nets(2)
    a = Adam(a_net.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(3)
    xs = [torch.randn(8, 5, generator=gen) for _ in range(10)]
    for k, x in enumerate(xs[:5]):
        a.zero_grad()
        _loss(a_net, x, k).backward()
        a.step()
    b_net.load_state_dict(a_net.state_dict())
    b = Adam(b_net.parameters(), lr=1.0)
    b.load_state_dict(a.state_dict())
    for k, x in enumerate(xs[5:], start=5):
        for net, opt in ((a_net, a), (b_net, b)):
            opt.zero_grad()
            _loss(net, x, k).backward()
            opt.step()
    for p, q in zip(a_net.parameters(), b_net.parameters(), strict=True):
        assert torch.equal(p, q)
