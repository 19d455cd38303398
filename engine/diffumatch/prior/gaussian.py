"""A diagnostic prior: an independent Gaussian per entry of |C|, fitted to a map set.

Its denoiser is Tweedie's posterior mean in closed form,

    D(x, s) = mu + v / (v + s^2) * (x - mu),     mu, v: (k, k) mean and variance of |C|,

so distilling a mask from it needs no training. It measures how well a training set's
first two moments suit a test distribution (e.g. the anny generator's phenotype ranges,
docs/BENCHMARKS.md "The learned prior") in minutes instead of a training run. It is
not the method's prior: the shipped denoiser is the DiT (denoiser.py).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


class GaussianMapPrior(nn.Module):
    """``D(x, sigma)`` on (B, 1, k, k) for per-entry Gaussian |C| (mean ``mu``, variance ``var``)."""

    def __init__(self, mu: np.ndarray, var: np.ndarray):
        super().__init__()
        self.register_buffer("mu", torch.as_tensor(np.asarray(mu, np.float32))[None, None])
        self.register_buffer("var", torch.as_tensor(np.asarray(var, np.float32))[None, None])

    @classmethod
    def from_maps(cls, maps: np.ndarray) -> "GaussianMapPrior":
        """Fit to (N, k, k) absolute maps."""
        maps = np.asarray(maps, np.float64)
        return cls(maps.mean(0), maps.var(0))

    def forward(self, x: torch.Tensor, sigma) -> torch.Tensor:
        s2 = torch.as_tensor(sigma, dtype=x.dtype, device=x.device).reshape(-1, 1, 1, 1) ** 2
        return self.mu + self.var / (self.var + s2) * (x - self.mu)
