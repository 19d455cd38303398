"""DiT denoiser for 1 x n x n absolute functional maps (Peebles & Xie 2023, adapted).

Patchify (patch p -> (n/p)^2 tokens) -> transformer blocks with adaLN-zero
conditioning on the noise level -> per-token linear decoder -> unpatchify.
Sized for CPU (the zero-shot loop calls it many times per step): the default
is a few hundred thousand parameters instead of DiT-S's 32.5M.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class DiTConfig:
    """Architecture of the denoiser (stored next to the weights)."""

    size: int = 30          # map is size x size
    patch: int = 5          # patch side -> (size/patch)^2 tokens
    width: int = 32         # token dimension (the shipped prior; the size ablation is in BENCHMARKS.md)
    depth: int = 4          # transformer blocks
    heads: int = 4
    mlp_ratio: float = 4.0

    def to_dict(self) -> dict:
        return asdict(self)


def sincos_2d(width: int, grid: int) -> torch.Tensor:
    """(grid*grid, width) fixed 2D sine-cosine position embedding (half the channels per axis)."""
    assert width % 4 == 0, "width must be divisible by 4"
    freqs = 1.0 / (10000 ** (torch.arange(width // 4, dtype=torch.float64) / (width // 4)))
    ys, xs = torch.meshgrid(torch.arange(grid, dtype=torch.float64), torch.arange(grid, dtype=torch.float64),
                            indexing="ij")

    def axis(pos):
        a = pos.reshape(-1, 1) * freqs[None]
        return torch.cat([a.sin(), a.cos()], dim=1)

    return torch.cat([axis(ys), axis(xs)], dim=1).float()


class NoiseEmbedding(nn.Module):
    """c_noise (B,) -> (B, width): Fourier features followed by a two-layer MLP."""

    def __init__(self, width: int, n_freq: int = 128):
        super().__init__()
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(n_freq // 2) / (n_freq // 2)))
        self.mlp = nn.Sequential(nn.Linear(n_freq, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:
        a = c_noise.float()[:, None] * self.freqs[None] * 1000.0 / (2 * math.pi)
        return self.mlp(torch.cat([a.cos(), a.sin()], dim=1))


def modulate(x, shift, scale):
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Pre-norm self-attention + MLP, each modulated (shift, scale) and gated by the condition.

    adaLN-zero: the modulation layer starts at zero, so every block starts as the identity.
    Shapes: x (B, T, W), cond (B, W) -> (B, T, W).
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x, cond):
        s1, sc1, g1, s2, sc2, g2 = self.ada(cond).chunk(6, dim=1)
        h = modulate(self.norm1(x), s1, sc1)
        x = x + g1[:, None] * self.attn(h, h, h, need_weights=False)[0]
        x = x + g2[:, None] * self.mlp(modulate(self.norm2(x), s2, sc2))
        return x


class DiT(nn.Module):
    """The raw network F(x, c_noise): (B, 1, n, n), (B,) -> (B, 1, n, n).

    Preconditioning (c_in, c_skip, c_out) lives in :mod:`.precond`.
    """

    def __init__(self, config: DiTConfig | None = None):
        super().__init__()
        self.config = cfg = config or DiTConfig()
        if cfg.size % cfg.patch:
            raise ValueError("map size must be a multiple of the patch size")
        self.grid = cfg.size // cfg.patch
        p2 = cfg.patch * cfg.patch
        self.embed = nn.Linear(p2, cfg.width)
        self.register_buffer("pos", sincos_2d(cfg.width, self.grid)[None])
        self.noise = NoiseEmbedding(cfg.width)
        self.blocks = nn.ModuleList(DiTBlock(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm_out = nn.LayerNorm(cfg.width, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Sequential(nn.SiLU(), nn.Linear(cfg.width, 2 * cfg.width))
        self.out = nn.Linear(cfg.width, p2)
        for m in (self.ada_out[1], self.out):  # zero-init: the network starts by predicting 0
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, n, n) -> (B, T, p*p) row-major patches."""
        B, p, g = x.shape[0], self.config.patch, self.grid
        return x.reshape(B, g, p, g, p).permute(0, 1, 3, 2, 4).reshape(B, g * g, p * p)

    def unpatchify(self, t: torch.Tensor) -> torch.Tensor:
        """(B, T, p*p) -> (B, 1, n, n)."""
        B, p, g = t.shape[0], self.config.patch, self.grid
        return t.reshape(B, g, g, p, p).permute(0, 1, 3, 2, 4).reshape(B, 1, g * p, g * p)

    def forward(self, x: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        h = self.embed(self.patchify(x)) + self.pos
        cond = self.noise(c_noise)
        for blk in self.blocks:
            h = blk(h, cond)
        shift, scale = self.ada_out(cond).chunk(2, dim=1)
        return self.unpatchify(self.out(modulate(self.norm_out(h), shift, scale)))


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
