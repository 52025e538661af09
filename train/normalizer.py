"""Running mean and standard deviation of visited states (paper: inputs scaled by running statistics).

Parallel-variance update (Chan et al.) over batches, in float64. Frozen into the checkpoint; the exported
graph and the generated C apply exactly `clip((x - mean) / std, -clip, clip)` with std = sqrt(var + eps).
"""

from __future__ import annotations

import torch


class RunningNormalizer:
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
