"""Zero-shot DiffuMatch: optimise a fresh DiffusionNet per pair with L_proper + L_SDS (paper Sec. 4.2).

Each step:
  1. descriptors F_S, F_T = f_theta(XYZ); coefficients A = Phi^T M F (k = 30);
  2. raw maps C12 = argmin ||C A_S - A_T||^2 and C21 (alpha = 0, differentiable);
  3. masks distilled from |C_raw| by the prior (no gradient), masked maps C_reg,
     ZoomOut 30 -> 40 of C_reg (detached) -> C_proper;
  4. L_proper = ||C_raw - C_proper[:30, :30]||^2;
     L_SDS: x = |C_raw| + sigma n, target D(x, sigma) (no backprop through D),
     loss w(sigma) ||(|C_raw| - target)||^2 / 2, whose gradient is the SDS direction;
  5. Adam step on theta only.
The final map (``final_map``) is the raw map of the optimised descriptors, as in the
official release (the masked one is less stable, docs/BENCHMARKS.md), refined by ZoomOut
to k_final in :func:`diffumatch.pipeline.zero_shot`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from . import fmaps
from .diffusionnet import FeatureNetSettings, xyz_features
from .distill import distill_mask
from .spectral import PreparedShape


@dataclass
class ZeroShotSettings:
    iterations: int = 50        # paper 1000, reference 300; the raw map settles by ~25 (BENCHMARKS.md)
    lr: float = 1e-3
    k: int = 30                 # size of raw / masked maps
    k_proper: int = 40          # ZoomOut target of the in-loop proper map
    proper_step: int = 5        # ZoomOut increment inside the loop (cheaper than 1)
    lam: float = 1.0            # mask weight in the masked solve
    w_proper: float = 1.0
    w_sds: float = 1.0
    sds_sigma: tuple = (0.02, 0.5)  # log-uniform range of the SDS noise level ("abs" style)
    sds_style: str = "abs"      # "abs" | "reference" (see _sds_loss)
    sds_batch: int = 32         # noise draws per map ("reference" style)
    mask_every: int = 5         # recompute masks / proper maps every this many steps
    mask_samples: int = 100
    mask_sigma: float = 1.0
    net: FeatureNetSettings = field(default_factory=FeatureNetSettings)
    seed: int = 0
    device: str = "cpu"
    losses: tuple = ("proper", "sds")   # ablations: any subset; "mask" is implied by "proper"
    proper_from: str = "masked"  # ZoomOut target built from the "masked" map (paper) or the "raw" one (ablation)
    final_map: str = "raw"      # "raw": alpha = 0 map (as the reference); "masked": masked solve of the final descriptors
    snapshots: tuple = ()       # after these step counts, record (raw, masked) maps for analysis
    # early stop: every mask_every steps the raw maps' relative change ||C - C_prev|| / ||C_prev||
    # since the previous check is recorded ("map_change"); below stop_tol for stop_patience checks
    # in a row (and after min_iterations) ends the run. stop_tol = 0 runs all iterations.
    stop_tol: float = 0.0
    stop_patience: int = 2
    min_iterations: int = 20
    # speed ablations (docs/BENCHMARKS.md, "Speed choices, one at a time"): "float64" runs the
    # loop in double precision (the denoiser still sees float32); batch_directions=False calls
    # the denoiser once per direction instead of once for both maps
    dtype: str = "float32"
    batch_directions: bool = True


@dataclass
class ZeroShotResult:
    A_src: torch.Tensor
    A_tgt: torch.Tensor
    C12: torch.Tensor            # (k, k) final map (raw or masked, per final_map), source -> target
    history: list = field(default_factory=list)
    seconds: float = 0.0
    profile: dict = field(default_factory=dict)
    snapshots: dict = field(default_factory=dict)  # step -> (C_raw, C_masked), each (k, k)
    steps: int = 0               # optimisation steps run (fewer than iterations after an early stop)


def _coefficients(net, x_s, x_t, ops_s, ops_t, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(A_s, A_t), each (k, d): spectral coefficients of the network's descriptors."""
    F_s, F_t = net(x_s, ops_s), net(x_t, ops_t)
    return (fmaps.spectral_coefficients(ops_s["evecs"][:, :k], ops_s["mass"], F_s),
            fmaps.spectral_coefficients(ops_t["evecs"][:, :k], ops_t["mass"], F_t))


@torch.no_grad()
def _current_maps(net, x_s, x_t, ops_s, ops_t, prior, s: ZeroShotSettings, step: int):
    """(A_s, A_t, C_raw, C_masked) of the current descriptors, network in eval mode.

    The distillation noise has its own generator (seed, step), so recording snapshots
    does not change the optimisation's random stream.
    """
    gen = torch.Generator(device=x_s.device).manual_seed(s.seed * 100003 + step)
    was_training = net.training
    net.eval()
    A_s, A_t = _coefficients(net, x_s, x_t, ops_s, ops_t, s.k)
    net.train(was_training)
    C_raw = fmaps.solve_masked_fmap(A_s, A_t)
    mask = distill_mask(prior, C_raw.abs(), s.mask_sigma, s.mask_samples, generator=gen)
    return A_s, A_t, C_raw, fmaps.solve_masked_fmap(A_s, A_t, mask, s.lam)


def _proper_map(C_reg: torch.Tensor, ops_src, ops_tgt, k_end: int, step: int) -> torch.Tensor:
    """ZoomOut k -> k_end of a (detached) map, cut back to its original size."""
    k = C_reg.shape[0]
    C, _ = fmaps.zoomout(C_reg.detach(), ops_src["evecs"][:, :k_end], ops_tgt["evecs"][:, :k_end],
                         ops_tgt["mass"], k_end, step, final_p2p=False)
    return C[:k, :k]


def _sds_loss(C_raw: torch.Tensor, prior, s: ZeroShotSettings, gen: torch.Generator) -> torch.Tensor:
    """Score-distillation loss on |C_raw|, C_raw (B, k, k) (B = 2: both directions, one
    denoiser call); no gradient reaches D.

    ``"abs"``: x = |C| + sigma n with sigma log-uniform in ``sds_sigma``, one noise draw per map;
    the loss ``w/2 ||(|C| - sg(D(x, sigma)))||^2`` has gradient ``w (|C| - D)``, the SDS direction
    on |C| (w = 1/sigma).
    ``"reference"`` (the official release): ``sds_batch`` draws, sigma = 0.01 + U(0, 1),
    g = mean(|C| - D); the target is the *signed* map minus ``lr * g``, compared with |C|. Its
    gradient is ``lr * g`` on positive entries and ``~ -4 C`` on negative ones, so in effect it
    is a penalty pulling negative coefficients to zero.
    """
    X = C_raw.abs()
    dev, n = C_raw.device, C_raw.shape[0]
    if s.sds_style == "reference":
        b = s.sds_batch
        sigma = 0.01 + torch.rand(b * n, device=dev, generator=gen)
        noisy = X.detach().repeat(b, 1, 1) + sigma[:, None, None] * torch.randn((b * n,) + X.shape[1:], generator=gen,
                                                                              device=dev)
        with torch.no_grad():
            D = prior(noisy[:, None].float(), sigma.float())[:, 0].reshape(b, n, *X.shape[1:]).to(X.dtype)
            g = (X.detach()[None] - D).mean(0)
            target = C_raw.detach() - s.lr * g
        return ((X - target) ** 2).sum(dim=(1, 2)).mean()
    log_lo, log_hi = math.log(s.sds_sigma[0]), math.log(s.sds_sigma[1])
    sigma = torch.exp(torch.empty(n, device=dev).uniform_(log_lo, log_hi, generator=gen))
    with torch.no_grad():
        noisy = X.detach() + sigma[:, None, None] * torch.randn(X.shape, generator=gen, device=dev)
        target = prior(noisy[:, None].float(), sigma.float())[:, 0].to(X.dtype)
    w = 1.0 / sigma
    return 0.5 * (w[:, None, None] * (X - target) ** 2).sum(dim=(1, 2)).mean()


def optimise_pair(source: PreparedShape, target: PreparedShape, prior, settings: ZeroShotSettings,
                  progress: Callable | None = None, should_cancel: Callable[[], bool] | None = None,
                  source_rotation: np.ndarray | None = None) -> ZeroShotResult:
    """Run the per-pair optimisation; returns the final descriptors' coefficients and map.

    progress(step, total, losses: dict) is called every step (step = total after an early
    stop, so progress bars complete); should_cancel() is polled
    every step and raises :class:`diffumatch.pipeline.Cancelled`.
    """
    from .pipeline import Cancelled

    s, dev = settings, settings.device
    torch.manual_seed(s.seed)
    if s.dtype not in ("float32", "float64"):
        raise ValueError(f"unknown zero-shot dtype '{s.dtype}' (float32, float64)")
    dtype = getattr(torch, s.dtype)
    net = s.net.build(s.seed).to(dev, dtype)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=s.lr)
    gen = torch.Generator(device=dev).manual_seed(s.seed)
    ops_s, ops_t = source.torch_ops(dev, dtype), target.torch_ops(dev, dtype)
    x_s, x_t = xyz_features(source, dev, source_rotation, dtype), xyz_features(target, dev, dtype=dtype)

    def masks_of(C_abs):  # (2, k, k) -> (2, k, k) distilled masks, no gradient
        if s.batch_directions:
            return distill_mask(prior, C_abs, s.mask_sigma, s.mask_samples, generator=gen)
        return torch.stack([distill_mask(prior, C, s.mask_sigma, s.mask_samples, generator=gen) for C in C_abs])

    def sds_of(C):  # (2, k, k) -> scalar: the mean SDS loss of both directions
        if s.batch_directions:
            return _sds_loss(C, prior, s, gen)
        return torch.stack([_sds_loss(C[i:i + 1], prior, s, gen) for i in range(len(C))]).mean()
    prof = {"descriptors": 0.0, "backward": 0.0, "masks": 0.0, "proper_zoomout": 0.0, "sds": 0.0}
    history, snapshots = [], {}
    t_start = time.perf_counter()
    C_proper, C_checked, calm = None, None, 0
    steps = 0
    for it in range(s.iterations):
        if should_cancel is not None and should_cancel():
            raise Cancelled("zero-shot optimisation was cancelled")
        t0 = time.perf_counter()
        A_s, A_t = _coefficients(net, x_s, x_t, ops_s, ops_t, s.k)
        C_raw = torch.stack([fmaps.solve_masked_fmap(A_s, A_t), fmaps.solve_masked_fmap(A_t, A_s)])  # 12, 21
        prof["descriptors"] += time.perf_counter() - t0
        losses = {}
        if it % s.mask_every == 0:  # convergence check on the raw maps
            C_now = C_raw.detach()
            if C_checked is not None:
                change = float((C_now - C_checked).norm() / C_checked.norm().clamp_min(1e-12))
                losses["map_change"] = change
                calm = calm + 1 if change < s.stop_tol else 0
            C_checked = C_now
        total = C_raw.new_zeros(())
        if "proper" in s.losses:
            if C_proper is None or it % s.mask_every == 0:
                t0 = time.perf_counter()
                with torch.no_grad():
                    if s.proper_from == "raw":
                        C_reg12, C_reg21 = C_raw.detach()
                    else:
                        masks = masks_of(C_raw.detach().abs())
                        C_reg12 = fmaps.solve_masked_fmap(A_s.detach(), A_t.detach(), masks[0], s.lam)
                        C_reg21 = fmaps.solve_masked_fmap(A_t.detach(), A_s.detach(), masks[1], s.lam)
                prof["masks"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                with torch.no_grad():
                    C_proper = torch.stack([_proper_map(C_reg12, ops_s, ops_t, s.k_proper, s.proper_step),
                                            _proper_map(C_reg21, ops_t, ops_s, s.k_proper, s.proper_step)])
                prof["proper_zoomout"] += time.perf_counter() - t0
            l_proper = ((C_raw - C_proper) ** 2).sum(dim=(1, 2)).mean()
            losses["proper"] = float(l_proper.detach())
            total = total + s.w_proper * l_proper
        if "sds" in s.losses:
            t0 = time.perf_counter()
            l_sds = sds_of(C_raw)
            losses["sds"] = float(l_sds.detach())
            total = total + s.w_sds * l_sds
            prof["sds"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        if total.requires_grad:
            total.backward()
            opt.step()
        prof["backward"] += time.perf_counter() - t0
        losses["total"] = float(total.detach())
        history.append(losses)
        steps = it + 1
        stop = s.stop_tol > 0 and steps >= s.min_iterations and calm >= s.stop_patience
        if progress is not None:
            progress(s.iterations if stop else steps, s.iterations, losses)
        if stop:
            break
        if steps in s.snapshots and steps < s.iterations:
            snapshots[steps] = _current_maps(net, x_s, x_t, ops_s, ops_t, prior, s, steps)[2:]
    A_s, A_t, C_raw, C_masked = _current_maps(net, x_s, x_t, ops_s, ops_t, prior, s, steps)
    snapshots[steps] = (C_raw, C_masked)
    snapshots = {n: (r.float(), m.float()) for n, (r, m) in snapshots.items()}  # the pipeline works in float32
    C12 = C_raw if s.final_map == "raw" else C_masked
    return ZeroShotResult(A_s.float(), A_t.float(), C12.float(), history, time.perf_counter() - t_start, prof,
                          snapshots, steps)
