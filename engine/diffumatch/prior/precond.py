"""Preconditioning and training losses (Karras et al. 2022, "EDM", Table 1).

``D(x, sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x, c_noise(sigma))``.
Two variants, as in the paper's reference setup:

* ``EDMPrecond`` + ``edm_loss``: log-normal sigma, weight (sigma^2 + sd^2) / (sigma sd)^2.
* ``VPPrecond`` + ``vp_loss``: the variance-preserving (DDPM) schedule,
  c_noise = (M - 1) t(sigma), sigma(t) = sqrt(exp(beta_d t^2 / 2 + beta_min t) - 1), weight 1 / sigma^2.

Both expose ``denoise(x, sigma)`` with x (B, 1, n, n), sigma scalar or (B,).
"""
from __future__ import annotations


import torch
from torch import nn

from .denoiser import DiT, DiTConfig


class EDMPrecond(nn.Module):
    def __init__(self, net: DiT, sigma_data: float = 0.5):
        super().__init__()
        self.net, self.sigma_data = net, sigma_data

    def forward(self, x: torch.Tensor, sigma) -> torch.Tensor:
        sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device).reshape(-1)
        sigma = sigma.expand(x.shape[0]) if sigma.numel() == 1 else sigma
        s = sigma[:, None, None, None]
        sd = self.sigma_data
        c_skip = sd ** 2 / (s ** 2 + sd ** 2)
        c_out = s * sd / (s ** 2 + sd ** 2).sqrt()
        c_in = 1 / (sd ** 2 + s ** 2).sqrt()
        c_noise = sigma.log() / 4
        return c_skip * x + c_out * self.net(c_in * x, c_noise)


class VPPrecond(nn.Module):
    def __init__(self, net: DiT, beta_d: float = 19.9, beta_min: float = 0.1, M: int = 1000,
                 epsilon_t: float = 1e-5):
        super().__init__()
        self.net, self.beta_d, self.beta_min, self.M, self.epsilon_t = net, beta_d, beta_min, M, epsilon_t

    def sigma_of_t(self, t: torch.Tensor) -> torch.Tensor:
        return ((0.5 * self.beta_d * t ** 2 + self.beta_min * t).exp() - 1).sqrt()

    def t_of_sigma(self, sigma: torch.Tensor) -> torch.Tensor:
        return ((self.beta_min ** 2 + 2 * self.beta_d * (1 + sigma ** 2).log()).sqrt() - self.beta_min) / self.beta_d

    def forward(self, x: torch.Tensor, sigma) -> torch.Tensor:
        sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device).reshape(-1)
        sigma = sigma.expand(x.shape[0]) if sigma.numel() == 1 else sigma
        s = sigma[:, None, None, None]
        c_skip = 1.0
        c_out = -s
        c_in = 1 / (s ** 2 + 1).sqrt()
        c_noise = (self.M - 1) * self.t_of_sigma(sigma)
        return c_skip * x + c_out * self.net(c_in * x, c_noise)


def edm_loss(model: EDMPrecond, x0: torch.Tensor, generator=None, P_mean=-1.2, P_std=1.2) -> torch.Tensor:
    """Per-sample weighted denoising loss (B,) with log-normal sigma."""
    rnd = torch.randn(x0.shape[0], device=x0.device, generator=generator)
    sigma = (rnd * P_std + P_mean).exp()
    weight = (sigma ** 2 + model.sigma_data ** 2) / (sigma * model.sigma_data) ** 2
    noise = torch.randn(x0.shape, device=x0.device, generator=generator) * sigma[:, None, None, None]
    D = model(x0 + noise, sigma)
    return weight * ((D - x0) ** 2).mean(dim=(1, 2, 3))


def vp_loss(model: VPPrecond, x0: torch.Tensor, generator=None) -> torch.Tensor:
    """Per-sample VP loss (B,): t ~ U(eps_t, 1), weight 1 / sigma^2."""
    u = torch.rand(x0.shape[0], device=x0.device, generator=generator)
    sigma = model.sigma_of_t(1 + u * (model.epsilon_t - 1))
    weight = 1 / sigma ** 2
    noise = torch.randn(x0.shape, device=x0.device, generator=generator) * sigma[:, None, None, None]
    D = model(x0 + noise, sigma)
    return weight * ((D - x0) ** 2).mean(dim=(1, 2, 3))


PRECONDS = {"edm": (EDMPrecond, edm_loss), "vp": (VPPrecond, vp_loss)}


def build_model(config: DiTConfig, precond: str = "edm") -> nn.Module:
    """A preconditioned denoiser ``D(x, sigma)`` with a fresh DiT inside."""
    if precond not in PRECONDS:
        raise ValueError(f"unknown preconditioning '{precond}' (edm, vp)")
    return PRECONDS[precond][0](DiT(config))


def loss_fn(precond: str):
    return PRECONDS[precond][1]


@torch.no_grad()
def heun_sample(model: nn.Module, shape, steps: int = 18, sigma_min=0.002, sigma_max=80.0, rho=7.0,
                generator=None) -> torch.Tensor:
    """Deterministic EDM sampler (Karras et al. Alg. 1, Heun 2nd order): returns (B, 1, n, n)."""
    i = torch.arange(steps, dtype=torch.float64)
    t = (sigma_max ** (1 / rho) + i / (steps - 1) * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
    t = torch.cat([t, torch.zeros(1, dtype=torch.float64)])
    x = torch.randn(shape, generator=generator, dtype=torch.float64) * t[0]
    for k in range(steps):
        tc, tn = t[k], t[k + 1]
        d = (x - model(x.float(), float(tc)).double()) / tc
        xn = x + (tn - tc) * d
        if tn > 0:
            d2 = (xn - model(xn.float(), float(tn)).double()) / tn
            xn = x + (tn - tc) * 0.5 * (d + d2)
        x = xn
    return x.float()
