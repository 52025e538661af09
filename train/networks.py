"""Policy and value networks (paper Table "Neural network structural parameters").

Policy: normalised state -> tanh MLP (130, 88, 60) -> linear mean action in [-1, 1] units (+/-1 = actuator
limit); a state-independent learned log standard deviation (diagonal Gaussian).
Value: tanh MLP (130, 25, 5) -> two linear heads, one per return stream (r1 with gamma1, r2 with gamma2).
Orthogonal initialisation as in CleanRL (sqrt(2) hidden gain, 0.01 on the policy output, 1 on the value).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def mlp(sizes: list[int], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_gain if last else math.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], init_log_std: float) -> None:
        super().__init__()
        self.mean_net = mlp([obs_dim, *hidden, act_dim], out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Mean action (normalised units) for normalised observations z."""
        return self.mean_net(z)

    def dist(self, z: torch.Tensor) -> torch.distributions.Normal:
        mean = self.mean_net(z)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))


class Critic(nn.Module):
    def __init__(self, obs_dim: int, hidden: list[int], heads: int = 2) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, heads], out_gain=1.0)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(N, heads) value estimates in normalised return units."""
        return self.net(z)
