"""Mask distillation from the spectral prior (DiffuMatch Sec. 4.2).

Under ``p(C) ~ exp(-||M . C||^2)`` the score is ``-2 M^2 . C``; with Tweedie's
``score = (D(x, s) - x) / s^2`` this gives, averaged over positive noise,

    M^2 = E_{n ~ N(0, s^2), n > 0} [ (x - D(x, s)) / (2 s^2 x) ],   x = |C| + n.

Positive noise keeps x > 0, so the division is safe. The raw estimate is strongly
negative wherever the prior expects a larger coefficient than x (the diagonal, where
D(x) > x) and, divided by a tiny x, can reach -500; how it is turned into
non-negative weights matters a lot (docs/BENCHMARKS.md, "mask estimators"):

* ``"paper-min"``: the formula above, then the minimum subtracted (as the reference
  code's last step). One outlier shifts every weight by the same large constant, so
  the mask loses its contrast.
* ``"paper-median"``: the formula above, then clipped to [0, 2 median] after
  subtracting half the median: entries the prior expects large get weight 0, the
  rest a bounded penalty.
* ``"reference"``: what the official release computes: reflected noise
  x = ||C| + n|, ratio of means ``E|x - D| / (2 s) / E|x|``, the median clip
  above, square root, minimum subtracted; its result is used as the weights (the
  release's ``normalize: True`` branch).
* ``"reference-sqrt"``: the same ratio of means without the median clip: square root,
  minimum subtracted (the branch its shipped matching configs select, ``normalize: False``).
"""
from __future__ import annotations

import torch

ESTIMATORS = ("paper-min", "paper-median", "reference", "reference-sqrt")


def _median_clip(m2: torch.Tensor) -> torch.Tensor:
    """Per map: clamp(m2 - median/2, 0, 2 median); m2 (B, k, k)."""
    med = m2.flatten(1).median(dim=1).values[:, None, None].clamp_min(0)
    return torch.minimum((m2 - med / 2).clamp_min(0), 2 * med)


@torch.no_grad()
def distill_mask(denoiser, C_abs: torch.Tensor, sigma: float = 1.0, n_samples: int = 100,
                 generator: torch.Generator | None = None, estimator: str = "reference") -> torch.Tensor:
    """Distilled mask weights for one or several maps.

    Args:
        denoiser: preconditioned ``D(x, sigma)`` on (B, 1, k, k).
        C_abs: (k, k) or (B, k, k) absolute functional map(s) |C|.
        sigma: noise level s (paper: 1); n_samples: N noisy copies, denoised in one batch.
        estimator: one of :data:`ESTIMATORS` (see the module docstring).
    Returns:
        (k, k) or (B, k, k) float32, finite, non-negative: the weights of ``C_ij^2`` in
        :func:`diffumatch.fmaps.solve_masked_fmap`.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown mask estimator '{estimator}' ({', '.join(ESTIMATORS)})")
    single = C_abs.dim() == 2
    X = (C_abs[None] if single else C_abs).float()
    B, k, _ = X.shape
    noise = torch.randn((n_samples, B, k, k), generator=generator, device=X.device) * sigma
    reference = estimator.startswith("reference")
    if reference:
        x = (X[None] + noise).abs()
    else:
        x = X[None] + noise.abs()
    D = denoiser(x.reshape(n_samples * B, 1, k, k), sigma).reshape(n_samples, B, k, k)
    if reference:
        m2 = (x - D).abs().mean(0) / (2 * sigma) / x.mean(0).clamp_min(1e-12)
        w = (_median_clip(m2) if estimator == "reference" else m2).sqrt()
        w = w - w.amin(dim=(1, 2), keepdim=True)
    else:
        m2 = ((x - D) / (2 * sigma ** 2 * x)).mean(0)
        if estimator == "paper-min":
            w = m2 - m2.amin(dim=(1, 2), keepdim=True)
        else:
            w = _median_clip(m2)
    w = torch.nan_to_num(w.clamp_min(0.0), nan=0.0, posinf=0.0)
    return w[0] if single else w
