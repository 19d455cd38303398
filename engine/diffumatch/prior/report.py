"""Checks of a trained prior, written as PNGs + JSON: held-out denoising error vs sigma,
deterministic (EDM Heun) samples beside real maps, and map statistics."""
from __future__ import annotations

import json
import os

import numpy as np
import torch

from .precond import heun_sample
from .train import denoising_error_by_sigma, split


def map_statistics(maps: np.ndarray) -> dict:
    """Diagonal energy fraction and off-diagonal spread of (N, k, k) |C| maps.

    diag_energy: sum of C_ii^2 / sum of C_ij^2 (per map, then mean);
    offdiag_spread: mean |i - j| weighted by C_ij^2 (how far from the diagonal energy sits).
    """
    m2 = maps.astype(np.float64) ** 2
    k = maps.shape[-1]
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    total = m2.sum(axis=(1, 2)) + 1e-12
    diag = np.trace(m2, axis1=1, axis2=2) / total
    spread = (m2 * np.abs(i - j)).sum(axis=(1, 2)) / total
    return {"diag_energy_mean": float(diag.mean()), "diag_energy_std": float(diag.std()),
            "offdiag_spread_mean": float(spread.mean()), "offdiag_spread_std": float(spread.std()),
            "mean_abs_value": float(np.abs(maps).mean())}


def prior_report(model, maps: np.ndarray, out_dir: str, precond: str = "edm", n_samples: int = 64, seed: int = 0,
                 val_fraction: float = 0.05, label: str = "") -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    _, val = split(maps, val_fraction, seed)
    sigmas = np.exp(np.linspace(np.log(0.01), np.log(20), 15))
    err = denoising_error_by_sigma(model, val[:2000], sigmas, seed=seed + 1)
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    ax.loglog(sigmas, err, "o-", label="held-out MSE of D(x+n, s)")
    ax.loglog(sigmas, sigmas ** 2, "--", color="gray", label="identity (s^2)")
    ax.axvline(1.0, color="red", lw=0.8, label="distillation s = 1")
    ax.set_xlabel("sigma")
    ax.set_ylabel("mean squared error")
    ax.legend(fontsize=7)
    ax.set_title(f"denoising error vs noise {label}")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "heldout_loss_vs_sigma.png"))
    plt.close(fig)

    g = torch.Generator().manual_seed(seed)
    k = maps.shape[-1]
    samples = heun_sample(model, (n_samples, 1, k, k), generator=g)[:, 0].numpy()
    real = val[:n_samples]
    fig, axes = plt.subplots(4, 8, figsize=(12, 6.4), dpi=100)
    for c in range(8):
        for r in range(4):
            src = real if r < 2 else samples
            img = src[(r % 2) * 8 + c]
            axes[r, c].imshow(np.abs(img), cmap="viridis", vmin=0, vmax=1)
            axes[r, c].axis("off")
    axes[0, 0].set_title("real |C| (rows 1-2)", fontsize=8, loc="left")
    axes[2, 0].set_title("Heun samples (rows 3-4)", fontsize=8, loc="left")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "samples_vs_real.png"))
    plt.close(fig)

    stats = {"real": map_statistics(real), "samples": map_statistics(samples),
             "sigmas": sigmas.tolist(), "heldout_mse": err}
    with open(os.path.join(out_dir, "prior_report.json"), "w") as fh:
        json.dump(stats, fh, indent=2)
    return stats
