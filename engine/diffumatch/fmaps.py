"""Functional-map toolkit (torch, device-agnostic, vectorised).

Conventions used throughout the engine (source S = shape 1, target T = shape 2):

* ``p2p``: (n_T,) int64, target vertex j -> source vertex ``p2p[j]``.
* ``C``: (k_T, k_S) functional map taking spectral coefficients of a function on S
  to those of the transported function on T: ``C = Phi_T^T M_T Pi Phi_S`` with
  ``Pi[j, p2p[j]] = 1``.
* Descriptor coefficients ``A = Phi^T M F`` (k, d); the map satisfies ``C A_S ~ A_T``.
"""
from __future__ import annotations

import math

import torch


def spectral_coefficients(evecs: torch.Tensor, mass: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Mass-weighted projection ``Phi^T M f``.

    Args: evecs (n, k), mass (n,), f (n, d) or (n,). Returns (k, d) or (k,).
    """
    return evecs.transpose(-1, -2) @ (mass[:, None] * f if f.dim() == 2 else mass * f)


def p2p_to_fmap(p2p: torch.Tensor, evecs_src: torch.Tensor, evecs_tgt: torch.Tensor,
                mass_tgt: torch.Tensor) -> torch.Tensor:
    """Point map -> functional map.

    Args:
        p2p: (n_T,) target -> source vertex indices.
        evecs_src: (n_S, k_S); evecs_tgt: (n_T, k_T); mass_tgt: (n_T,).
    Returns:
        C: (k_T, k_S) = Phi_T^T M_T Phi_S[p2p].
    """
    return spectral_coefficients(evecs_tgt, mass_tgt, evecs_src[p2p])


def nearest_neighbor(query: torch.Tensor, ref: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """Index of the nearest row of ``ref`` for each row of ``query`` (Euclidean).

    Works in query chunks so that memory stays O(chunk * n_ref).
    Args: query (n_q, d), ref (n_r, d). Returns (n_q,) int64.
    """
    query, ref = query.detach(), ref.detach()
    ref_sq = (ref * ref).sum(1)
    out = torch.empty(query.shape[0], dtype=torch.int64, device=query.device)
    on_cpu = query.device.type == "cpu"
    for start in range(0, query.shape[0], chunk):
        q = query[start:start + chunk]
        # |q - r|^2 = |q|^2 - 2 q.r + |r|^2; |q|^2 is constant per row
        d2 = torch.addmm(ref_sq[None, :], q, ref.T, beta=1.0, alpha=-2.0)
        # on CPU, numpy's vectorised argmin is 3-13x faster than torch's (2.13: 1.2 against 15.8 ms
        # for a 1024 x 5000 block on one thread), which made the argmin as costly as the product;
        # both return the first minimum, so the maps are the same
        out[start:start + chunk] = torch.from_numpy(d2.numpy().argmin(axis=1)) if on_cpu else d2.argmin(dim=1)
    return out


def fmap_to_p2p(C: torch.Tensor, evecs_src: torch.Tensor, evecs_tgt: torch.Tensor,
                chunk: int = 1024) -> torch.Tensor:
    """Functional map -> point map by nearest neighbours in the aligned spectral embedding.

    Args:
        C: (k_T, k_S); evecs_src (n_S, >=k_S); evecs_tgt (n_T, >=k_T).
    Returns:
        p2p: (n_T,) target -> source: nearest row of Phi_S C^T for each row of Phi_T.
    """
    k_t, k_s = C.shape
    emb_src = evecs_src[:, :k_s] @ C.T
    return nearest_neighbor(evecs_tgt[:, :k_t], emb_src, chunk=chunk)


def solve_masked_fmap(A_src: torch.Tensor, A_tgt: torch.Tensor, mask: torch.Tensor | None = None,
                      lam: float = 0.0) -> torch.Tensor:
    """Regularised functional map ``argmin_C ||C A_S - A_T||^2 + lam * sum_ij M_ij C_ij^2``.

    The problem separates by rows of C: row i solves
    ``C_i (A_S A_S^T + lam diag(M_i)) = A_T[i] A_S^T``, all rows in one batched solve.
    Differentiable in A_S and A_T.

    Args:
        A_src: (..., k_S, d) descriptor coefficients on the source.
        A_tgt: (..., k_T, d) on the target.
        mask: (..., k_T, k_S) non-negative penalty weights, or None (lam ignored).
    Returns:
        C: (..., k_T, k_S).
    """
    AAt = A_src @ A_src.transpose(-1, -2)  # (..., k_S, k_S)
    BAt = A_tgt @ A_src.transpose(-1, -2)  # (..., k_T, k_S)
    k_s = AAt.shape[-1]
    if mask is None or lam == 0:
        lhs = AAt.unsqueeze(-3)  # same system for all rows
        lhs = lhs.expand(*BAt.shape[:-1], k_s, k_s)
    else:
        lhs = AAt.unsqueeze(-3) + lam * torch.diag_embed(mask)  # (..., k_T, k_S, k_S)
    # symmetric positive (semi-)definite systems; solve C_i^T = lhs_i^-1 (B A^T)_i^T
    return torch.linalg.solve(lhs, BAt.unsqueeze(-1)).squeeze(-1)


# ---------------------------------------------------------------------- masks


def _scaled(evals_src: torch.Tensor, evals_tgt: torch.Tensor):
    scale = torch.maximum(evals_src.max(), evals_tgt.max()).clamp_min(1e-12)
    return evals_src / scale, evals_tgt / scale


def laplacian_mask(evals_src: torch.Tensor, evals_tgt: torch.Tensor) -> torch.Tensor:
    """Laplacian commutativity ``||C L_S - L_T C||^2 = sum_ij (l_S_j - l_T_i)^2 C_ij^2``.

    Eigenvalues are scaled by the largest of both sets (scale-free lambda).
    Args: evals_src (k_S,), evals_tgt (k_T,). Returns (k_T, k_S).
    """
    es, et = _scaled(evals_src, evals_tgt)
    return (et[:, None] - es[None, :]).square()


def resolvent_mask(evals_src: torch.Tensor, evals_tgt: torch.Tensor, gamma: float = 0.5) -> torch.Tensor:
    """Commutativity with the complex resolvent ``R(L) = (L^gamma - i)^-1`` (Ren et al. 2019).

    |R(l_T) - R(l_S)|^2 splits in real part l^g/(l^{2g}+1) and imaginary part 1/(l^{2g}+1).
    Returns (k_T, k_S).
    """
    es, et = _scaled(evals_src, evals_tgt)
    gs, gt = es.clamp_min(0) ** gamma, et.clamp_min(0) ** gamma
    re = gt[:, None] / (gt[:, None] ** 2 + 1) - gs[None, :] / (gs[None, :] ** 2 + 1)
    im = 1 / (gt[:, None] ** 2 + 1) - 1 / (gs[None, :] ** 2 + 1)
    return re.square() + im.square()


def slanted_mask(k_tgt: int, k_src: int, slope: float = 1.0, device=None, dtype=torch.float32) -> torch.Tensor:
    """Penalty growing with the distance of (i, j) from the slanted line i = slope * j.

    The structure of maps between shapes of different area ratios (partial
    functional maps, Rodola et al. 2017): the support of C concentrates along a
    line whose slope is the area (or eigenvalue-growth) ratio.
    Returns (k_T, k_S), squared distance to the line, normalised to max 1.
    """
    i = torch.arange(k_tgt, device=device, dtype=dtype)[:, None]
    j = torch.arange(k_src, device=device, dtype=dtype)[None, :]
    dist = (i - slope * j).abs() / math.sqrt(1 + slope * slope)
    m = dist.square()
    return m / m.max().clamp_min(1e-12)


# -------------------------------------------------------------------- ZoomOut


def zoomout_schedule(k_start: int, k_end: int, step: int = 1) -> list[int]:
    """Sizes visited by ZoomOut after the initial map: k_start+step, ..., k_end (inclusive)."""
    sizes = list(range(k_start + step, k_end + 1, step))
    if not sizes or sizes[-1] != k_end:
        sizes.append(k_end)
    return [k for k in sizes if k > k_start] or [k_end]


def zoomout(C: torch.Tensor, evecs_src: torch.Tensor, evecs_tgt: torch.Tensor, mass_tgt: torch.Tensor,
            k_end: int, step: int = 1, progress=None, final_p2p: bool = True,
            samples: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """ZoomOut (Melzi et al. 2019): alternate point map and functional map, growing the basis.

    Args:
        C: (k0, k0) initial map (square; the start size is its size).
        evecs_src (n_S, >=k_end), evecs_tgt (n_T, >=k_end), mass_tgt (n_T,).
        k_end: final size; step: basis increment per iteration.
        progress: optional callable(i, n) per iteration.
        final_p2p: False skips the point map of the final C (one nearest-neighbour
            search saved when only the functional map is wanted, as inside the zero-shot loop).
        samples: optional (idx (m,), weights (m,)) target vertices with quadrature weights
            (:meth:`~diffumatch.spectral.PreparedShape.quadrature_samples`). The point maps
            of all iterations but the last are then computed for these m vertices only and
            each C is their weighted least-squares fit, which cuts the nearest-neighbour
            work (the cost of ZoomOut) by n_T / m; the final point map uses all vertices.
    Returns:
        (C_end (k_end, k_end), p2p (n_T,) target -> source from the final map, or None).
    """
    k0 = C.shape[0]
    sizes = zoomout_schedule(k0, k_end, step)
    if samples is None:
        query = evecs_tgt                                 # point maps of every target vertex

        def fit(p2p, k):                                  # the exact projection Phi_T^T M_T Phi_S[p2p]
            return p2p_to_fmap(p2p, evecs_src[:, :k], evecs_tgt[:, :k], mass_tgt)
    else:
        idx, w = samples
        if idx.shape[0] <= k_end:
            raise ValueError(f"sampled ZoomOut needs more target samples than basis functions "
                             f"({idx.shape[0]} samples for k = {k_end})")
        query = evecs_tgt[idx, :k_end]                    # (m, k_end): point maps of the samples only
        # Cholesky factor of the weighted Gram matrix; the leading k x k block of the factor is the
        # factor of the leading block of the Gram matrix, so one factorisation serves every size
        chol = torch.linalg.cholesky(query.T @ (w[:, None] * query))   # (k_end, k_end)

        def fit(p2p, k):                                  # argmin_C sum_i w_i |C^T phi_t(i) - phi_s(p2p(i))|^2
            return torch.cholesky_solve(query[:, :k].T @ (w[:, None] * evecs_src[p2p, :k]), chol[:k, :k])
    p2p = fmap_to_p2p(C, evecs_src, query)
    for it, k in enumerate(sizes):
        C = fit(p2p, k)
        if it + 1 < len(sizes):
            p2p = fmap_to_p2p(C, evecs_src, query)
        if progress is not None:
            progress(it + 1, len(sizes))
    return C, (fmap_to_p2p(C, evecs_src, evecs_tgt) if final_p2p else None)
