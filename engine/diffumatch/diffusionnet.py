"""DiffusionNet (Sharp, Attaiki, Crane, Ovsjanikov; ACM TOG 2022), written from the paper.

Each block: learned spectral heat diffusion -> spatial gradient features ->
per-vertex MLP on [input, diffused, gradient features], with a residual connection.
The network only sees the shape through its operators, so it is independent of
vertex order and of the discretisation (up to the operators' own accuracy).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


class LearnedTimeDiffusion(nn.Module):
    """Per-channel heat diffusion ``x_t = Phi diag(exp(-lambda t_c)) Phi^T M x`` in the spectral domain.

    Shapes: x (n, C), mass (n,), evals (k,), evecs (n, k) -> (n, C).
    """

    def __init__(self, width: int):
        super().__init__()
        self.diffusion_time = nn.Parameter(torch.zeros(width))

    def forward(self, x, mass, evals, evecs):
        t = self.diffusion_time.clamp_min(1e-8)  # diffusion times stay positive
        coefs = evecs.T @ (mass[:, None] * x)  # (k, C)
        coefs = coefs * torch.exp(-evals[:, None] * t[None, :])
        return evecs @ coefs


class SpatialGradientFeatures(nn.Module):
    """Rotation-invariant features from tangent gradients: ``tanh(Re(conj(g) * (A g)))``.

    g = gx + i gy per vertex and channel (n, C complex); A is a learned complex
    C x C matrix, so a per-vertex rotation of the tangent frame (a unit phase on g)
    cancels in the product.
    Shapes: gx, gy (n, C) -> (n, C).
    """

    def __init__(self, width: int):
        super().__init__()
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False)

    def forward(self, gx, gy):
        bx = self.A_re(gx) - self.A_im(gy)
        by = self.A_re(gy) + self.A_im(gx)
        return torch.tanh(gx * bx + gy * by)


class MiniMLP(nn.Sequential):
    """Linear layers with ReLU between them (none after the last), optional dropout."""

    def __init__(self, sizes: list[int], dropout: float = 0.0):
        layers = []
        for i in range(len(sizes) - 1):
            if dropout > 0 and i > 0:
                layers.append(nn.Dropout(dropout))
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i + 2 < len(sizes):
                layers.append(nn.ReLU())
        super().__init__(*layers)


class DiffusionNetBlock(nn.Module):
    """One DiffusionNet block (paper Fig. 2). Shapes: x (n, C) -> (n, C)."""

    def __init__(self, width: int, mlp_hidden: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        hidden = mlp_hidden or width
        self.mlp = MiniMLP([3 * width, hidden, hidden, width], dropout=dropout)

    def forward(self, x, ops):
        x_diff = self.diffusion(x, ops["mass"], ops["evals"], ops["evecs"])
        gx = torch.sparse.mm(ops["grad_x"], x_diff)
        gy = torch.sparse.mm(ops["grad_y"], x_diff)
        feats = torch.cat([x, x_diff, self.gradient_features(gx, gy)], dim=1)
        return x + self.mlp(feats)


class DiffusionNet(nn.Module):
    """The feature extractor: linear in -> N blocks -> linear out.

    Args:
        in_channels: input feature size (3 for XYZ).
        out_channels: descriptor size d.
        width: block width (default 128), n_blocks (default 4).
        k_eig: eigenpairs used by the diffusion (default 128).
    Forward:
        x (n, in_channels), ops (dict from ``PreparedShape.torch_ops``) -> (n, out_channels).
    """

    def __init__(self, in_channels: int = 3, out_channels: int = 128, width: int = 128,
                 n_blocks: int = 4, k_eig: int = 128, dropout: float = 0.0):
        super().__init__()
        self.k_eig = k_eig
        self.first = nn.Linear(in_channels, width)
        self.blocks = nn.ModuleList(DiffusionNetBlock(width, dropout=dropout) for _ in range(n_blocks))
        self.last = nn.Linear(width, out_channels)

    def forward(self, x: torch.Tensor, ops: dict) -> torch.Tensor:
        k = min(self.k_eig, ops["evals"].shape[0])
        ops = dict(ops, evals=ops["evals"][:k], evecs=ops["evecs"][:, :k])
        h = self.first(x)
        for block in self.blocks:
            h = block(h, ops)
        return self.last(h)


@dataclass
class FeatureNetSettings:
    """Architecture of the per-pair feature extractor (SNK / DiffuMatch zero-shot setting)."""

    width: int = 128
    blocks: int = 4
    out: int = 128
    k_eig: int = 128
    dropout: float = 0.0

    def build(self, seed: int) -> "DiffusionNet":
        """A fresh XYZ-input DiffusionNet seeded by ``seed``."""
        return seeded_diffusionnet(seed, in_channels=3, out_channels=self.out, width=self.width,
                                   n_blocks=self.blocks, k_eig=self.k_eig, dropout=self.dropout)


def xyz_features(shape, device="cpu", rotation=None, dtype=None) -> torch.Tensor:
    """(n, 3) XYZ input features of a PreparedShape, optionally rotated (``x -> R x``, R (3, 3))."""
    x = shape.torch_ops(device, dtype)["verts"]
    if rotation is not None:
        x = x @ torch.as_tensor(rotation.T, dtype=x.dtype, device=x.device)
    return x


def seeded_diffusionnet(seed: int, **kwargs) -> DiffusionNet:
    """A freshly initialised DiffusionNet whose weights depend only on ``seed``."""
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        return DiffusionNet(**kwargs)
    finally:
        torch.random.set_rng_state(gen_state)
