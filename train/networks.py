"""Policy and value networks (paper Table "Neural network structural parameters"), and the input normaliser.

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


class RunningNormalizer:
    """Running mean and standard deviation of visited states (paper: inputs scaled by running statistics).

    Parallel-variance update (Chan et al.) over batches, in float64. Frozen into the checkpoint; the exported
    graph and the generated C apply exactly `clip((x - mean) / std, -clip, clip)` with std = sqrt(var + eps)."""

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.mean = torch.zeros(dim, dtype=torch.float64)
        self.var = torch.ones(dim, dtype=torch.float64)
        self.count = torch.tensor(eps, dtype=torch.float64)  # as in SB3/CleanRL: avoids divide-by-zero
        self.clip = float(clip)
        self.eps = float(eps)

    def update(self, batch: torch.Tensor) -> None:
        b = batch.reshape(-1, self.mean.numel()).to(torch.float64)
        b_mean = b.mean(0)
        b_var = b.var(0, unbiased=False)
        n = torch.tensor(float(b.shape[0]), dtype=torch.float64)
        delta = b_mean - self.mean
        tot = self.count + n
        self.mean = self.mean + delta * n / tot
        m2 = self.var * self.count + b_var * n + delta * delta * self.count * n / tot
        self.var = m2 / tot
        self.count = tot

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        z = (x.to(torch.float64) - self.mean) / self.std
        return z.clamp(-self.clip, self.clip).to(torch.float32)

    def state_dict(self) -> dict:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count.clone(),
                "clip": self.clip, "eps": self.eps}

    def load_state_dict(self, s: dict) -> None:
        self.mean = s["mean"].clone().to(torch.float64)
        self.var = s["var"].clone().to(torch.float64)
        self.count = s["count"].clone().to(torch.float64)
        self.clip = float(s["clip"])
        self.eps = float(s["eps"])
