"""Train the denoiser on |C| maps: AdamW with warm-up, EMA, resumable checkpoints, loss log."""
from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .denoiser import DiTConfig, n_parameters
from .precond import build_model, loss_fn


@dataclass
class TrainConfig:
    steps: int = 4000     # the shipped prior's recipe (its model card)
    batch: int = 128
    lr: float = 1e-3
    warmup: int = 200
    weight_decay: float = 0.0
    ema_decay: float = 0.999
    precond: str = "vp"   # VP beats EDM by far on distilled masks (docs/BENCHMARKS.md, "The learned prior")
    seed: int = 0
    val_fraction: float = 0.05
    log_every: int = 100
    checkpoint_every: int = 1000
    dit: DiTConfig = field(default_factory=DiTConfig)


def split(maps: np.ndarray, val_fraction: float, seed: int):
    """Deterministic train / held-out split of (N, k, k) maps."""
    idx = np.random.default_rng(seed).permutation(len(maps))
    n_val = max(1, int(round(val_fraction * len(maps))))
    return maps[idx[n_val:]], maps[idx[:n_val]]


def _lr(step: int, cfg: TrainConfig) -> float:
    return cfg.lr * min(1.0, (step + 1) / max(cfg.warmup, 1))


@torch.no_grad()
def _ema_update(ema, model, decay):
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm, 1 - decay)


def train(maps: np.ndarray, out_dir: str, cfg: TrainConfig, progress: bool = True, device: str = "cpu") -> dict:
    """Train (or resume from ``out_dir/checkpoint.pt``) and return the final statistics.

    Writes ``out_dir/loss.csv`` (step, train loss, lr, seconds) and checkpoints;
    the EMA model is what gets exported.
    """
    from tqdm import tqdm

    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(cfg.seed)
    train_maps, val_maps = split(maps, cfg.val_fraction, cfg.seed)
    data = torch.as_tensor(train_maps, dtype=torch.float32, device=device)[:, None]
    model = build_model(cfg.dit, cfg.precond).to(device)
    ema = build_model(cfg.dit, cfg.precond).to(device)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    step, elapsed = 0, 0.0
    ckpt = os.path.join(out_dir, "checkpoint.pt")
    if os.path.exists(ckpt):
        state = torch.load(ckpt, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["opt"])
        gen.set_state(state["generator"])
        step, elapsed = int(state["step"]), float(state["elapsed"])
    lossf = loss_fn(cfg.precond)
    log_path = os.path.join(out_dir, "loss.csv")
    new_log = not os.path.exists(log_path) or step == 0
    log = open(log_path, "w" if new_log else "a", newline="")
    writer = csv.writer(log)
    if new_log:
        writer.writerow(["step", "loss", "lr", "seconds"])
    bar = tqdm(total=cfg.steps, initial=step, desc=f"train {cfg.precond}", disable=not progress)
    running, n_run = 0.0, 0
    t_start = time.perf_counter() - elapsed
    model.train()
    while step < cfg.steps:
        idx = torch.randint(0, data.shape[0], (cfg.batch,), generator=gen, device=device)
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg)
        loss = lossf(model, data[idx], generator=gen).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        # EMA warm-up: short effective horizon early on, cfg.ema_decay later
        _ema_update(ema, model, min(cfg.ema_decay, (1 + step) / (10 + step)))
        step += 1
        running += float(loss.detach())
        n_run += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            writer.writerow([step, running / n_run, _lr(step - 1, cfg), round(time.perf_counter() - t_start, 2)])
            log.flush()
            bar.set_postfix(loss=f"{running / n_run:.4f}")
            running, n_run = 0.0, 0
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            tmp = ckpt + ".tmp"
            torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                        "generator": gen.get_state(), "step": step,
                        "elapsed": time.perf_counter() - t_start}, tmp)
            os.replace(tmp, ckpt)
    bar.close()
    log.close()
    val = heldout_loss(ema, val_maps, cfg.precond, seed=cfg.seed + 1, device=device)
    stats = {"steps": step, "seconds": time.perf_counter() - t_start, "final_train_loss": _last_logged(log_path),
             "heldout_loss": val, "n_train": int(len(train_maps)), "n_val": int(len(val_maps)),
             "n_parameters": n_parameters(ema.net), "precond": cfg.precond, "dit": cfg.dit.to_dict()}
    with open(os.path.join(out_dir, "train_stats.json"), "w") as fh:
        json.dump(stats, fh, indent=2)
    return {"stats": stats, "ema": ema}


def _last_logged(log_path: str) -> float:
    with open(log_path) as fh:
        rows = list(csv.reader(fh))
    return float(rows[-1][1]) if len(rows) > 1 else math.nan


@torch.no_grad()
def heldout_loss(model, maps: np.ndarray, precond: str, seed: int = 1, device="cpu", repeats: int = 4) -> float:
    """Mean training-objective loss of ``model`` on held-out maps (fixed noise seed)."""
    gen = torch.Generator(device=device).manual_seed(seed)
    x = torch.as_tensor(maps, dtype=torch.float32, device=device)[:, None]
    lossf = loss_fn(precond)
    vals = [lossf(model, x[i:i + 1024], generator=gen).mean().item()
            for _ in range(repeats) for i in range(0, len(x), 1024)]
    return float(np.mean(vals))


@torch.no_grad()
def denoising_error_by_sigma(model, maps: np.ndarray, sigmas, seed: int = 1, device="cpu") -> list[float]:
    """Unweighted mean squared error ||D(x + n, s) - x||^2 per sigma on held-out maps."""
    gen = torch.Generator(device=device).manual_seed(seed)
    x = torch.as_tensor(maps, dtype=torch.float32, device=device)[:, None]
    out = []
    for s in sigmas:
        noisy = x + s * torch.randn(x.shape, generator=gen, device=device)
        out.append(float(((model(noisy, float(s)) - x) ** 2).mean()))
    return out
