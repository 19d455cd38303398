"""Mask distillation from the spectral prior (DiffuMatch Sec. 4.2).

Under ``p(C) ~ exp(-||M . C||^2)`` the score is ``-2 M^2 . C``; with Tweedie's
``score = (D(x, s) - x) / s^2`` this gives, averaged over positive noise,

    M^2 = E_{n ~ N(0, s^2), n > 0} [ (x - D(x, s)) / (2 s^2 x) ],   x = |C| + n.

Positive (reflected) noise keeps x > 0, so the division is safe.
"""
from __future__ import annotations

import torch


@torch.no_grad()
def distill_mask(denoiser, C_abs: torch.Tensor, sigma: float = 1.0, n_samples: int = 100,
                 generator: torch.Generator | None = None, subtract_min: bool = True) -> torch.Tensor:
    """Distilled mask weights M^2 for one or several maps.

    Args:
        denoiser: preconditioned ``D(x, sigma)`` on (B, 1, k, k).
        C_abs: (k, k) or (B, k, k) absolute functional map(s) |C|.
        sigma: noise level s (paper: 1); n_samples: N noisy copies, denoised in one batch.
        subtract_min: shift so the smallest entry is 0 (the reference does this; the
            estimate can dip slightly below 0 where D(x) > x, and a negative weight
            would reward large coefficients).
    Returns:
        (k, k) or (B, k, k) float32, finite, non-negative: the weights of ``C_ij^2`` in
        :func:`diffumatch.fmaps.solve_masked_fmap`.
    """
    single = C_abs.dim() == 2
    X = (C_abs[None] if single else C_abs).float()
    B, k, _ = X.shape
    noise = torch.randn((n_samples, B, k, k), generator=generator, device=X.device).abs() * sigma
    x = (X[None] + noise).reshape(n_samples * B, 1, k, k)
    D = denoiser(x, sigma)
    m2 = ((x - D) / (2 * sigma ** 2 * x)).reshape(n_samples, B, k, k).mean(0)
    if subtract_min:
        m2 = m2 - m2.amin(dim=(1, 2), keepdim=True)
    m2 = torch.nan_to_num(m2.clamp_min(0.0), nan=0.0, posinf=0.0)
    return m2[0] if single else m2
